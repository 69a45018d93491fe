"""Keyframed armatures of fitted players: one armature per player, keyed with the fast keyframe path.

The armature follows the fitting skeleton (15 joints) with CMU bone names, so
that a BVH export reads like the CMU clips: ``Hips`` at the pelvis, then for
every segment of the skeleton the bone named after CMU's bone along it
(``LeftArm`` from the shoulder to the elbow, ``LeftLeg`` from the knee to the
ankle, ...), and short end bones (``Head``, ``LeftHand``, ``LeftFoot``) so
that every joint is the head of a bone (exports keep heads). The rest pose
is the angle-space reference pose (upright, arms sideways, facing -Y) with the
fitted bone lengths; each frame keys the root's location and every bone's
rotation from the angle-space frames.

Reruns never overwrite: a new action is made each time (``<player> v<n>``) and
the previous ones keep a fake user, so they stay selectable. Keys are written
with ``keyframe_points.add`` + ``foreach_set`` through the slotted-action API
where Blender has it (4.4+) and ``action.fcurves`` before.
"""
from __future__ import annotations

import bpy
import numpy as np
from scipy.spatial.transform import Rotation

from ..core.skeleton import FIT_JOINTS, FIT_SKELETON, AnglePose, forward_kinematics
from .engine import basis_matrices, edit_mode
from .scene_io import collection

ROOT_BONE = "Hips"
# bone name of the segment ending at each joint (its head is the parent joint)
SEGMENT_BONES = {
    "thorax": "Spine", "head": "Neck",
    "l_shoulder": "LeftShoulder", "l_elbow": "LeftArm", "l_wrist": "LeftForeArm",
    "r_shoulder": "RightShoulder", "r_elbow": "RightArm", "r_wrist": "RightForeArm",
    "l_hip": "LHipJoint", "l_knee": "LeftUpLeg", "l_ankle": "LeftLeg",
    "r_hip": "RHipJoint", "r_knee": "RightUpLeg", "r_ankle": "RightLeg",
}
# short bones at the free ends, so that every joint is the head of a bone (glTF keeps heads, not tails)
LEAF_BONES = {"head": "Head", "l_wrist": "LeftHand", "r_wrist": "RightHand", "l_ankle": "LeftFoot", "r_ankle": "RightFoot"}
ROOT_LENGTH = 0.1  # the Hips bone points up from the pelvis; it carries the root's position and orientation
LEAF_LENGTH = 0.08
PLAYER_PROP = "spacetime_player"


def bone_order() -> list[tuple[str, int, int]]:
    """(bone name, joint index of its tail, index of its parent bone) in creation order.

    The root's joint is -1; a leaf bone's is -(1 + j) for the joint j at its head.
    """
    order = [(ROOT_BONE, -1, -1)]
    index_of_joint_bone = {0: 0}  # joint -> bone whose tail is that joint (the pelvis: the root bone's head)
    for j in range(1, FIT_SKELETON.n_joints):
        parent_joint = FIT_SKELETON.parents[j]
        order.append((SEGMENT_BONES[FIT_JOINTS[j]], j, index_of_joint_bone[parent_joint]))
        index_of_joint_bone[j] = len(order) - 1
    for joint, name in LEAF_BONES.items():
        j = FIT_JOINTS.index(joint)
        order.append((name, -(1 + j), index_of_joint_bone[j]))
    return order


def joint_bones() -> dict[int, str]:
    """joint index -> the bone whose head is that joint."""
    out = {0: ROOT_BONE}
    for name, joint, _parent in bone_order():
        if joint > 0:
            for child, cj, _p in bone_order():
                if cj > 0 and FIT_SKELETON.parents[cj] == joint:
                    out.setdefault(joint, child)
        elif joint < -1:
            out[-joint - 1] = name
    return out


def rest_positions(lengths: np.ndarray) -> np.ndarray:
    n = FIT_SKELETON.n_joints
    pose = AnglePose(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, n, 2)), np.asarray(lengths, float)[None])
    return FIT_SKELETON.forward(pose)[0]


def find_armature(player: str):
    for obj in bpy.data.objects:
        if obj.type == "ARMATURE" and obj.get(PLAYER_PROP) == str(player):
            return obj
    return None


def build_armature(scene, player: str, lengths: np.ndarray, name: str | None = None):
    """A new armature object for a player, in the fitting skeleton's rest pose with these bone lengths."""
    rest = rest_positions(lengths)
    data = bpy.data.armatures.new(name or f"Player {player}")
    obj = bpy.data.objects.new(name or f"Player {player}", data)
    obj[PLAYER_PROP] = str(player)
    collection(scene, "Space-Time Pose Players").objects.link(obj)
    with edit_mode(obj) as edit_bones:
        _add_bones(edit_bones, rest)
    return obj


def _add_bones(edit_bones, rest: np.ndarray) -> None:
    bones = []
    for bone_name, joint, parent in bone_order():
        b = edit_bones.new(bone_name)
        if joint == -1:
            b.head = rest[0]
            b.tail = rest[0] + [0.0, 0.0, ROOT_LENGTH]
        elif joint < -1:  # leaf: continues its parent segment
            j = -joint - 1
            along = rest[j] - rest[FIT_SKELETON.parents[j]]
            b.head = rest[j]
            b.tail = rest[j] + LEAF_LENGTH * along / np.linalg.norm(along)
        else:
            b.head = rest[FIT_SKELETON.parents[joint]]
            b.tail = rest[joint]
        b.roll = 0.0
        if parent >= 0:
            b.parent = bones[parent]
        bones.append(b)


def pose_matrices(obj, angles: AnglePose) -> np.ndarray:
    """(F, B, 4, 4) pose-bone basis matrices reproducing angle-space poses on the armature."""
    positions, frames = forward_kinematics(FIT_SKELETON, angles, return_frames=True)
    order = bone_order()
    rest = np.array([np.array(obj.data.bones[name].matrix_local) for name, _j, _p in order])
    F, B = len(positions), len(order)
    posed = np.tile(np.eye(4), (F, B, 1, 1))
    for b, (_name, joint, _parent) in enumerate(order):
        if joint == -1:
            posed[:, b, :3, :3] = frames[:, 0] @ rest[b, :3, :3]
            posed[:, b, :3, 3] = positions[:, 0]
        elif joint < -1:  # leaf: rigid with the segment that ends at its joint
            j = -joint - 1
            posed[:, b, :3, :3] = frames[:, j] @ rest[b, :3, :3]
            posed[:, b, :3, 3] = positions[:, j]
        else:
            posed[:, b, :3, :3] = frames[:, joint] @ rest[b, :3, :3]
            posed[:, b, :3, 3] = positions[:, FIT_SKELETON.parents[joint]]
    return basis_matrices(rest, posed, [parent for _name, _joint, parent in order])


def key_channels(action, obj, data_path: str, frames: np.ndarray, values: np.ndarray, group: str) -> None:
    """Key every component of ``values`` (F, K) at ``frames`` (F,) into ``action``, linear, in one bulk write per
    F-curve (keyframe_points.add + foreach_set: 15x faster than keyframe_insert)."""
    values = np.asarray(values, dtype=np.float64).reshape(len(frames), -1)
    for i in range(values.shape[1]):
        fc = _fcurve(action, obj, data_path, i, group)
        fc.keyframe_points.add(len(frames))
        fc.keyframe_points.foreach_set("co", np.c_[frames, values[:, i]].ravel())
        fc.keyframe_points.foreach_set("interpolation", np.full(len(frames), 2))  # LINEAR
        fc.update()


def _fcurve(action, obj, data_path: str, index: int, group: str):
    if hasattr(action, "fcurve_ensure_for_datablock"):  # Blender 4.4+: slotted actions (5.0 has no action.fcurves)
        fc = action.fcurve_ensure_for_datablock(obj, data_path, index=index)
        _group(action, obj, fc, group)
        return fc
    fc = action.fcurves.find(data_path, index=index)
    return fc or action.fcurves.new(data_path, index=index, action_group=group)


def _group(action, obj, fc, name: str) -> None:
    """Group a slotted action's F-curve by bone, as Blender's own keying does (cosmetic: skipped where unsupported)."""
    try:
        from bpy_extras import anim_utils

        bag = anim_utils.action_get_channelbag_for_slot(action, obj.animation_data.action_slot)
        group = bag.groups.get(name) or bag.groups.new(name)
        if fc.group != group:
            fc.group = group
    except (ImportError, AttributeError, RuntimeError, TypeError):
        pass


def key_armature(obj, frames: np.ndarray, angles: AnglePose, name: str | None = None):
    """Key the poses onto ``obj`` in a new action; earlier actions are kept (fake user). Returns the action."""
    basis = pose_matrices(obj, angles)
    order = bone_order()
    anim = obj.animation_data or obj.animation_data_create()
    if anim.action is not None:
        anim.action.use_fake_user = True  # the previous fit stays selectable
    version = 1 + sum(1 for a in bpy.data.actions if a.get(PLAYER_PROP) == obj.get(PLAYER_PROP))
    action = bpy.data.actions.new(name or f"{obj.name} v{version}")
    action[PLAYER_PROP] = obj.get(PLAYER_PROP)
    anim.action = action
    frames = np.asarray(frames, dtype=np.float64)
    for b, (bone, _joint, _parent) in enumerate(order):
        quats = Rotation.from_matrix(basis[:, b, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
        # one hemisphere from frame to frame, so that interpolation takes the short way
        flip = np.cumprod(np.r_[1.0, np.sign(np.sum(quats[1:] * quats[:-1], axis=1) + 1e-12)])
        quats *= flip[:, None]
        channels = [("rotation_quaternion", quats)]
        if b == 0:
            channels.append(("location", basis[:, b, :3, 3]))
        for prop, values in channels:
            key_channels(action, obj, f'pose.bones["{bone}"].{prop}', frames, values, bone)
    return action


def key_error_curves(obj, action, track) -> None:
    """Per-frame E_t (triangulation) and E_s (silhouette) as custom properties keyed on the armature, so the
    Graph Editor shows where a fit is doubtful."""
    curves = {}
    initial = track.extra.get("initial", {})
    if initial.get("E_t") and len(initial["E_t"]) == len(track.frames):
        curves["spacetime_E_t"] = np.asarray(initial["E_t"], dtype=np.float64)
    final = track.extra.get("final", {})
    if final.get("E_s") and len(final["E_s"]) == len(track.frames):
        curves["spacetime_E_s"] = np.asarray(final["E_s"], dtype=np.float64)
    frames = np.asarray(track.frames, dtype=np.float64)
    for prop, values in curves.items():
        obj[prop] = float(values[0])
        fc = _fcurve(action, obj, f'["{prop}"]', 0, "Space-Time Pose errors")
        fc.keyframe_points.add(len(frames))
        fc.keyframe_points.foreach_set("co", np.c_[frames, values].ravel())
        fc.update()


def armature_joints(obj, frames, scale: float = 1.0) -> np.ndarray:
    """(F, 15, 3) world joint positions read back from an armature with these bone names (pose-bone heads).

    Works for the add-on's armatures and for their BVH, FBX and glTF exports re-imported.
    """
    scene = bpy.context.scene
    bones = joint_bones()
    out = np.zeros((len(frames), FIT_SKELETON.n_joints, 3))
    for k, frame in enumerate(frames):
        scene.frame_set(int(frame))
        world = np.array(obj.matrix_world)
        for j, name in bones.items():
            out[k, j] = (world @ np.r_[np.array(obj.pose.bones[name].head), 1.0])[:3] * scale
    return out


def players_from_result(scene, joints, stage: str | None = None) -> list:
    """Build or reuse one armature per player of a joints file and key its frames. Returns the armatures.

    Poses come from the top-level players (the latest stage). The bone lengths
    are each player's mean; a rerun keys a new action on the existing armature.
    """
    from ..core.results.bvh_export import check_span

    for pid, track in joints.players.items():  # every track checked before any object is made
        check_span(track.frames, f"player {pid}")
    objs = []
    for pid, track in joints.players.items():
        if len(track.frames) == 0:
            continue
        angles = FIT_SKELETON.inverse(track.positions)
        lengths = angles.lengths.mean(axis=0)
        obj = find_armature(pid) or build_armature(scene, pid, lengths)
        rest_lengths = FIT_SKELETON.segment_lengths(_rest_from_armature(obj))
        angles = angles.with_lengths(rest_lengths)  # the armature's own lengths (a rerun keeps the old ones)
        action = key_armature(obj, track.frames, angles)
        key_error_curves(obj, action, track)
        objs.append(obj)
    if objs:
        frames = np.concatenate([t.frames for t in joints.players.values() if len(t.frames)])
        scene.frame_start, scene.frame_end = int(frames.min()), int(frames.max())
    return objs


def _rest_from_armature(obj) -> np.ndarray:
    return np.array([np.array(obj.data.bones[name].head_local) for _j, name in sorted(joint_bones().items())])



def export_armature(obj, path, fmt: str, frame_start: int | None = None, frame_end: int | None = None,
                    naming: str = "cmu") -> None:
    """Export one player's armature as BVH (Y up, like the CMU files), FBX or glTF (.glb/.gltf).

    BVH is written by the core (:mod:`addon.core.results.bvh_export`, Y up like the
    CMU files): Blender's own exporter writes the armature's Z-up space as it
    is, which BVH readers, Blender's importer included, show lying down.
    """
    from pathlib import Path

    from ..core.atomic import atomic_path

    scene = bpy.context.scene
    start = scene.frame_start if frame_start is None else frame_start
    end = scene.frame_end if frame_end is None else frame_end
    selected = [o for o in bpy.context.selected_objects]
    active = bpy.context.view_layer.objects.active
    for o in selected:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    from ..blender_env import interrupts_deferred

    try:
        with atomic_path(Path(path)) as tmp, interrupts_deferred():
            if fmt == "bvh":
                from ..core.results.bvh_export import write_bvh

                frames = np.arange(start, end + 1)
                write_bvh(tmp, frames, armature_joints(obj, frames), scene.render.fps / scene.render.fps_base, naming)
                result = {"FINISHED"}
            elif fmt == "fbx":
                result = bpy.ops.export_scene.fbx(filepath=str(tmp), use_selection=True, object_types={"ARMATURE"},
                                                  bake_anim=True, add_leaf_bones=False)
            elif fmt in ("glb", "gltf"):
                result = bpy.ops.export_scene.gltf(filepath=str(tmp), export_format="GLB" if fmt == "glb" else "GLTF_SEPARATE",
                                                   use_selection=True)
            else:
                raise ValueError(f"unknown export format {fmt!r}: bvh, fbx, glb or gltf")
            if result != {"FINISHED"}:
                raise RuntimeError(f"the {fmt} export of {obj.name} failed")
    finally:
        obj.select_set(False)
        for o in selected:
            o.select_set(True)
        bpy.context.view_layer.objects.active = active
