"""Retargeting fitted 15-joint motion onto a user's armature: the bone map from names, and the math (no bpy).

The fitted skeleton gives, per frame, the direction of every segment (pelvis to thorax, shoulder to elbow, ...).
A target armature plays it through *roles*: ``hips`` (the root: the pelvis frame and the root's translation),
``spine`` (pelvis to thorax, twist from the shoulders), ``neck`` (thorax to head), and per side the clavicle
(thorax to shoulder), upper arm, forearm, thigh and shin. Each role is one bone of the target, found from its name
(:func:`find_bone_map`: Rigify's generated rig and metarig, Mixamo, Unreal-mannequin style, CMU and common
spellings), or given by the user (a preset file, :func:`read_map` / :func:`write_map`).

Per frame, every mapped bone gets the world rotation that takes its rest direction to the fitted segment's
direction (:func:`solve`), so T-pose and A-pose rests both work: the rotation is a delta applied to the bone's own
rest orientation. The twist about the bone comes from a reference axis: the pelvis frame (hips to hips, pelvis to
thorax) for the root, the shoulder line for the spine, the knee's bending plane for the legs; the neck, clavicles
and arms take the least rotation from their parent's turned rest direction (the swing of the fitting skeleton's
own angle space). The root moves with the fitted point between the hips, scaled by the ratio of leg lengths.

Foot contacts: a fitted ankle slower than ``contact_speed`` (m/s, with the capture's fps) and near its lowest
height is planted; over a planted run the target's ankle is held at one position (the run's mean, put on the floor
when ``feet_on_floor``), and thigh and shin are solved to reach it (:func:`two_bone_ik`, the knee in the plane of
the fitted knee). The Blender layer applies the rotations bone by bone with Blender's own parent evaluation
(constraints, Rigify's MCH chains), and asks :func:`leg_rotations` for the legs once it knows where the hips are.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import SpacetimeError
from ..skeleton import FIT_JOINTS

MAP_FORMAT = "spacetime-retarget-map/1"
REACH = 0.995  # a leg solved to a held foot stretches at most to this fraction of its length
J = {name: i for i, name in enumerate(FIT_JOINTS)}

# role -> (parent role, fitted joint at the head, fitted joint at the tail)
ROLES = {
    "hips": (None, "pelvis", "thorax"),
    "spine": ("hips", "pelvis", "thorax"),
    "neck": ("spine", "thorax", "head"),
    "l_clavicle": ("spine", "thorax", "l_shoulder"),
    "l_upper_arm": ("l_clavicle", "l_shoulder", "l_elbow"),
    "l_forearm": ("l_upper_arm", "l_elbow", "l_wrist"),
    "r_clavicle": ("spine", "thorax", "r_shoulder"),
    "r_upper_arm": ("r_clavicle", "r_shoulder", "r_elbow"),
    "r_forearm": ("r_upper_arm", "r_elbow", "r_wrist"),
    "l_thigh": ("hips", "l_hip", "l_knee"),
    "l_shin": ("l_thigh", "l_knee", "l_ankle"),
    "r_thigh": ("hips", "r_hip", "r_knee"),
    "r_shin": ("r_thigh", "r_knee", "r_ankle"),
}
REQUIRED_ROLES = ("hips", "l_upper_arm", "l_forearm", "r_upper_arm", "r_forearm", "l_thigh", "l_shin", "r_thigh", "r_shin")
ROLE_LABELS = {
    "hips": "Hips (root)", "spine": "Spine", "neck": "Neck", "l_clavicle": "Left clavicle",
    "l_upper_arm": "Left upper arm", "l_forearm": "Left forearm", "r_clavicle": "Right clavicle",
    "r_upper_arm": "Right upper arm", "r_forearm": "Right forearm", "l_thigh": "Left thigh", "l_shin": "Left shin",
    "r_thigh": "Right thigh", "r_shin": "Right shin",
}


def parent_role(role: str, bone_map: dict) -> str | None:
    """The nearest mapped ancestor role (a rig without clavicles hangs the arms from the spine, or the hips)."""
    parent = ROLES[role][0]
    while parent is not None and parent not in bone_map:
        parent = ROLES[parent][0]
    return parent


def role_depth(role: str, bone_map: dict) -> int:
    depth, parent = 0, parent_role(role, bone_map)
    while parent is not None:
        depth, parent = depth + 1, parent_role(parent, bone_map)
    return depth


# --------------------------------------------------------------------------- #
# Bone map from names
# --------------------------------------------------------------------------- #
# Rigify's generated rig: its FK controls; the IK/FK switch lives on the limbs' parent controls (1.0 = FK:
# rigify/rigs/limbs/limb_rigs.py drives the IK copy's influence with 1 - IK_FK).
RIGIFY_CONTROLS = {
    "hips": "torso", "spine": "chest", "neck": "neck",
    "l_clavicle": "shoulder.L", "l_upper_arm": "upper_arm_fk.L", "l_forearm": "forearm_fk.L",
    "r_clavicle": "shoulder.R", "r_upper_arm": "upper_arm_fk.R", "r_forearm": "forearm_fk.R",
    "l_thigh": "thigh_fk.L", "l_shin": "shin_fk.L", "r_thigh": "thigh_fk.R", "r_shin": "shin_fk.R",
}
RIGIFY_IK_FK_BONES = ("upper_arm_parent.L", "upper_arm_parent.R", "thigh_parent.L", "thigh_parent.R")
RIGIFY_FK = 1.0
# Rigify's human metarig (before generation)
RIGIFY_METARIG = {
    "hips": "spine", "spine": "spine.002", "neck": "spine.004",
    "l_clavicle": "shoulder.L", "l_upper_arm": "upper_arm.L", "l_forearm": "forearm.L",
    "r_clavicle": "shoulder.R", "r_upper_arm": "upper_arm.R", "r_forearm": "forearm.R",
    "l_thigh": "thigh.L", "l_shin": "shin.L", "r_thigh": "thigh.R", "r_shin": "shin.R",
}
# base names (lower case, side and separators removed), best first
SYNONYMS = {
    "hips": ["hips", "pelvis", "hip", "root"],
    "spine": ["spine", "spine01", "spine1", "lowerback", "abdomen", "spinelower", "torso", "chest"],
    "neck": ["neck", "neck01", "neck1", "necklower"],
    "clavicle": ["clavicle", "shoulder", "collar", "collarbone"],
    "upper_arm": ["upperarm", "arm", "uparm", "armupper", "humerus"],
    "forearm": ["forearm", "lowerarm", "loarm", "armlower", "elbow"],
    "thigh": ["upleg", "thigh", "upperleg", "legupper", "femur"],
    "shin": ["shin", "calf", "lowerleg", "leg", "loleg", "leglower", "knee", "tibia"],
}
_NAMESPACE = re.compile(r"^.*[:|]")  # mixamorig:LeftArm, Armature|Hips
_PREFIXES = ("def-", "bip01", "bip001", "b_", "bn_", "jnt_", "j_", "cc_base_", "valvebiped.bip01_")


def split_name(name: str) -> tuple[str | None, str]:
    """(side 'l', 'r' or None, base) of a bone name: ``mixamorig:LeftUpLeg`` -> ('l', 'upleg')."""
    s = _NAMESPACE.sub("", name)
    low = s.lower()
    for p in _PREFIXES:
        if low.startswith(p):
            s, low = s[len(p):], low[len(p):]
            break
    side = None
    for pattern in (r"^left", r"^right", r"left$", r"right$", r"(?<=[._\-\s])left", r"(?<=[._\-\s])right"):
        m = re.search(pattern, low)
        if m:
            side = "l" if "left" in pattern else "r"
            s = s[:m.start()] + s[m.end():]
            break
    if side is None:
        for pattern in (r"^([lr])[._\-\s]", r"[._\-\s]([lr])$", r"[._\-\s]([lr])[._\-\s]"):
            m = re.search(pattern, s, re.I)
            if m:
                side = m.group(1).lower()
                s = s[:m.start()] + " " + s[m.end():]
                break
    if side is None:  # CamelCase: LeftArm, RightUpLeg (the CMU and Mixamo spelling)
        m = re.match(r"^(Left|Right)(?=[A-Z_])", s)
        if m:
            side = m.group(1)[0].lower()
            s = s[m.end():]
    base = re.sub(r"[^a-z0-9]", "", s.lower())
    return side, base


def find_bone_map(bones: dict[str, str | None]) -> dict[str, str]:
    """role -> bone name found from the names of an armature's bones (``bones``: name -> parent name).

    Rigify rigs (generated or metarig) by their known names; any other rig by synonyms, the candidate nearest
    the root winning where several match (CMU's ``LowerBack`` before ``Spine``, Mixamo's ``Spine`` before
    ``Spine1``). Roles without a bone are left out; :func:`check_bone_map` says which are needed.
    """
    names = set(bones)
    for table, marker in ((RIGIFY_CONTROLS, ("upper_arm_fk.L", "thigh_fk.L", "torso")),
                          (RIGIFY_METARIG, ("upper_arm.L", "thigh.L", "spine.004"))):
        if all(m in names for m in marker):
            return {role: bone for role, bone in table.items() if bone in names}

    def depth(name):
        d, seen = 0, set()
        while bones.get(name) is not None and name not in seen:
            seen.add(name)
            name, d = bones[name], d + 1
        return d

    parsed = {}
    for name in bones:
        low = name.lower()
        if low.startswith(("mch-", "org-", "vis_", "vis-", "wgt-")) or low.endswith(("_end", "_nub", "end", "_ik", "_pole")):
            continue
        parsed[name] = split_name(name)
    out: dict[str, str] = {}
    for role in ROLES:
        side = role[0] if role[:2] in ("l_", "r_") else None
        kind = role[2:] if side else role
        best = None
        if kind in ("spine", "neck"):  # a chain: its lowest bone, whatever it is called (CMU's LowerBack, Spine)
            cands = [n for n, (sd, base) in parsed.items() if sd is None and base in SYNONYMS[kind]
                     and n not in out.values()]
            if cands:
                out[role] = min(cands, key=lambda n: (depth(n), SYNONYMS[kind].index(parsed[n][1]), n))
            continue
        for syn in SYNONYMS[kind]:
            cands = [n for n, (sd, base) in parsed.items() if sd == side and base == syn and n not in out.values()]
            if cands:
                best = min(cands, key=lambda n: (depth(n), n))
                break
        if best is not None:
            out[role] = best
    # 'leg' is the shin only beside a thigh; 'hip' is the pelvis only without sides
    for s in "lr":
        if out.get(f"{s}_shin") and out.get(f"{s}_thigh") is None:
            del out[f"{s}_shin"]
    return out


def check_bone_map(bone_map: dict[str, str], bones, where: str) -> dict[str, str]:
    unknown = [r for r in bone_map if r not in ROLES]
    if unknown:
        raise SpacetimeError(f"{where}: unknown role(s) {', '.join(unknown)} in the bone map (roles: {', '.join(ROLES)})")
    missing_bones = [f"{r}={b}" for r, b in bone_map.items() if b not in bones]
    if missing_bones:
        raise SpacetimeError(f"{where}: the bone map names bones the armature does not have: {', '.join(missing_bones)}")
    missing = [r for r in REQUIRED_ROLES if not bone_map.get(r)]
    if missing:
        raise SpacetimeError(f"{where}: no bone found for {', '.join(missing)} (known namings: Rigify, Mixamo, Unreal, "
                             f"CMU, names like arm.L / L_UpperArm); give the map with --map PRESET.json")
    used = [b for b in bone_map.values()]
    if len(set(used)) != len(used):
        raise SpacetimeError(f"{where}: the bone map uses a bone for two roles")
    return bone_map


def write_map(path, bone_map: dict[str, str]) -> None:
    from .. import atomic

    atomic.write_json(path, {"format": MAP_FORMAT, "map": {r: b for r, b in bone_map.items() if b}})


def read_map(path) -> dict[str, str]:
    path = Path(path)
    if not path.is_file():
        raise SpacetimeError(f"bone map {path} does not exist")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise SpacetimeError(f"{path}: not a JSON bone map ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != MAP_FORMAT or not isinstance(data.get("map"), dict):
        raise SpacetimeError(f"{path}: a bone map is {{\"format\": \"{MAP_FORMAT}\", \"map\": {{role: bone}}}}")
    bone_map = data["map"]
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in bone_map.items()):
        raise SpacetimeError(f"{path}: the map's roles and bones must be names")
    unknown = [r for r in bone_map if r not in ROLES]
    if unknown:
        raise SpacetimeError(f"{path}: unknown role(s) {', '.join(unknown)} (roles: {', '.join(ROLES)})")
    return {r: b for r, b in bone_map.items() if b}


# --------------------------------------------------------------------------- #
# Math
# --------------------------------------------------------------------------- #
def _unit(v, fallback=None):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if fallback is None:
        return v / np.maximum(n, 1e-12)
    fb = np.broadcast_to(np.asarray(fallback, dtype=np.float64), v.shape)
    return np.where(n > 1e-9, v / np.maximum(n, 1e-12), fb)


def _perp(ref, d):
    """``ref`` made perpendicular to the unit ``d`` (..., 3)."""
    return ref - np.sum(ref * d, axis=-1, keepdims=True) * d


def frame_rotation(rest_dir, rest_ref, dirs, refs) -> np.ndarray:
    """(..., 3, 3) rotations taking (rest_dir, rest_ref) to (dirs, refs): direction exact, ref as close as allowed."""
    def frame(d, r):
        d = _unit(d)
        r = _unit(_perp(r, d))
        return np.stack([d, r, np.cross(d, r)], axis=-1)

    return frame(dirs, refs) @ np.swapaxes(frame(rest_dir, rest_ref), -1, -2)


def swing(a, b) -> np.ndarray:
    """(..., 3, 3) least rotations taking unit directions ``a`` to ``b`` (Rodrigues)."""
    a, b = _unit(a), _unit(b)
    a, b = np.broadcast_arrays(a, b)
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    s = np.linalg.norm(v, axis=-1)
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    factor = np.where(s > 1e-9, (1 - c) / np.maximum(s * s, 1e-18), 0.5)[..., None, None]
    R = np.eye(3) + K + K @ K * factor
    # opposite directions: a half turn about any axis perpendicular to a
    opposite = c < -1 + 1e-9
    if np.any(opposite):
        ax = _unit(np.cross(a[opposite], np.where(np.abs(a[opposite][:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])))
        R[opposite] = 2 * ax[:, :, None] * ax[:, None, :] - np.eye(3)
    return R


def two_bone_ik(hip, target, pole, l1: float, l2: float):
    """Knee positions (..., 3) for a thigh of ``l1`` and shin of ``l2`` from ``hip`` reaching ``target``, the knee
    on the side of ``pole`` (a direction). Out of reach, the leg points straight at the target."""
    hip, target, pole = (np.asarray(x, dtype=np.float64) for x in (hip, target, pole))
    to = target - hip
    d = np.clip(np.linalg.norm(to, axis=-1), abs(l1 - l2) + 1e-6, l1 + l2 - 1e-9)
    u = _unit(to)
    along = (l1 * l1 - l2 * l2 + d * d) / (2 * d)
    height = np.sqrt(np.maximum(l1 * l1 - along * along, 0.0))
    side = _unit(_perp(pole, u), fallback=_unit(_perp(np.broadcast_to([0.0, -1.0, 0.0], u.shape), u)))
    return hip + along[..., None] * u + height[..., None] * side


def planted_runs(ankle: np.ndarray, fps: float, speed: float = 0.15, height: float = 0.05,
                 min_frames: int = 2) -> list[slice]:
    """Runs of frames where an ankle (F, 3) is slower than ``speed`` m/s and within ``height`` of its lowest."""
    ankle = np.asarray(ankle, dtype=np.float64)
    F = len(ankle)
    if F < 2:
        return []
    v = np.linalg.norm(np.diff(ankle, axis=0), axis=1) * fps
    vel = np.empty(F)
    vel[0], vel[-1] = v[0], v[-1]
    vel[1:-1] = 0.5 * (v[:-1] + v[1:])  # central: a frame is slow when both its steps are
    low = np.percentile(ankle[:, 2], 5)
    planted = (vel < speed) & (ankle[:, 2] < low + height)
    runs, start = [], None
    for i, p in enumerate(np.r_[planted, False]):
        if p and start is None:
            start = i
        elif not p and start is not None:
            if i - start >= min_frames:
                runs.append(slice(start, i))
            start = None
    return runs


@dataclass
class RestRig:
    """What the math needs of the target, in world space (metres, Z up): per mapped role the bone's rest head,
    tail and orientation (3x3, columns: the bone's X, Y (head to tail), Z); and where its feet touch the floor."""

    heads: dict[str, np.ndarray]
    tails: dict[str, np.ndarray]
    orient: dict[str, np.ndarray]
    ankle_floor_height: float = 0.0  # rest height of the ankles (shin tails) above the feet's lowest point

    def direction(self, role):
        return _unit(self.tails[role] - self.heads[role])

    def length(self, role) -> float:
        return float(np.linalg.norm(self.tails[role] - self.heads[role]))


@dataclass
class RetargetSettings:
    in_place: bool = False
    foot_lock: bool = True
    feet_on_floor: bool = True
    contact_speed: float = 0.15  # m/s
    contact_height: float = 0.05  # m above the ankle's lowest height
    blend_frames: int = 2  # frames easing into and out of a planted run


@dataclass
class Retarget:
    """The solved motion: per role the world rotation delta (F, 3, 3) applied to the rest orientation, the root
    bone's world head (F, 3), and for the legs the ankle target (F, 3) and knee pole (F, 3) per side."""

    rotations: dict[str, np.ndarray]
    root_head: np.ndarray
    ankle_targets: dict[str, np.ndarray] = field(default_factory=dict)
    knee_poles: dict[str, np.ndarray] = field(default_factory=dict)
    planted: dict[str, list] = field(default_factory=dict)
    scale: float = 1.0
    floor_offset: float = 0.0
    root_drop: np.ndarray | None = None  # (F,) m the root comes down so that held feet stay in reach


def _pelvis_frame_refs(P):
    lateral = P[:, J["l_hip"]] - P[:, J["r_hip"]]
    up = P[:, J["thorax"]] - P[:, J["pelvis"]]
    return _unit(up), _unit(lateral)


def _leg_normal(P, s, lateral):
    """The knee's bending axis of side s: thigh x shin where the knee bends, the pelvis's lateral axis where not."""
    hip, knee, ankle = P[:, J[f"{s}_hip"]], P[:, J[f"{s}_knee"]], P[:, J[f"{s}_ankle"]]
    thigh, shin = _unit(knee - hip), _unit(ankle - knee)
    n = np.cross(thigh, shin)
    w = np.clip(np.linalg.norm(n, axis=-1, keepdims=True) / 0.2, 0.0, 1.0)  # sin(bend) 0.2: fully the plane's
    n = _unit(n, fallback=lateral)
    lat = _unit(_perp(lateral, thigh), fallback=n)
    return _unit(w * n + (1 - w) * lat, fallback=lat)


def solve(positions: np.ndarray, fps: float, rest: RestRig, bone_map: dict, settings: RetargetSettings) -> Retarget:
    """World rotations of every mapped role, the root's path, and the legs' ankle targets for planted runs."""
    P = np.asarray(positions, dtype=np.float64)
    F = len(P)
    roles = [r for r in ROLES if r in bone_map]
    up, lateral = _pelvis_frame_refs(P)
    # rest references: the target's lateral axis from its thighs (right to left), up from hips to spine/neck
    rest_lat = _unit(rest.heads["l_thigh"] - rest.heads["r_thigh"])
    top = "neck" if "neck" in rest.heads else ("spine" if "spine" in rest.tails else None)
    rest_up = _unit((rest.heads["neck"] if top == "neck" else rest.tails[top]) - rest.heads["hips"]) if top else np.array([0, 0, 1.0])
    rest_up = _unit(_perp(rest_up, rest_lat))
    if "spine" in rest.heads and "neck" not in rest.heads:
        rest_up = _unit(_perp(rest.direction("spine"), rest_lat))
    rot: dict[str, np.ndarray] = {}
    rot["hips"] = frame_rotation(rest_lat, rest_up, lateral, up)  # the root frame of the fitting skeleton: X exact
    for role in roles:
        if role == "hips":
            continue
        parent = parent_role(role, bone_map) or "hips"
        _p, a, b = ROLES[role]
        d = _unit(P[:, J[b]] - P[:, J[a]])
        rest_d = rest.direction(role)
        if role == "spine":  # the anatomical spine (a Rigify chest control points forward, not up)
            shoulders = P[:, J["l_shoulder"]] - P[:, J["r_shoulder"]]
            rot[role] = frame_rotation(rest_up, rest_lat, d, shoulders)
        elif role.endswith("_thigh"):
            s = role[0]
            n = _leg_normal(P, s, lateral)
            rest_n = _unit(_perp(rest_lat, rest_d))
            rot[role] = frame_rotation(rest_d, rest_n, d, n)
        else:
            turned = np.einsum("fij,j->fi", rot[parent], rest_d)
            rot[role] = swing(turned, d) @ rot[parent]
    # root path: the target's point between its thighs follows the fitted point between the hip joints, scaled by
    # leg length (not the fitted pelvis joint, which sits some 12 cm higher: the character floated by as much)
    fit_leg = np.mean([np.linalg.norm(P[:, J[f"{s}_knee"]] - P[:, J[f"{s}_hip"]], axis=1).mean()
                       + np.linalg.norm(P[:, J[f"{s}_ankle"]] - P[:, J[f"{s}_knee"]], axis=1).mean() for s in "lr"])
    tgt_leg = np.mean([rest.length(f"{s}_thigh") + rest.length(f"{s}_shin") for s in "lr"])
    scale = float(tgt_leg / max(fit_leg, 1e-6))
    rest_pelvis = 0.5 * (rest.heads["l_thigh"] + rest.heads["r_thigh"])
    pelvis = np.empty((F, 3))
    fit_between_hips = 0.5 * (P[:, J["l_hip"]] + P[:, J["r_hip"]])
    if settings.in_place:
        pelvis[:, :2] = rest_pelvis[:2]
    else:
        pelvis[:, :2] = rest_pelvis[:2] + scale * (fit_between_hips[:, :2] - fit_between_hips[0, :2])
    pelvis[:, 2] = scale * fit_between_hips[:, 2]
    # hip joints of the target under this root (the pelvis region moves rigidly with the root)
    hips_of = {s: pelvis + np.einsum("fij,j->fi", rot["hips"], rest.heads[f"{s}_thigh"] - rest_pelvis) for s in "lr"}
    ankles, poles, runs = {}, {}, {}
    for s in "lr":
        thigh_d = np.einsum("fij,j->fi", rot[f"{s}_thigh"], rest.direction(f"{s}_thigh"))
        shin_d = np.einsum("fij,j->fi", rot[f"{s}_shin"], rest.direction(f"{s}_shin"))
        ankles[s] = hips_of[s] + rest.length(f"{s}_thigh") * thigh_d + rest.length(f"{s}_shin") * shin_d
        hip, knee, ankle = P[:, J[f"{s}_hip"]], P[:, J[f"{s}_knee"]], P[:, J[f"{s}_ankle"]]
        forward = np.cross(up, lateral)  # -Y in the reference pose: where the knees point
        poles[s] = _unit(_perp(knee - 0.5 * (hip + ankle), _unit(ankle - hip)), fallback=_unit(forward))
        straight = np.linalg.norm(_perp(knee - 0.5 * (hip + ankle), _unit(ankle - hip)), axis=-1) < 0.01
        poles[s][straight] = _unit(forward[straight])
        runs[s] = planted_runs(ankle, fps, settings.contact_speed, settings.contact_height) if settings.foot_lock or settings.feet_on_floor else []
    offset = 0.0
    if settings.feet_on_floor:
        lows = [ankles[s][r].mean(axis=0)[2] for s in "lr" for r in runs[s]]
        if lows:
            offset = rest.ankle_floor_height - float(np.median(lows))
        else:  # no planted frame: the lowest ankle of the clip on the floor
            offset = rest.ankle_floor_height - float(min(ankles["l"][:, 2].min(), ankles["r"][:, 2].min()))
        pelvis[:, 2] += offset
        for s in "lr":
            ankles[s][:, 2] += offset
    root_head = pelvis + np.einsum("fij,j->fi", rot["hips"], rest.heads["hips"] - rest_pelvis)
    targets, weights = {}, {}
    if settings.foot_lock:
        for s in "lr":
            target = ankles[s].copy()
            weight = np.zeros(F)
            held = np.zeros((F, 3))
            for r in runs[s]:
                hold = ankles[s][r].mean(axis=0)
                if settings.feet_on_floor:
                    hold[2] = rest.ankle_floor_height
                held[r] = hold
                weight[r] = 1.0
                for k in range(1, settings.blend_frames + 1):  # ease in and out around the run
                    w = 1.0 - k / (settings.blend_frames + 1)
                    for i in (r.start - k, r.stop - 1 + k):
                        if 0 <= i < F and w > weight[i]:
                            weight[i], held[i] = w, hold
            target = (1 - weight[:, None]) * target + weight[:, None] * held
            targets[s] = target
            weights[s] = weight
        # a held foot out of the leg's reach: the hips come down just enough (smoothly), as a person's would
        need = np.zeros(F)
        for s in "lr":
            reach = REACH * (rest.length(f"{s}_thigh") + rest.length(f"{s}_shin"))
            d = hips_of[s] + [0.0, 0.0, offset] - targets[s] if settings.feet_on_floor else hips_of[s] - targets[s]
            flat = np.sum(d[:, :2] ** 2, axis=1)
            drop = d[:, 2] - np.sqrt(np.maximum(reach * reach - flat, 0.0))
            need = np.maximum(need, np.where(np.linalg.norm(d, axis=1) > reach, np.maximum(drop, 0.0), 0.0))
        k = settings.blend_frames
        if need.any() and k > 0:
            padded = np.pad(need, k, mode="edge")
            peak = np.array([padded[i:i + 2 * k + 1].max() for i in range(F)])
            padded = np.pad(peak, k, mode="edge")
            need = np.array([padded[i:i + 2 * k + 1].mean() for i in range(F)])  # >= the need at every frame
        root_head[:, 2] -= need
        for s in "lr":  # a free foot comes down with the hips; a held one stays where it is held
            targets[s][:, 2] -= need * (1 - weights[s])
        solved_drop = need
    else:
        solved_drop = np.zeros(F)
    return Retarget(rot, root_head, targets, poles, runs, scale, offset, solved_drop)


def leg_rotations(solved: Retarget, rest: RestRig, side: str, frame: int, hip: np.ndarray):
    """(thigh, shin) world rotation deltas at one frame index reaching the ankle target from the evaluated ``hip``."""
    l1, l2 = rest.length(f"{side}_thigh"), rest.length(f"{side}_shin")
    target = solved.ankle_targets[side][frame]
    knee = two_bone_ik(hip, target, solved.knee_poles[side][frame], l1, l2)
    thigh_d, shin_d = _unit(knee - hip), _unit(target - knee)
    base = solved.rotations[f"{side}_thigh"][frame]
    # keep the fitted twist: the least turn from the fitted thigh direction to the solved one
    fitted = base @ rest.direction(f"{side}_thigh")
    thigh = swing(fitted, thigh_d) @ base
    turned = thigh @ rest.direction(f"{side}_shin")
    shin = swing(turned, shin_d) @ thigh
    return thigh, shin
