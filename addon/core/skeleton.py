"""Skeletons and the paper's angle space (Germann et al. 2011, section IV).

Two skeletons share one machinery:

* ``CMU_SKELETON``: the 31 joints of the CMU MotionBuilder conversion, named as
  in MakeHuman's ``cmu_mb`` rig (``LeftHandFinger1`` where the BVH says
  ``LeftHandIndex1``).
* ``FIT_SKELETON``: the 15 joints of the capture format (pelvis, thorax, head,
  shoulders, elbows, wrists, hips, knees, ankles), the level at which poses are
  triangulated, compared with the database and optimised.

Angle space
-----------
A pose is a root position, a root orientation (a rotation vector: three
angles) and, for every other joint, a *swing* of two angles and a length for
the segment from its parent to it. Every segment has a fixed reference
direction, the direction it has in the reference pose (standing, arms out
sideways, facing -Y, Z up: CMU's zero pose under the BVH-to-world map
(x, y, z) -> (x, -z, y)). Frames are world-aligned in the reference pose.

Forward kinematics walks the tree: a segment's frame is its parent's frame
turned by the swing rotation ``exp(alpha * e_a + beta * e_b)``, where
``(e_a, e_b)`` is a fixed basis perpendicular to the reference direction, and
the child joint sits ``length`` along the turned reference direction. Swings
have no twist, so two angles per bone are all a joint position needs, as in
the paper.

The root orientation is defined by the pose itself (so the inverse is unique):
its X axis is the direction from the right to the left hip, and its Z axis is
as close to the pelvis-to-thorax direction as that allows. In the reference
pose it is the identity.

Everything is vectorised over N poses; the loop runs over the joints of the
tree (31 at most), never over poses.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

_EPS = 1e-12


# --------------------------------------------------------------------------- #
# Skeleton definition
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class Skeleton:
    """A joint tree with reference directions and the root-frame convention.

    ``parents[j] < j`` for every non-root joint (topological order), and joint
    0 is the root.
    """

    name: str
    joints: tuple[str, ...]
    parents: np.ndarray
    reference_directions: np.ndarray
    lateral_pair: tuple[int, int]  # (left, right) joints whose difference is the root X axis
    up_joint: int  # joint whose offset from the root gives the root Z axis
    mirror: np.ndarray = field(repr=False)  # index permutation left <-> right
    arm_swap: tuple[tuple[int, int], ...] = ()
    leg_swap: tuple[tuple[int, int], ...] = ()

    def __post_init__(self):
        parents = np.asarray(self.parents, dtype=np.int64)
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents[1:] >= np.arange(1, len(parents))):
            raise ValueError(f"{self.name}: joints must be in topological order with the root first")
        ref = np.asarray(self.reference_directions, dtype=np.float64)
        norms = np.linalg.norm(ref[1:], axis=1)
        if np.any(norms < 1e-9):
            raise ValueError(f"{self.name}: every non-root joint needs a reference direction")
        ref = ref.copy()
        ref[1:] /= norms[:, None]
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "reference_directions", ref)
        object.__setattr__(self, "mirror", np.asarray(self.mirror, dtype=np.int64))
        object.__setattr__(self, "_swing_basis", _swing_basis(ref))
        object.__setattr__(self, "_index", {n: i for i, n in enumerate(self.joints)})

    # -- lookups ---------------------------------------------------------- #
    @property
    def n_joints(self) -> int:
        return len(self.joints)

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"{self.name} skeleton has no joint {name!r}") from None

    @property
    def swing_basis(self) -> np.ndarray:
        """(J, 2, 3): the two unit axes ``e_a, e_b`` perpendicular to each reference direction."""
        return self._swing_basis

    @property
    def segments(self) -> np.ndarray:
        """(J-1, 2) pairs (parent, child) for every non-root joint."""
        child = np.arange(1, self.n_joints)
        return np.stack([self.parents[1:], child], axis=1)

    # -- kinematics -------------------------------------------------------- #
    def forward(self, pose: "AnglePose") -> np.ndarray:
        """Joint positions (N, J, 3) of angle-space poses."""
        return forward_kinematics(self, pose)

    def inverse(self, positions: np.ndarray) -> "AnglePose":
        """Angle-space poses of joint positions (N, J, 3) (or (J, 3))."""
        return inverse_kinematics(self, positions)

    def segment_lengths(self, positions: np.ndarray) -> np.ndarray:
        """(N, J) distance of each joint from its parent; 0 for the root."""
        positions = np.asarray(positions, dtype=np.float64)
        lengths = np.zeros(positions.shape[:-1])
        lengths[..., 1:] = np.linalg.norm(positions[..., 1:, :] - positions[..., self.parents[1:], :], axis=-1)
        return lengths

    # -- left / right ------------------------------------------------------ #
    def swap_limbs(self, positions: np.ndarray, arms: bool = False, legs: bool = False) -> np.ndarray:
        """Exchange the left and right labels of the arms and/or legs.

        This is what a silhouette cannot tell apart: the same 3D points with
        the limb labels exchanged (below the shoulders and hips).
        """
        out = np.array(positions, dtype=np.float64, copy=True)
        pairs = (self.arm_swap if arms else ()) + (self.leg_swap if legs else ())
        for left, right in pairs:
            out[..., [left, right], :] = out[..., [right, left], :]
        return out

    def mirror_positions(self, positions: np.ndarray) -> np.ndarray:
        """Reflect poses through the root's sagittal plane and relabel left <-> right.

        The mirrored pose is a valid pose of the same skeleton (a left step
        becomes a right step); it is used to double a database and to test
        left/right handling.
        """
        positions = np.asarray(positions, dtype=np.float64)
        pose = self.inverse(positions)
        frames = Rotation.from_rotvec(pose.root_rotation.reshape(-1, 3)).as_matrix().reshape(pose.root_rotation.shape[:-1] + (3, 3))
        root = positions[..., :1, :]
        local = np.einsum("...ji,...kj->...ki", frames, positions - root)
        local[..., 0] *= -1.0
        mirrored = np.einsum("...ij,...kj->...ki", frames, local) + root
        return mirrored[..., self.mirror, :]


def _swing_basis(reference: np.ndarray) -> np.ndarray:
    """Two unit axes perpendicular to each reference direction (deterministic)."""
    basis = np.zeros((len(reference), 2, 3))
    forward = np.array([0.0, -1.0, 0.0])
    up = np.array([0.0, 0.0, 1.0])
    for j, r in enumerate(reference):
        if j == 0 or not np.any(r):
            basis[j] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
            continue
        helper = forward if abs(r @ forward) < 0.9 else up
        e_a = np.cross(r, helper)
        e_a /= np.linalg.norm(e_a)
        basis[j] = [e_a, np.cross(r, e_a)]
    return basis


# --------------------------------------------------------------------------- #
# Angle-space poses
# --------------------------------------------------------------------------- #
@dataclass
class AnglePose:
    """N poses in angle space.

    root_position (N, 3) metres; root_rotation (N, 3) rotation vector in
    radians; swing (N, J, 2) radians (row 0, the root, is zero); lengths (N, J)
    metres (entry 0 is zero).
    """

    root_position: np.ndarray
    root_rotation: np.ndarray
    swing: np.ndarray
    lengths: np.ndarray

    def __len__(self) -> int:
        return len(self.root_position)

    def __getitem__(self, item) -> "AnglePose":
        return AnglePose(self.root_position[item], self.root_rotation[item], self.swing[item], self.lengths[item])

    def copy(self) -> "AnglePose":
        return AnglePose(self.root_position.copy(), self.root_rotation.copy(), self.swing.copy(), self.lengths.copy())

    def with_lengths(self, lengths: np.ndarray) -> "AnglePose":
        """The same angles on other segment lengths ((J,) shared, or (N, J))."""
        lengths = np.broadcast_to(np.asarray(lengths, dtype=np.float64), self.lengths.shape).copy()
        return AnglePose(self.root_position.copy(), self.root_rotation.copy(), self.swing.copy(), lengths)

    @staticmethod
    def concatenate(poses: Sequence["AnglePose"]) -> "AnglePose":
        return AnglePose(*(np.concatenate([getattr(p, f) for p in poses]) for f in ("root_position", "root_rotation", "swing", "lengths")))


def swing_rotations(skeleton: Skeleton, swing: np.ndarray) -> np.ndarray:
    """(N, J, 3, 3) rotation matrices of the swings (N, J, 2)."""
    swing = np.asarray(swing, dtype=np.float64)
    vectors = np.einsum("njk,jkd->njd", swing, skeleton.swing_basis)
    flat = Rotation.from_rotvec(vectors.reshape(-1, 3)).as_matrix()
    return flat.reshape(swing.shape[:-1] + (3, 3))


def forward_kinematics(skeleton: Skeleton, pose: AnglePose, return_frames: bool = False):
    """Joint positions (N, J, 3) from angle-space poses (vectorised over N).

    With ``return_frames`` also the segments' world frames (N, J, 3, 3): row j
    is the frame of the segment ending at joint j (the root's orientation for j = 0).
    """
    root_position = np.atleast_2d(np.asarray(pose.root_position, dtype=np.float64))
    n = len(root_position)
    swing = np.asarray(pose.swing, dtype=np.float64).reshape(n, skeleton.n_joints, 2)
    lengths = np.asarray(pose.lengths, dtype=np.float64).reshape(n, skeleton.n_joints)
    frames = np.empty((n, skeleton.n_joints, 3, 3))
    frames[:, 0] = Rotation.from_rotvec(np.asarray(pose.root_rotation, dtype=np.float64).reshape(n, 3)).as_matrix()
    turns = swing_rotations(skeleton, swing)
    positions = np.empty((n, skeleton.n_joints, 3))
    positions[:, 0] = root_position
    ref = skeleton.reference_directions
    for j in range(1, skeleton.n_joints):
        p = skeleton.parents[j]
        frames[:, j] = frames[:, p] @ turns[:, j]
        positions[:, j] = positions[:, p] + lengths[:, j, None] * (frames[:, j] @ ref[j])
    return (positions, frames) if return_frames else positions


def root_frames(skeleton: Skeleton, positions: np.ndarray) -> np.ndarray:
    """(N, 3, 3) root orientation defined by the hips and the up joint (see module doc)."""
    left, right = skeleton.lateral_pair
    lateral = positions[:, left] - positions[:, right]
    up = positions[:, skeleton.up_joint] - positions[:, 0]
    x_axis = _normalise(lateral, fallback=np.array([1.0, 0.0, 0.0]))
    y_axis = np.cross(_normalise(up, fallback=np.array([0.0, 0.0, 1.0])), x_axis)
    # The up joint collinear with the hips is degenerate: keep a level frame.
    y_axis = _normalise(y_axis, fallback=np.array([0.0, 1.0, 0.0]))
    z_axis = np.cross(x_axis, y_axis)
    return np.stack([x_axis, y_axis, z_axis], axis=-1)


def inverse_kinematics(skeleton: Skeleton, positions: np.ndarray) -> AnglePose:
    """Angle-space poses of joint positions (N, J, 3); exact inverse of :func:`forward_kinematics`.

    A segment of zero length has no direction: its swing is set to zero and
    its frame is its parent's.
    """
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim == 2:
        positions = positions[None]
    n, n_joints, _ = positions.shape
    if n_joints != skeleton.n_joints:
        raise ValueError(f"{skeleton.name} skeleton has {skeleton.n_joints} joints, positions have {n_joints}")
    frames = np.empty((n, n_joints, 3, 3))
    frames[:, 0] = root_frames(skeleton, positions)
    swing = np.zeros((n, n_joints, 2))
    lengths = skeleton.segment_lengths(positions)
    ref = skeleton.reference_directions
    basis = skeleton.swing_basis
    for j in range(1, n_joints):
        p = skeleton.parents[j]
        offset = positions[:, j] - positions[:, p]
        local = np.einsum("nji,nj->ni", frames[:, p], offset)  # F_p^T @ offset
        has_length = lengths[:, j] > 1e-9
        direction = np.where(has_length[:, None], local / np.maximum(lengths[:, j, None], _EPS), ref[j])
        vectors = _rotation_vector_between(ref[j], direction, basis[j, 0])
        swing[:, j] = vectors @ basis[j].T
        turn = Rotation.from_rotvec(vectors).as_matrix()
        frames[:, j] = frames[:, p] @ turn
    root_rotation = Rotation.from_matrix(frames[:, 0]).as_rotvec()
    return AnglePose(positions[:, 0].copy(), root_rotation, swing, lengths)


def _rotation_vector_between(reference: np.ndarray, directions: np.ndarray, fallback_axis: np.ndarray) -> np.ndarray:
    """Minimal rotation vectors (N, 3) taking unit ``reference`` onto unit ``directions``."""
    cross = np.cross(reference, directions)
    sin = np.linalg.norm(cross, axis=1)
    cos = directions @ reference
    angle = np.arctan2(sin, cos)
    axis = np.where(sin[:, None] > 1e-12, cross / np.maximum(sin, _EPS)[:, None], fallback_axis)
    return axis * angle[:, None]


def _normalise(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, v / np.maximum(norm, _EPS), fallback)


# --------------------------------------------------------------------------- #
# The two skeletons
# --------------------------------------------------------------------------- #
# BVH (Y up, +Z forward) to world (Z up): (x, y, z) -> (x, -z, y).
BVH_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CMU_UNIT_METRES = 0.056444  # (1 / 0.45) inch, CMU's length unit in the MotionBuilder conversion

_UP = (0.0, 0.0, 1.0)

# (name, parent, reference direction for the LEFT side; right side mirrors x)
_CMU_DEFINITION = [
    ("Hips", None, (0.0, 0.0, 0.0)),
    ("LHipJoint", "Hips", (0.66, -0.25, -0.71)),
    ("LeftUpLeg", "LHipJoint", (0.66, -0.25, -0.71)),
    ("LeftLeg", "LeftUpLeg", (0.34, 0.0, -0.94)),
    ("LeftFoot", "LeftLeg", (0.34, 0.0, -0.94)),
    ("LeftToeBase", "LeftFoot", (0.09, -0.97, -0.24)),
    ("RHipJoint", "Hips", None),
    ("RightUpLeg", "RHipJoint", None),
    ("RightLeg", "RightUpLeg", None),
    ("RightFoot", "RightLeg", None),
    ("RightToeBase", "RightFoot", None),
    ("LowerBack", "Hips", _UP),
    ("Spine", "LowerBack", _UP),
    ("Spine1", "Spine", _UP),
    ("Neck", "Spine1", _UP),
    ("Neck1", "Neck", _UP),
    ("Head", "Neck1", _UP),
    ("LeftShoulder", "Spine1", _UP),
    ("LeftArm", "LeftShoulder", (0.97, 0.05, 0.24)),
    ("LeftForeArm", "LeftArm", (1.0, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (1.0, 0.0, 0.0)),
    ("LeftFingerBase", "LeftHand", (1.0, 0.0, 0.0)),
    ("LeftHandFinger1", "LeftFingerBase", (1.0, 0.0, 0.0)),
    ("LThumb", "LeftHand", (0.71, -0.71, 0.0)),
    ("RightShoulder", "Spine1", None),
    ("RightArm", "RightShoulder", None),
    ("RightForeArm", "RightArm", None),
    ("RightHand", "RightForeArm", None),
    ("RightFingerBase", "RightHand", None),
    ("RightHandFinger1", "RightFingerBase", None),
    ("RThumb", "RightHand", None),
]

# The BVH conversion spells one joint differently from MakeHuman's rig.
BVH_NAME_ALIASES = {"LeftHandIndex1": "LeftHandFinger1", "RightHandIndex1": "RightHandFinger1"}

FIT_JOINTS = (
    "pelvis", "thorax", "head",
    "l_shoulder", "l_elbow", "l_wrist", "r_shoulder", "r_elbow", "r_wrist",
    "l_hip", "l_knee", "l_ankle", "r_hip", "r_knee", "r_ankle",
)

# The capture format's joints and where they are on the CMU skeleton.
FIT_TO_CMU = {
    "pelvis": "Hips", "thorax": "Neck", "head": "Head",
    "l_shoulder": "LeftArm", "l_elbow": "LeftForeArm", "l_wrist": "LeftHand",
    "r_shoulder": "RightArm", "r_elbow": "RightForeArm", "r_wrist": "RightHand",
    "l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot",
    "r_hip": "RightUpLeg", "r_knee": "RightLeg", "r_ankle": "RightFoot",
}

# (name, parent, reference direction for the LEFT side; right side mirrors x)
_FIT_DEFINITION = [
    ("pelvis", None, (0.0, 0.0, 0.0)),
    ("thorax", "pelvis", _UP),
    ("head", "thorax", _UP),
    ("l_shoulder", "thorax", (0.97, 0.05, 0.24)),
    ("l_elbow", "l_shoulder", (1.0, 0.0, 0.0)),
    ("l_wrist", "l_elbow", (1.0, 0.0, 0.0)),
    ("r_shoulder", "thorax", None),
    ("r_elbow", "r_shoulder", None),
    ("r_wrist", "r_elbow", None),
    ("l_hip", "pelvis", (0.66, -0.25, -0.71)),
    ("l_knee", "l_hip", (0.34, 0.0, -0.94)),
    ("l_ankle", "l_knee", (0.34, 0.0, -0.94)),
    ("r_hip", "pelvis", None),
    ("r_knee", "r_hip", None),
    ("r_ankle", "r_knee", None),
]


def _mirror_name(name: str) -> str:
    for a, b in (("Left", "Right"), ("l_", "r_"), ("LHip", "RHip"), ("LThumb", "RThumb")):
        if name.startswith(a):
            return b + name[len(a):]
        if name.startswith(b):
            return a + name[len(b):]
    return name


def _mirror_x(v):
    return (-v[0], v[1], v[2])


def _build(name, definition, lateral_pair, up_joint, arm_joints, leg_joints) -> Skeleton:
    names = [d[0] for d in definition]
    index = {n: i for i, n in enumerate(names)}
    table = {d[0]: d for d in definition}
    directions = []
    for joint, _parent, direction in definition:
        if direction is None:  # right side: mirror of the left
            direction = _mirror_x(table[_mirror_name(joint)][2])
        directions.append(direction)
    parents = [-1 if d[1] is None else index[d[1]] for d in definition]
    mirror = [index[_mirror_name(n)] for n in names]

    def pairs(joints):
        return tuple((index[j], index[_mirror_name(j)]) for j in joints)

    return Skeleton(
        name=name,
        joints=tuple(names),
        parents=np.array(parents),
        reference_directions=np.array(directions, dtype=np.float64),
        lateral_pair=(index[lateral_pair[0]], index[lateral_pair[1]]),
        up_joint=index[up_joint],
        mirror=np.array(mirror),
        arm_swap=pairs(arm_joints),
        leg_swap=pairs(leg_joints),
    )


CMU_SKELETON = _build(
    "cmu_mb", _CMU_DEFINITION, ("LeftUpLeg", "RightUpLeg"), "Neck",
    arm_joints=("LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb"),
    leg_joints=("LeftLeg", "LeftFoot", "LeftToeBase"),
)


FIT_SKELETON = _build(
    "fit15", _FIT_DEFINITION, ("l_hip", "r_hip"), "thorax",
    arm_joints=("l_elbow", "l_wrist"),
    leg_joints=("l_knee", "l_ankle"),
)

# Index of each capture-format joint in the CMU skeleton, in FIT_JOINTS order.
FIT_FROM_CMU_INDEX = np.array([CMU_SKELETON.index(FIT_TO_CMU[j]) for j in FIT_JOINTS])


def cmu_to_fit(positions: np.ndarray) -> np.ndarray:
    """The 15 capture-format joints (..., 15, 3) of CMU-skeleton positions (..., 31, 3)."""
    return np.asarray(positions)[..., FIT_FROM_CMU_INDEX, :]


def bone_lengths(skeleton: Skeleton, positions: np.ndarray) -> np.ndarray:
    """Mean segment lengths (J,) over a sequence of positions (N, J, 3)."""
    return skeleton.segment_lengths(positions).reshape(-1, skeleton.n_joints).mean(axis=0)
