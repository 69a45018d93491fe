"""Writing fitted players as BVH (Y up, metres), without Blender.

The hierarchy is the add-on's armature (:mod:`addon.blender.armature`): one
node per bone, at the bone's head, named after CMU's bones (``Hips``,
``Spine``, ``Neck``, ``Head``, ``LeftShoulder``, ``LeftArm``, ``LeftForeArm``,
``LeftHand``, ``LHipJoint``, ``LeftUpLeg``, ``LeftLeg``, ``LeftFoot`` and the
right side), or Mixamo's names. Offsets are the fitted bone lengths in the
reference pose (upright, arms sideways); rotations are the angle-space frames,
as ZXY Euler angles in degrees; the root also carries its position. Blender's
importer (default axes) and other BVH readers show it upright.
"""
from __future__ import annotations

import os

import numpy as np
from scipy.spatial.transform import Rotation

from .. import atomic
from ..errors import SpacetimeError
from ..skeleton import FIT_JOINTS, FIT_SKELETON, AnglePose, forward_kinematics

WORLD_TO_FILE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # Z up -> Y up, -Y forward -> +Z

# node: (name, parent node, joint at its head, joint whose segment frame turns it)
_NODES = [
    ("Hips", None, "pelvis", "pelvis"),
    ("Spine", "Hips", "pelvis", "thorax"),
    ("Neck", "Spine", "thorax", "head"),
    ("Head", "Neck", "head", "head"),
    ("LeftShoulder", "Spine", "thorax", "l_shoulder"),
    ("LeftArm", "LeftShoulder", "l_shoulder", "l_elbow"),
    ("LeftForeArm", "LeftArm", "l_elbow", "l_wrist"),
    ("LeftHand", "LeftForeArm", "l_wrist", "l_wrist"),
    ("RightShoulder", "Spine", "thorax", "r_shoulder"),
    ("RightArm", "RightShoulder", "r_shoulder", "r_elbow"),
    ("RightForeArm", "RightArm", "r_elbow", "r_wrist"),
    ("RightHand", "RightForeArm", "r_wrist", "r_wrist"),
    ("LHipJoint", "Hips", "pelvis", "l_hip"),
    ("LeftUpLeg", "LHipJoint", "l_hip", "l_knee"),
    ("LeftLeg", "LeftUpLeg", "l_knee", "l_ankle"),
    ("LeftFoot", "LeftLeg", "l_ankle", "l_ankle"),
    ("RHipJoint", "Hips", "pelvis", "r_hip"),
    ("RightUpLeg", "RHipJoint", "r_hip", "r_knee"),
    ("RightLeg", "RightUpLeg", "r_knee", "r_ankle"),
    ("RightFoot", "RightLeg", "r_ankle", "r_ankle"),
]
_END_SITE = {"Head": 0.15, "LeftHand": 0.08, "RightHand": 0.08, "LeftFoot": 0.08, "RightFoot": 0.08}
MIXAMO = {n: f"mixamorig:{n}" for n, *_ in _NODES}
NAMINGS = {"cmu": {n: n for n, *_ in _NODES}, "mixamo": MIXAMO}


MAX_SPAN = 400_000  # frames one animation may span: a 90-minute match at 60 fps is 324,000


def check_span(frames: np.ndarray, where: str = "the track") -> None:
    """A track whose frames span more than MAX_SPAN (a stray frame number) would fill gigabytes: refuse it."""
    frames = np.asarray(frames)
    if len(frames) and int(frames[-1]) - int(frames[0]) + 1 > MAX_SPAN:
        raise SpacetimeError(f"{where} spans frames {int(frames[0])}..{int(frames[-1])}, more than {MAX_SPAN} frames "
                             f"for one animation (a stray frame number?)")


def filled_frames(frames: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every frame from the first fitted to the last, unfitted ones holding the nearest fitted pose."""
    frames = np.asarray(frames)
    check_span(frames)
    every = np.arange(frames[0], frames[-1] + 1)
    right = np.clip(np.searchsorted(frames, every), 0, len(frames) - 1)
    left = np.clip(right - 1, 0, len(frames) - 1)
    take_left = np.abs(every - frames[left]) <= np.abs(frames[right] - every)
    return every, positions[np.where(take_left, left, right)]


def write_bvh(path: str | os.PathLike, frames: np.ndarray, positions: np.ndarray, fps: float, naming: str = "cmu") -> None:
    """Write one player's joints (F, 15, 3), world metres Z up, as a BVH file (atomically)."""
    if naming not in NAMINGS:
        raise SpacetimeError(f"unknown BVH naming {naming!r}: {', '.join(NAMINGS)}")
    if len(frames) == 0:
        raise SpacetimeError("no fitted frames to write")
    names = NAMINGS[naming]
    frames, positions = filled_frames(frames, np.asarray(positions, dtype=np.float64))
    angles = FIT_SKELETON.inverse(positions)
    lengths = angles.lengths.mean(axis=0)
    short = [FIT_JOINTS[k] for k in range(1, len(FIT_JOINTS)) if not lengths[k] > 1e-3]
    if short:  # no direction to turn a bone of zero length: the rotations would be NaN
        raise SpacetimeError(f"the joints collapse onto each other (no length to the {', '.join(short[:3])}): not a pose")
    n = FIT_SKELETON.n_joints
    rest = FIT_SKELETON.forward(AnglePose(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, n, 2)), lengths[None]))[0]
    posed, segment_frames = forward_kinematics(FIT_SKELETON, angles.with_lengths(lengths), return_frames=True)
    j = FIT_JOINTS.index
    world_rot = {name: segment_frames[:, j(turn)] for name, _p, _h, turn in _NODES}
    lines = ["HIERARCHY"]
    children = {name: [c for c, p, _h, _t in _NODES if p == name] for name, *_ in _NODES}
    head_of = {name: head for name, _p, head, _t in _NODES}
    parent_of = {name: parent for name, parent, _h, _t in _NODES}
    order = []

    def write(name, depth):
        pad = "\t" * depth
        offset = np.zeros(3) if parent_of[name] is None else WORLD_TO_FILE @ (rest[j(head_of[name])] - rest[j(head_of[parent_of[name]])])
        lines.append(f"{pad}{'ROOT' if parent_of[name] is None else 'JOINT'} {names[name]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}\tOFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}")
        channels = "Zrotation Xrotation Yrotation"
        lines.append(f"{pad}\tCHANNELS {'6 Xposition Yposition Zposition ' + channels if parent_of[name] is None else '3 ' + channels}")
        order.append(name)
        for child in children[name]:
            write(child, depth + 1)
        if name in _END_SITE:
            joint = head_of[name]
            along = rest[j(joint)] - rest[FIT_SKELETON.parents[j(joint)]]
            end = WORLD_TO_FILE @ (along / np.linalg.norm(along) * _END_SITE[name])
            lines.extend([f"{pad}\tEnd Site", f"{pad}\t{{", f"{pad}\t\tOFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}", f"{pad}\t}}"])
        lines.append(f"{pad}}}")

    write("Hips", 0)
    columns = []
    for name in order:
        parent = parent_of[name]
        local = world_rot[name] if parent is None else np.swapaxes(world_rot[parent], 1, 2) @ world_rot[name]
        file_local = WORLD_TO_FILE @ local @ WORLD_TO_FILE.T
        euler = Rotation.from_matrix(file_local).as_euler("ZXY", degrees=True)
        if parent is None:
            columns.append(posed[:, 0] @ WORLD_TO_FILE.T)
        columns.append(euler)
    motion = np.concatenate(columns, axis=1)
    lines += ["MOTION", f"Frames: {len(frames)}", f"Frame Time: {1.0 / fps:.7f}"]
    lines += [" ".join(f"{v:.6f}" for v in row) for row in motion]
    atomic.write_text(path, "\n".join(lines) + "\n")
