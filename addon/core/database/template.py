"""The template body: the MakeHuman base mesh (body vertices only) with its ``cmu_mb`` rig and skin weights.

Read from ``data/makehuman`` (CC0, see its SOURCE.md). Coordinates are
converted once to Blender's (metres, Z up): OBJ (x, y, z) decimetres ->
(x, -z, y) * 0.1. Also the retargeting of CMU motion onto the template by
aligning rest bone directions (MakeHuman's rest is an A-pose, CMU's zero pose a
T-pose), as per-bone armature-space pose matrices, and linear blend skinning
in numpy (the run-time stages render label images from it).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .bvh import rest_positions
from ..skeleton import CMU_SKELETON, FIT_SKELETON, forward_kinematics

DATA = Path(__file__).resolve().parents[3] / "data" / "makehuman"  # addon/core/database/template.py
BODY_VERTEX_COUNT = 13380  # vertices 0..13379 are the human; the rest are helpers (joint cubes, eyes, hair)
_OBJ_TO_BLENDER = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]) * 0.1


@dataclass
class Template:
    vertices: np.ndarray  # (V, 3) rest positions, metres
    triangles: np.ndarray  # (T, 3) int32
    weights: np.ndarray  # (V, J) float32, rows sum to 1, columns in CMU_SKELETON order
    heads: np.ndarray  # (J, 3) bone heads (joint positions) at rest
    tails: np.ndarray  # (J, 3) bone tails at rest
    rolls: np.ndarray  # (J,) bone rolls, radians
    connected: np.ndarray  # (J,) bool


def template_from_database(db) -> Template:
    """The template a pose database was built with (stored in it for the run-time stages)."""
    heads = np.asarray(db.template_heads, dtype=np.float64)
    return Template(np.asarray(db.template_vertices, dtype=np.float64), np.asarray(db.template_triangles),
                    np.asarray(db.template_weights, dtype=np.float32), heads, np.asarray(db.template_tails, dtype=np.float64),
                    np.zeros(len(heads)), np.zeros(len(heads), bool))


def template_arrays(template: Template) -> dict:
    """The arrays a pose database stores of its template (what :func:`template_from_database` reads back), and the
    template's capture-format segment lengths at rest."""
    rest = template_joints(template, np.tile(np.eye(3), (1, len(template.heads), 1, 1)), template.heads[None])
    return {"template_vertices": template.vertices.astype(np.float32), "template_triangles": template.triangles,
            "template_weights": template.weights, "template_heads": template.heads, "template_tails": template.tails,
            "template_fit_lengths": FIT_SKELETON.segment_lengths(rest)[0]}


def _read_obj_body(path: Path) -> tuple[np.ndarray, np.ndarray]:
    verts = []
    faces = []
    group = None
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.startswith("v "):
                verts.append(line.split()[1:4])
            elif line.startswith("g "):
                group = line.split(maxsplit=1)[1].strip()
            elif line.startswith("f ") and group == "body":
                faces.append([int(tok.split("/")[0]) - 1 for tok in line.split()[1:]])
    vertices = np.array(verts, dtype=np.float64) @ _OBJ_TO_BLENDER.T
    tris = []
    for face in faces:  # fan-triangulate quads (and any n-gon)
        for k in range(1, len(face) - 1):
            tris.append((face[0], face[k], face[k + 1]))
    return vertices, np.array(tris, dtype=np.int32)


def _strategy_position(spec: dict, all_vertices: np.ndarray, groups: dict) -> np.ndarray:
    strategy = spec.get("strategy")
    if strategy == "CUBE":
        ranges = groups.get(spec["cube_name"])
        if ranges:
            idx = np.concatenate([np.arange(a, b + 1) for a, b in ranges])
            return all_vertices[idx].mean(axis=0)
    elif strategy == "MEAN":
        return all_vertices[spec["vertex_indices"]].mean(axis=0)
    elif strategy == "VERTEX":
        return all_vertices[spec["vertex_index"]]
    return np.asarray(spec["default_position"], dtype=np.float64)


def load_template(data_dir: Path = DATA) -> Template:
    data_dir = Path(data_dir)
    files = {n: data_dir / n for n in ("base.obj", "rig.cmu_mb.json", "weights.cmu_mb.json", "basemesh_vertex_groups.json")}
    all_vertices, triangles = _read_obj_body(files["base.obj"])
    rig = json.loads(files["rig.cmu_mb.json"].read_text())
    groups = json.loads(files["basemesh_vertex_groups.json"].read_text())
    weights_in = json.loads(files["weights.cmu_mb.json"].read_text())["weights"]
    J = CMU_SKELETON.n_joints
    heads, tails = np.zeros((J, 3)), np.zeros((J, 3))
    rolls, connected = np.zeros(J), np.zeros(J, bool)
    for j, name in enumerate(CMU_SKELETON.joints):
        bone = rig[name]
        heads[j] = _strategy_position(bone["head"], all_vertices, groups)
        tails[j] = _strategy_position(bone["tail"], all_vertices, groups)
        rolls[j] = bone["roll"]
        connected[j] = bone["use_connect"]
        parent = CMU_SKELETON.parents[j]
        expected = CMU_SKELETON.joints[parent] if parent >= 0 else ""
        if bone["parent"] != expected:
            raise ValueError(f"rig bone {name} has parent {bone['parent']!r}, the CMU skeleton says {expected!r}")
    weights = np.zeros((BODY_VERTEX_COUNT, J), dtype=np.float32)
    for name, pairs in weights_in.items():
        if name not in CMU_SKELETON._index:
            continue
        arr = np.asarray(pairs, dtype=np.float64)
        idx = arr[:, 0].astype(int)
        keep = idx < BODY_VERTEX_COUNT
        weights[idx[keep], CMU_SKELETON.index(name)] += arr[keep, 1]
    total = weights.sum(axis=1, keepdims=True)
    unweighted = total[:, 0] <= 0
    weights[unweighted, 0] = 1.0  # none here; kept so that skinning never divides by zero
    weights /= weights.sum(axis=1, keepdims=True)
    return Template(all_vertices[:BODY_VERTEX_COUNT].copy(), triangles, weights, heads, tails, rolls, connected)


# --------------------------------------------------------------------------- #
# Retargeting and skinning
# --------------------------------------------------------------------------- #
def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation matrix taking unit a onto unit b (identity if either is zero)."""
    from scipy.spatial.transform import Rotation

    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-9 or nb < 1e-9:
        return np.eye(3)
    a, b = a / na, b / nb
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    angle = np.arctan2(s, a @ b)
    if s < 1e-12:
        if a @ b > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return Rotation.from_rotvec(perp / np.linalg.norm(perp) * np.pi).as_matrix()
    return Rotation.from_rotvec(axis / s * angle).as_matrix()


def rest_alignment(template: Template, source_rest_offsets: np.ndarray) -> np.ndarray:
    """(J, 3, 3) per bone: the rotation taking the template's rest bone direction to the source's zero-pose one.

    A bone's direction is head -> tail in the template and joint -> child in
    the source (the child the template's tail sits on; past zero-length source
    offsets, the next segment down the chain). Bones with no source direction
    at all keep their template direction.
    """
    J = CMU_SKELETON.n_joints
    children = {j: [k for k in range(J) if CMU_SKELETON.parents[k] == j] for j in range(J)}

    def tail_child(j):  # the child joint whose template head is bone j's tail
        kids = children[j]
        return min(kids, key=lambda k: np.linalg.norm(template.heads[k] - template.tails[j])) if kids else None

    align = np.tile(np.eye(3), (J, 1, 1))
    for j in range(J):
        child = tail_child(j)
        # A zero source offset (the BVH's LowerBack, LeftFingerBase) has no direction: follow the chain
        # to the next source segment that has one (the template's Hips bone then leans like CMU's lower back).
        while child is not None and np.linalg.norm(source_rest_offsets[child]) < 1e-9:
            child = tail_child(child)
        if child is not None:
            align[j] = _min_rotation(template.tails[j] - template.heads[j], source_rest_offsets[child])
    return align


def pose_template(template: Template, global_rotations: np.ndarray, root_positions: np.ndarray,
                  align: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Retarget motion onto the template.

    ``global_rotations`` (F, J, 3, 3) are the source joints' world rotations
    relative to its zero pose; ``root_positions`` (F, 3) where the template's
    pelvis goes. Returns the bones' world rotations relative to the template's
    rest (F, J, 3, 3) and the posed joint positions (F, J, 3).
    """
    delta = global_rotations @ align  # rest template direction -> source zero pose -> posed
    F, J = global_rotations.shape[:2]
    positions = np.empty((F, J, 3))
    positions[:, 0] = root_positions
    for j in range(1, J):
        p = CMU_SKELETON.parents[j]
        positions[:, j] = positions[:, p] + delta[:, p] @ (template.heads[j] - template.heads[p])
    return delta, positions


# Template bones driven by a fitted 15-joint pose: by the frame of a fit segment (the bone keeps its rest shape,
# turned with that segment), or by its direction (the bone points along the segment). Bones not listed follow
# their parent (hands, fingers, feet, toes).
_FRAME_DRIVEN = {
    "Hips": "pelvis", "LHipJoint": "pelvis", "RHipJoint": "pelvis",
    "LowerBack": "thorax", "Spine": "thorax", "Spine1": "thorax",
    "Neck": "head", "Neck1": "head", "Head": "head",
    "LeftShoulder": "l_shoulder", "RightShoulder": "r_shoulder",
}
_DIRECTION_DRIVEN = {
    "LeftArm": "l_elbow", "LeftForeArm": "l_wrist", "RightArm": "r_elbow", "RightForeArm": "r_wrist",
    "LeftUpLeg": "l_knee", "LeftLeg": "l_ankle", "RightUpLeg": "r_knee", "RightLeg": "r_ankle",
}


def pose_from_fit(template: Template, fit_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose the template from capture-format joints (F, 15, 3): (delta (F, J, 3, 3), positions (F, J, 3)).

    The fitted pose's angle-space frames turn the template's torso, head and
    clavicles; its limbs point along the fitted limb directions (the rest
    alignment maps MakeHuman's A-pose onto the reference pose first). The
    template keeps its own bone lengths, with its (CMU-convention) pelvis on the fitted pelvis.
    """
    fit_positions = np.asarray(fit_positions, dtype=np.float64)
    _, frames = forward_kinematics(FIT_SKELETON, FIT_SKELETON.inverse(fit_positions), return_frames=True)
    F, J = len(fit_positions), CMU_SKELETON.n_joints
    delta = np.empty((F, J, 3, 3))
    for j, name in enumerate(CMU_SKELETON.joints):
        if name in _FRAME_DRIVEN:
            delta[:, j] = frames[:, FIT_SKELETON.index(_FRAME_DRIVEN[name])]
        elif name in _DIRECTION_DRIVEN:
            seg = FIT_SKELETON.index(_DIRECTION_DRIVEN[name])
            align = _min_rotation(template.tails[j] - template.heads[j], FIT_SKELETON.reference_directions[seg])
            delta[:, j] = frames[:, seg] @ align
        else:
            delta[:, j] = delta[:, CMU_SKELETON.parents[j]]
    positions = np.zeros((F, J, 3))
    for j in range(1, J):
        p = CMU_SKELETON.parents[j]
        positions[:, j] = positions[:, p] + delta[:, p] @ (template.heads[j] - template.heads[p])
    # the template's own (CMU-convention) pelvis goes onto the fitted pelvis
    pelvis = FIT_SKELETON.index("pelvis")
    positions += (fit_positions[:, pelvis] - template_joints(template, delta, positions)[:, pelvis])[:, None]
    return delta, positions


# Where CMU's skeleton puts the pelvis and the thorax relative to the template's bones (capture-format.md: the
# reported joints follow CMU's skeleton). Measured on CMU's BVH offsets (subject 2, metres, reference-pose axes):
# the hips sit 10.2 cm below and 3.5 cm in front of the pelvis; the shoulders 5.1 cm above and 1.0 cm behind
# the thorax. MakeHuman instead puts its pelvis level with the hips and its neck above the shoulders.
_CMU_HIP_OFFSET = np.array([0.0935, -0.0353, -0.1018])
_CMU_SHOULDER_OFFSET = np.array([0.1999, 0.0098, 0.0510])


def template_joints(template: Template, delta: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """The capture-format joints (F, 15, 3) of a posed template, placed as CMU's skeleton places them.

    Shoulders, elbows, wrists, hips, knees, ankles and head are the bone heads;
    the pelvis is above the hips' midpoint and the thorax below the shoulders'
    midpoint by CMU's offsets, scaled to the template's hip and shoulder width
    and turned with the pelvis and chest bones.
    """
    from ..skeleton import cmu_to_fit

    joints = cmu_to_fit(positions).copy()
    idx = CMU_SKELETON.index
    fit = FIT_SKELETON.index
    hip_scale = abs(template.heads[idx("LeftUpLeg"), 0] - template.heads[idx("RightUpLeg"), 0]) / (2 * _CMU_HIP_OFFSET[0])
    shoulder_scale = abs(template.heads[idx("LeftArm"), 0] - template.heads[idx("RightArm"), 0]) / (2 * _CMU_SHOULDER_OFFSET[0])
    hip_mid = 0.5 * (positions[:, idx("LeftUpLeg")] + positions[:, idx("RightUpLeg")])
    up_from_hips = -_CMU_HIP_OFFSET * [0.0, 1.0, 1.0] * hip_scale
    joints[:, fit("pelvis")] = hip_mid + delta[:, idx("Hips")] @ up_from_hips
    shoulder_mid = 0.5 * (positions[:, idx("LeftArm")] + positions[:, idx("RightArm")])
    down_from_shoulders = -_CMU_SHOULDER_OFFSET * [0.0, 1.0, 1.0] * shoulder_scale
    joints[:, fit("thorax")] = shoulder_mid + delta[:, idx("Spine1")] @ down_from_shoulders
    return joints


def skin(template: Template, delta: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Linear blend skinning: (F, V, 3) posed vertices for per-bone rotations and head positions."""
    # vertex v: sum_j w_vj (delta_j (x_v - head_j) + pos_j)
    F = len(delta)
    out = np.empty((F, len(template.vertices), 3))
    for f in range(F):
        trans = positions[f] - np.einsum("jab,jb->ja", delta[f], template.heads)  # (J, 3)
        mats = np.einsum("vj,jab->vab", template.weights, delta[f])
        out[f] = np.einsum("vab,vb->va", mats, template.vertices) + template.weights @ trans
    return out


# --------------------------------------------------------------------------- #
# The template bound to a motion's own skeleton
# --------------------------------------------------------------------------- #
# Bones whose joints the posed body puts exactly on the source skeleton's joints (the limbs, the head).
_LIMB_BONES = ("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
               "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb",
               "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandFinger1", "RThumb", "Head")
# Limb bones stretched to the source's length of the segment to the named child joint.
_MEASURED = {"LeftUpLeg": "LeftLeg", "LeftLeg": "LeftFoot", "LeftFoot": "LeftToeBase", "RightUpLeg": "RightLeg",
             "RightLeg": "RightFoot", "RightFoot": "RightToeBase", "LeftArm": "LeftForeArm", "LeftForeArm": "LeftHand",
             "RightArm": "RightForeArm", "RightForeArm": "RightHand"}
# The torso keeps the template's shape (scaled to the source's height between hips and shoulders) ...
_TORSO_BONES = ("Hips", "LowerBack", "Spine", "Spine1")
# ... and these bones stretch from the torso to where the source puts the hips, the shoulders and the head.
_CONNECTORS = {"LHipJoint": "LeftUpLeg", "RHipJoint": "RightUpLeg", "LeftShoulder": "LeftArm",
               "RightShoulder": "RightArm", "Neck": "Neck1", "Neck1": "Head"}


def inflated(template: Template, metres: float) -> Template:
    """The body grown along its vertex normals (clothing, a heavier build); the bones stay."""
    if metres == 0:
        return template
    a, b, c = (template.vertices[template.triangles[:, k]] for k in range(3))
    face = np.cross(b - a, c - a)
    normals = np.zeros_like(template.vertices)
    for k in range(3):
        np.add.at(normals, template.triangles[:, k], face)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return Template(template.vertices + metres * normals, template.triangles, template.weights, template.heads,
                    template.tails, template.rolls, template.connected)


def _rotations_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3, 3) minimal rotations taking unit vectors a (N, 3) onto unit vectors b (N, 3)."""
    from scipy.spatial.transform import Rotation

    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    angle = np.arctan2(s, np.einsum("nk,nk->n", a, b))
    axis = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-12)[:, None], 0.0)
    return Rotation.from_rotvec(axis * angle[:, None]).as_matrix()


def bind_to_skeleton(template: Template, positions: np.ndarray, global_rotations: np.ndarray,
                     rest_offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose the template on a motion's own skeleton: (rotations (F, J, 3, 3), axial scales (F, J), heads (F, J, 3)).

    The source skeleton (``positions`` (F, 31, 3) of the CMU joints, their world ``global_rotations`` relative to
    the zero pose, and the zero-pose ``rest_offsets``) keeps its proportions and joint placement: every limb bone
    and the head start exactly at the source's joint, turned like it (the rest alignment maps MakeHuman's A-pose
    onto the zero pose) and stretched along its axis to the source's segment length. The torso keeps the
    template's shape, scaled to the source's height from hips to shoulders, and the hip, clavicle and neck bones
    stretch from it to the source's hips, shoulders and head. Each bone b moves a vertex x to
    ``heads[b] + R_b S_b (x - template.heads[b])``, S_b the stretch by ``scales[b]`` along the bone and a build's
    width across it (:func:`skin_bound`).
    """
    index = CMU_SKELETON.index
    parents = CMU_SKELETON.parents
    F, J = positions.shape[:2]
    h = template.heads
    axes = template.tails - template.heads
    axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-9)
    delta = global_rotations @ rest_alignment(template, rest_offsets)
    rotations = delta.copy()
    scales = np.ones((F, J))
    heads = np.zeros((F, J, 3))
    zero_pose = rest_positions(rest_offsets)

    def mid(p, a, b):
        return 0.5 * (p[..., index(a), :] + p[..., index(b), :])

    subject_span = np.linalg.norm(mid(zero_pose, "LeftArm", "RightArm") - mid(zero_pose, "LeftUpLeg", "RightUpLeg"))
    template_span = np.linalg.norm(mid(h, "LeftArm", "RightArm") - mid(h, "LeftUpLeg", "RightUpLeg"))
    torso = subject_span / max(template_span, 1e-6)
    # The pelvis goes where the template's hip midpoint lands on the source's.
    hip_mid = mid(positions, "LeftUpLeg", "RightUpLeg")
    heads[:, 0] = hip_mid + torso * (delta[:, 0] @ (h[0] - mid(h, "LeftUpLeg", "RightUpLeg")))
    scales[:, [index(b) for b in _TORSO_BONES]] = torso
    connector_of = {index(b): index(t) for b, t in _CONNECTORS.items()}
    limb = {index(b) for b in _LIMB_BONES}
    measured = {index(b): index(t) for b, t in _MEASURED.items()}
    for j in range(1, J):
        p = parents[j]
        chained = heads[:, p] + scales[:, p, None] * (delta[:, p] @ (h[j] - h[p]))
        if j in limb and np.linalg.norm(rest_offsets[j]) > 1e-6 or j == index("Head"):
            heads[:, j] = positions[:, j]
        elif j == index("Neck1"):  # part-way from the neck to the head, as in the template
            neck, head = index("Neck"), index("Head")
            share = np.linalg.norm(h[j] - h[neck]) / max(np.linalg.norm(h[head] - h[j]) + np.linalg.norm(h[j] - h[neck]), 1e-6)
            heads[:, j] = heads[:, neck] + share * (positions[:, head] - heads[:, neck])
        else:
            heads[:, j] = chained
        if j in measured:
            tail = measured[j]
            if np.linalg.norm(rest_offsets[tail]) > 1e-6:
                scales[:, j] = np.linalg.norm(rest_offsets[tail]) / max(np.linalg.norm(h[tail] - h[j]), 1e-6)
            else:  # a source without toes
                scales[:, j] = scales[:, p]
        elif j in limb and j != index("Head"):  # hands, fingers, toes: their parent's stretch
            scales[:, j] = scales[:, p]
    for j, target in sorted(connector_of.items()):
        want = (positions[:, target] if target != index("Neck1") else None)
        if want is None:  # Neck: towards the Neck1 head placed above
            want = heads[:, target]
        span = want - heads[:, j]
        length = np.linalg.norm(span, axis=1)
        rest_length = max(np.linalg.norm(h[target] - h[j]), 1e-6)
        direction = span / np.maximum(length, 1e-9)[:, None]
        rotations[:, j] = _rotations_between(np.einsum("nab,b->na", delta[:, j], axes[j]), direction) @ delta[:, j]
        scales[:, j] = length / rest_length
    return rotations, scales, heads


def bone_stretch(template: Template, scales: np.ndarray, width: float = 1.0) -> np.ndarray:
    """(..., J, 3, 3) per-bone stretch: ``scales`` along each template bone's axis, ``width`` across it."""
    axes = template.tails - template.heads
    axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-9)
    outer = axes[:, :, None] * axes[:, None, :]
    return width * np.eye(3) + (np.asarray(scales)[..., None, None] - width) * outer


def skin_bound(template: Template, rotations: np.ndarray, scales: np.ndarray, heads: np.ndarray,
               width: float = 1.0) -> np.ndarray:
    """Linear blend skinning with stretched bones (:func:`bind_to_skeleton`): (F, V, 3) posed vertices."""
    linear = rotations @ bone_stretch(template, scales, width)  # (F, J, 3, 3)
    F = len(linear)
    out = np.empty((F, len(template.vertices), 3))
    weights = template.weights.astype(np.float64)
    for f in range(F):
        trans = heads[f] - np.einsum("jab,jb->ja", linear[f], template.heads)
        mats = np.einsum("vj,jab->vab", weights, linear[f])
        out[f] = np.einsum("vab,vb->va", mats, template.vertices) + weights @ trans
    return out


# Fitted joints the limb bones start at, and the fitted joint their stretch reaches.
_FIT_LIMBS = {"LeftUpLeg": ("l_hip", "l_knee"), "LeftLeg": ("l_knee", "l_ankle"), "LeftFoot": ("l_ankle", None),
              "RightUpLeg": ("r_hip", "r_knee"), "RightLeg": ("r_knee", "r_ankle"), "RightFoot": ("r_ankle", None),
              "LeftArm": ("l_shoulder", "l_elbow"), "LeftForeArm": ("l_elbow", "l_wrist"), "LeftHand": ("l_wrist", None),
              "RightArm": ("r_shoulder", "r_elbow"), "RightForeArm": ("r_elbow", "r_wrist"), "RightHand": ("r_wrist", None),
              "Head": ("head", None)}
_FIT_CONNECTORS = {"LHipJoint": "l_hip", "RHipJoint": "r_hip", "LeftShoulder": "l_shoulder", "RightShoulder": "r_shoulder"}


def bind_to_fit(template: Template, fit_positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose the template on fitted capture-format joints (F, 15, 3) in the fit's own proportions:
    (rotations (F, J, 3, 3), axial scales (F, J), heads (F, J, 3)) for :func:`skin_bound`.

    :func:`pose_from_fit` turns the bones; then every limb bone starts at its fitted joint and stretches to the
    next one, the hip and clavicle bones stretch from the torso to the fitted hips and shoulders, and the neck to
    the fitted head, as :func:`bind_to_skeleton` does for a motion's own skeleton. Label images and billboards of
    a player with long thighs then show long thighs.
    """
    fit_positions = np.asarray(fit_positions, dtype=np.float64)
    delta, chain = pose_from_fit(template, fit_positions)
    F, J = delta.shape[:2]
    index = CMU_SKELETON.index
    fit = FIT_SKELETON.index
    h = template.heads
    axes = template.tails - template.heads
    axes /= np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-9)
    rotations = delta.copy()
    scales = np.ones((F, J))
    heads = chain.copy()
    child_of = {"LeftUpLeg": "LeftLeg", "LeftLeg": "LeftFoot", "RightUpLeg": "RightLeg", "RightLeg": "RightFoot",
                "LeftArm": "LeftForeArm", "LeftForeArm": "LeftHand", "RightArm": "RightForeArm", "RightForeArm": "RightHand"}
    for j in range(1, J):
        name = CMU_SKELETON.joints[j]
        p = CMU_SKELETON.parents[j]
        if name in _FIT_LIMBS:
            start, end = _FIT_LIMBS[name]
            heads[:, j] = fit_positions[:, fit(start)]
            if end is not None:
                span = np.linalg.norm(fit_positions[:, fit(end)] - fit_positions[:, fit(start)], axis=1)
                scales[:, j] = span / max(np.linalg.norm(h[index(child_of[name])] - h[j]), 1e-6)
        elif name not in _FIT_CONNECTORS and name not in ("Neck", "Neck1") and p >= 0 and CMU_SKELETON.joints[p] in _FIT_LIMBS:
            # fingers, thumbs and toes ride on their (moved) parent
            heads[:, j] = heads[:, p] + delta[:, p] @ (h[j] - h[p])
    for name, joint in list(_FIT_CONNECTORS.items()) + [("Neck", "head")]:
        j = index(name)
        want = fit_positions[:, fit(joint)]
        span = want - heads[:, j]
        length = np.linalg.norm(span, axis=1)
        target_bone = {"Neck": "Head"}.get(name, {"LHipJoint": "LeftUpLeg", "RHipJoint": "RightUpLeg",
                                                  "LeftShoulder": "LeftArm", "RightShoulder": "RightArm"}.get(name))
        rest_length = max(np.linalg.norm(h[index(target_bone)] - h[j]), 1e-6)
        direction = span / np.maximum(length, 1e-9)[:, None]
        rotations[:, j] = _rotations_between(np.einsum("nab,b->na", delta[:, j], axes[j]), direction) @ delta[:, j]
        scales[:, j] = length / rest_length
    # Neck1 sits on the stretched neck, as in the template
    n1 = index("Neck1")
    heads[:, n1] = heads[:, index("Neck")] + scales[:, index("Neck"), None] * (rotations[:, index("Neck")] @ (h[n1] - h[index("Neck")]))
    rotations[:, n1] = rotations[:, index("Neck")]
    scales[:, n1] = scales[:, index("Neck")]
    return rotations, scales, heads
