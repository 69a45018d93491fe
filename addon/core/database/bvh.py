"""A vectorised BVH reader for the CMU conversions, and the CMU skeleton's joint positions.

* Reads the hierarchy (offsets, channel orders) and the motion block in one
  ``np.loadtxt``-like pass; forward kinematics runs over all frames at once.
* Both shipped namings: the 31-joint MotionBuilder conversion (``cmu_mb``) and
  the 43-joint Daz conversion (``cmu_daz``) through a name map onto CMU names.
* ``load_clip`` drops the converter's T-pose in frame 1, converts to metres
  and Z up (BVH (x, y, z) -> world (x, -z, y)), resamples to a target frame
  rate (slerp of local rotations, linear root translation) and restores CMU's
  thorax segment (see ``capture-format.md``).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import SpacetimeError
from ..skeleton import BVH_NAME_ALIASES, BVH_TO_WORLD, CMU_SKELETON, CMU_UNIT_METRES

# Daz/Poser conversion names -> CMU MotionBuilder names (shared/data/mocap/cmu_daz/SOURCE.md).
DAZ_TO_CMU = {
    "hip": "Hips", "abdomen": "LowerBack", "chest": "Spine1", "neck": "Neck", "head": "Head",
    "lCollar": "LeftShoulder", "lShldr": "LeftArm", "lForeArm": "LeftForeArm", "lHand": "LeftHand",
    "rCollar": "RightShoulder", "rShldr": "RightArm", "rForeArm": "RightForeArm", "rHand": "RightHand",
    "lButtock": "LHipJoint", "lThigh": "LeftUpLeg", "lShin": "LeftLeg", "lFoot": "LeftFoot",
    "rButtock": "RHipJoint", "rThigh": "RightUpLeg", "rShin": "RightLeg", "rFoot": "RightFoot",
}
DAZ_UNIT_METRES = 0.01  # centimetres


class BVHError(SpacetimeError):
    pass


@dataclass
class BVH:
    """A parsed BVH file: joints in file order (parents before children)."""

    path: Path
    joints: list[str]
    parents: np.ndarray  # (J,) -1 for the root
    offsets: np.ndarray  # (J, 3) file units
    channel_orders: list[str]  # per joint: rotation order like "ZYX" (intrinsic), "" if none
    frame_time: float
    motion: np.ndarray  # (F, C) all channel values, file order
    channel_slices: list[tuple[int, int]]  # (start, count) per joint, into the motion's columns
    channel_names: list[list[str]]  # per joint, e.g. ["Xposition", ..., "Zrotation", ...]

    @property
    def n_frames(self) -> int:
        return len(self.motion)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        return self.joints.index(name)

    def local_rotations(self) -> Rotation:
        """Local rotations as one Rotation of shape (F * J), frame-major."""
        n, j = self.n_frames, len(self.joints)
        quats = np.zeros((n, j, 4))
        quats[..., 3] = 1.0
        for k, order in enumerate(self.channel_orders):
            if not order:
                continue
            start, count = self.channel_slices[k]
            names = self.channel_names[k]
            rot_idx = [start + i for i, c in enumerate(names) if c.endswith("rotation")]
            angles = self.motion[:, rot_idx]
            quats[:, k] = Rotation.from_euler(order.upper(), angles, degrees=True).as_quat()
        return Rotation.from_quat(quats.reshape(-1, 4))

    def root_translation(self) -> np.ndarray:
        """(F, 3) root position channels in file units (zeros if none)."""
        start, _count = self.channel_slices[0]
        names = self.channel_names[0]
        out = np.zeros((self.n_frames, 3))
        for i, c in enumerate(names):
            if c.endswith("position"):
                out[:, "XYZ".index(c[0].upper())] = self.motion[:, start + i]
        return out

    def global_positions(self, local: Rotation | None = None, root: np.ndarray | None = None,
                         offsets: np.ndarray | None = None) -> np.ndarray:
        """(F, J, 3) joint positions in file units and axes, all frames at once."""
        local = self.local_rotations() if local is None else local
        root = self.root_translation() if root is None else root
        offsets = self.offsets if offsets is None else offsets
        n, j = len(root), len(self.joints)
        mats = local.as_matrix().reshape(n, j, 3, 3)
        glob = np.empty_like(mats)
        pos = np.empty((n, j, 3))
        for k in range(j):
            p = self.parents[k]
            if p < 0:
                glob[:, k] = mats[:, k]
                pos[:, k] = root + offsets[k]
            else:
                glob[:, k] = glob[:, p] @ mats[:, k]
                pos[:, k] = pos[:, p] + glob[:, p] @ offsets[k]
        return pos


def parse_bvh(path: str | Path) -> BVH:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise BVHError(f"cannot read BVH file {path}: {exc}") from None
    head, sep, motion_text = text.partition("MOTION")
    if not sep:
        raise BVHError(f"{path}: no MOTION section")
    tokens = head.split()
    joints, parents, offsets, orders, slices, channel_names = [], [], [], [], [], []
    stack: list[int] = []
    n_channels = 0
    i = 0
    pending = None
    try:
        while i < len(tokens):
            tok = tokens[i]
            if tok in ("ROOT", "JOINT"):
                pending = tokens[i + 1]
                i += 2
            elif tok == "End":
                pending = "__end__"
                i += 2
            elif tok == "{":
                if pending == "__end__":
                    stack.append(-2)  # an end site: its offset is skipped
                else:
                    joints.append(pending)
                    parents.append(stack[-1] if stack else -1)
                    offsets.append([0.0, 0.0, 0.0])
                    orders.append("")
                    slices.append((n_channels, 0))
                    channel_names.append([])
                    stack.append(len(joints) - 1)
                pending = None
                i += 1
            elif tok == "}":
                stack.pop()
                i += 1
            elif tok == "OFFSET":
                if stack and stack[-1] >= 0:
                    offsets[stack[-1]] = [float(v) for v in tokens[i + 1:i + 4]]
                i += 4
            elif tok == "CHANNELS":
                count = int(tokens[i + 1])
                names = tokens[i + 2:i + 2 + count]
                k = stack[-1]
                slices[k] = (n_channels, count)
                channel_names[k] = names
                orders[k] = "".join(c[0].upper() for c in names if c.lower().endswith("rotation"))
                n_channels += count
                i += 2 + count
            elif tok == "HIERARCHY":
                i += 1
            else:
                raise BVHError(f"{path}: unexpected token {tok!r} in the hierarchy")
    except (IndexError, ValueError) as exc:
        raise BVHError(f"{path}: malformed hierarchy ({exc})") from None
    lines = motion_text.strip().splitlines()
    try:
        n_frames = int(lines[0].split(":")[1])
        frame_time = float(lines[1].split(":")[1])
        values = np.array(" ".join(lines[2:2 + n_frames]).split(), dtype=np.float64)
        motion = values.reshape(n_frames, n_channels)
    except (IndexError, ValueError) as exc:
        raise BVHError(f"{path}: malformed MOTION section ({exc})") from None
    return BVH(path, joints, np.array(parents), np.array(offsets), orders, frame_time, motion, slices, channel_names)


def file_checksum(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


# --------------------------------------------------------------------------- #
# Clips on the CMU skeleton
# --------------------------------------------------------------------------- #
@dataclass
class Clip:
    """A motion on the canonical CMU skeleton, resampled, in world metres (Z up)."""

    name: str
    source: Path
    fps: float
    positions: np.ndarray  # (F, 31, 3) CMU_SKELETON joints, world metres
    global_rotations: np.ndarray  # (F, 31, 3, 3) world rotation of each joint relative to the zero pose
    rest_offsets: np.ndarray  # (31, 3) zero-pose offsets in world metres (thorax restored)
    has_joint: np.ndarray  # (31,) bool: the source animates this joint

    @property
    def n_frames(self) -> int:
        return len(self.positions)


def _naming(bvh: BVH) -> tuple[dict[str, str], float]:
    if "Hips" in bvh.joints:
        return {n: BVH_NAME_ALIASES.get(n, n) for n in bvh.joints}, CMU_UNIT_METRES
    if "hip" in bvh.joints:
        return dict(DAZ_TO_CMU), DAZ_UNIT_METRES
    raise BVHError(f"{bvh.path}: neither the CMU MotionBuilder nor the Daz naming (no Hips or hip joint)")


def _slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Vectorised quaternion slerp; q (..., 4), t broadcast over the leading axes."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin = np.sin(theta)
    small = sin < 1e-9
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(small, 1.0, sin))
    w1 = np.where(small, t, np.sin(t * theta) / np.where(small, 1.0, sin))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample_times(n_frames: int, frame_time: float, fps: float, start_time: float = 0.0) -> np.ndarray:
    """Sample times (seconds from the first kept frame) of a clip of ``n_frames`` resampled to ``fps``."""
    duration = (n_frames - 1) * frame_time
    return np.arange(start_time, duration + 1e-9, 1.0 / fps)


def resampled_frame_count(path: str | Path, fps: float, drop_first: bool = True) -> int:
    """How many frames :func:`load_clip` gives, read from the MOTION header alone (no parsing of the motion)."""
    n_frames = frame_time = None
    with open(path, encoding="utf-8", errors="replace") as f:
        for line in f:
            key = line.strip().lower()
            if key.startswith("frames:"):
                n_frames = int(key.split(":")[1])
            elif key.startswith("frame time:"):
                frame_time = float(key.split(":")[1])
                break
    if n_frames is None or frame_time is None:
        raise BVHError(f"{path}: no MOTION header")
    return len(resample_times(n_frames - int(drop_first), frame_time, fps))


def resample(bvh: BVH, fps: float, drop_first: bool = True, start_time: float = 0.0) -> tuple[Rotation, np.ndarray]:
    """Local rotations (F' * J) and root translation (F', 3) at ``fps``, starting at the first kept frame."""
    local = bvh.local_rotations().as_quat().reshape(bvh.n_frames, len(bvh.joints), 4)
    root = bvh.root_translation()
    if drop_first:
        local, root = local[1:], root[1:]
    n = len(root)
    if n < 1:
        raise BVHError(f"{bvh.path}: no frames after the T-pose")
    times = resample_times(n, bvh.frame_time, fps, start_time)
    src = times / bvh.frame_time
    i0 = np.clip(np.floor(src).astype(int), 0, n - 1)
    i1 = np.clip(i0 + 1, 0, n - 1)
    t = (src - i0)[:, None]
    q = _slerp(local[i0], local[i1], t[:, :, None])
    r = root[i0] * (1 - t) + root[i1] * t
    return Rotation.from_quat(q.reshape(-1, 4)), r


def load_clip(path: str | Path, fps: float = 25.0, restore_thorax: bool = True, start_time: float = 0.0) -> Clip:
    """A BVH clip on the canonical CMU skeleton (see the module doc)."""
    bvh = parse_bvh(path)
    names, unit = _naming(bvh)
    local, root = resample(bvh, fps, start_time=start_time)
    n = len(root)
    src_mats = local.as_matrix().reshape(n, len(bvh.joints), 3, 3)
    src_glob = np.empty_like(src_mats)
    for k in range(len(bvh.joints)):
        p = bvh.parents[k]
        src_glob[:, k] = src_mats[:, k] if p < 0 else src_glob[:, p] @ src_mats[:, k]

    J = CMU_SKELETON.n_joints
    has = np.zeros(J, bool)
    glob_world = np.tile(np.eye(3), (n, J, 1, 1))
    rest = np.zeros((J, 3))
    src_index = {}
    for k, name in enumerate(bvh.joints):
        cmu = names.get(name)
        if cmu in CMU_SKELETON._index:
            src_index[CMU_SKELETON.index(cmu)] = k
    # World rotations: A G A^T maps the BVH-axes rotation into world axes.
    A = BVH_TO_WORLD
    for j in range(J):
        if j in src_index:
            has[j] = True
            glob_world[:, j] = A @ src_glob[:, src_index[j]] @ A.T
        else:  # not animated by this source: rigid with its parent
            glob_world[:, j] = glob_world[:, CMU_SKELETON.parents[j]]
    # Zero-pose offsets of the CMU skeleton (world metres), from the source where it has the joint pair.
    src_rest = bvh.global_positions(Rotation.identity(len(bvh.joints)), np.zeros((1, 3)))[0]
    for j in range(1, J):
        if j not in src_index:
            continue  # a joint the source lacks sits on its parent; its child takes the whole offset
        a = CMU_SKELETON.parents[j]
        while a not in src_index:
            a = CMU_SKELETON.parents[a]
        rest[j] = A @ (src_rest[src_index[j]] - src_rest[src_index[a]]) * unit
    if restore_thorax and names.get("Neck") == "Neck":  # the MotionBuilder conversion's collapsed thorax
        spine1 = rest[CMU_SKELETON.index("Spine1")].copy()
        for name in ("Neck", "LeftShoulder", "RightShoulder"):
            rest[CMU_SKELETON.index(name)] = spine1
    positions = np.empty((n, J, 3))
    positions[:, 0] = (root + bvh.offsets[0]) @ A.T * unit
    for j in range(1, J):
        p = CMU_SKELETON.parents[j]
        positions[:, j] = positions[:, p] + glob_world[:, p] @ rest[j]
    return Clip(Path(path).stem, Path(path), fps, positions, glob_world, rest, has)


# --------------------------------------------------------------------------- #
# Proportions
# --------------------------------------------------------------------------- #
# The CMU offsets that make up each capture-format segment (the segment ending at the named joint).
_SEGMENT_OFFSETS = {
    "thorax": ("LowerBack", "Spine", "Spine1", "Neck", "LeftShoulder", "RightShoulder"),
    "head": ("Neck1", "Head"),
    "l_shoulder": ("LeftArm",), "r_shoulder": ("RightArm",),
    "l_elbow": ("LeftForeArm",), "r_elbow": ("RightForeArm",),
    "l_wrist": ("LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb"),
    "r_wrist": ("RightHand", "RightFingerBase", "RightHandFinger1", "RThumb"),
    "l_hip": ("LHipJoint", "LeftUpLeg"), "r_hip": ("RHipJoint", "RightUpLeg"),
    "l_knee": ("LeftLeg",), "r_knee": ("RightLeg",),
    "l_ankle": ("LeftFoot", "LeftToeBase"), "r_ankle": ("RightFoot", "RightToeBase"),
}


def rest_positions(rest_offsets: np.ndarray) -> np.ndarray:
    """(31, 3) the CMU joints in the zero pose, root at the origin."""
    out = np.zeros((CMU_SKELETON.n_joints, 3))
    for j in range(1, CMU_SKELETON.n_joints):
        out[j] = out[CMU_SKELETON.parents[j]] + rest_offsets[j]
    return out


def segment_lengths(rest_offsets: np.ndarray) -> np.ndarray:
    """(15,) the capture-format segment lengths of a skeleton (FIT_SKELETON order, 0 for the pelvis)."""
    from ..skeleton import FIT_SKELETON, cmu_to_fit

    return FIT_SKELETON.segment_lengths(cmu_to_fit(rest_positions(rest_offsets))[None])[0]


def reproportioned(clip: Clip, lengths: np.ndarray, iterations: int = 6) -> Clip:
    """The same motion (every joint's rotation, the root's path) on a skeleton with other segment lengths.

    ``lengths`` (15,) are capture-format segment lengths; each one scales the CMU offsets along it. The Daz
    conversions carry a generic figure's offsets (their SOURCE.md), so the database gives them a real subject's
    proportions this way, and the benchmark's generator varies its bodies' proportions with it.
    """
    from ..skeleton import FIT_SKELETON

    target = np.asarray(lengths, dtype=np.float64)
    rest = clip.rest_offsets.copy()
    for _ in range(iterations):
        current = segment_lengths(rest)
        for segment, joints in _SEGMENT_OFFSETS.items():
            k = FIT_SKELETON.index(segment)
            if current[k] > 1e-6:
                for name in joints:
                    rest[CMU_SKELETON.index(name)] *= target[k] / current[k]
    positions = np.empty_like(clip.positions)
    positions[:, 0] = clip.positions[:, 0]
    for j in range(1, CMU_SKELETON.n_joints):
        p = CMU_SKELETON.parents[j]
        positions[:, j] = positions[:, p] + clip.global_rotations[:, p] @ rest[j]
    return Clip(clip.name, clip.source, clip.fps, positions, clip.global_rotations, rest, clip.has_joint)
