"""Pose consistency (paper, section IV-C): left/right flips resolved locally by optical flow, globally by the prior.

Label rendering. The core skins the database's template to a pose (linear
blend skinning, :mod:`.template`) and splats its vertices into the camera with
a z-buffer: each pixel keeps the body part of the nearest vertex. At the
players' sizes (50-200 px) the template's 13k vertices cover every pixel of the
silhouette several times, so no triangle rasteriser is needed; it takes a few
milliseconds per image (``bench/bench_consistency.py``).

Evidence between frames k and k+1. For each camera with footage, dense
optical flow (OpenCV DIS) inside the player's region, kept where the
forward-backward check passes. A pixel whose part at k and whose part at k+1
(for a candidate labelling) are limbs of the same type (both arms, or both
legs) votes for that candidate when they are the same bone; pixels that change
type (torso to arm: occlusion or bad flow) are skipped. Arms and legs are
counted separately. Without footage, or with too few votes, the 3D temporal
criterion stands in: how far the limb joints move for that labelling.

Labelling. The paper chains these local decisions from frame to frame and then
makes one global choice per limb pair and segment by E_g = lambda_DB E_DB +
lambda_t E_t (eq. 2; Table I: 0.15, 0.3). Chained decisions let one bad frame
(legs crossing in a walk) flip everything after it, so both steps are solved
together here: per segment, a Viterbi pass over the four labellings per frame
(arms swapped or not, legs swapped or not) with unary cost lambda_DB * E_DB
(eq. 3: angle-space distance to the nearest database pose, by KD-tree) and the
local evidence above as pairwise cost. A global swap of a whole segment
changes only the unary terms, so the optimum already includes the paper's
global step; E_t (the triangulation error) is the same for every labelling and
is reported, not optimised. ``result.json`` says per frame which evidence
linked it to the previous frame ("flow" or "temporal").
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import body_parts
from ..capture.camera import Camera
from ..results.joints import frame_runs as segments
from ..body_parts import ARM_MIRROR, COARSE_PARTS, LEG_MIRROR
from ..skeleton import FIT_JOINTS, FIT_SKELETON
from ..database.template import Template, bind_to_fit, skin_bound

LAMBDA_DB = 0.15
LAMBDA_T = 0.3
MIN_VOTES = 30  # fewer agreeing flow votes than this: the 3D temporal criterion decides

# Body parts of the label images: the one table in .body_parts (billboards use it too).
PARTS = COARSE_PARTS
ARM_PARTS = ARM_MIRROR  # part -> its mirror
LEG_PARTS = LEG_MIRROR
FLIPS = ((False, False), (True, False), (False, True), (True, True))  # (arms swapped, legs swapped)
# The labellings the sequence chooses among: arms, legs and the torso (shoulders and hips) each swapped or not.
# All three swapped is the whole-body mirror: the same points facing the other way, what a silhouette seen
# from the front or from the back cannot tell apart.
LABELLINGS = tuple((torso, arms, legs) for torso in (False, True) for arms in (False, True) for legs in (False, True))
_TORSO_PAIRS = [(FIT_JOINTS.index(a), FIT_JOINTS.index(b)) for a, b in (("l_shoulder", "r_shoulder"), ("l_hip", "r_hip"))]


def vertex_parts(template: Template) -> np.ndarray:
    """(V,) coarse body part of each template vertex, by its dominant bone (torso for the rest)."""
    return body_parts.vertex_parts(template.weights)


def posed_vertices(template: Template, positions: np.ndarray) -> np.ndarray:
    """(F, V, 3) template vertices skinned to capture-format poses (F, 15, 3), in the poses' own proportions."""
    return skin_bound(template, *bind_to_fit(template, positions))


def splat_labels(vertices: np.ndarray, parts: np.ndarray, camera: Camera, shift, box) -> np.ndarray:
    """(h, w) uint8 part labels of posed vertices in a camera crop box (x0, y0, w, h); nearest vertex wins."""
    x0, y0, w, h = box
    uv, depth = camera.project_with_depth(vertices)
    uv = uv + np.asarray(shift, dtype=np.float64) - [x0, y0]
    px = np.rint(uv).astype(np.int64)
    keep = (depth > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    px, depth, lab = px[keep], depth[keep], parts[keep]
    out = np.zeros((h, w), np.uint8)
    order = np.argsort(-depth, kind="stable")  # far first: nearer vertices overwrite
    out[px[order, 1], px[order, 0]] = lab[order]
    # close the gaps between splatted vertices: a 3x3 fill of empty pixels from their neighbours
    empty = out == 0
    if empty.any():
        import cv2

        grown = cv2.dilate(out, np.ones((3, 3), np.uint8))
        out[empty] = grown[empty]
    return out


def flow_between(image0: np.ndarray, image1: np.ndarray, box, max_fb_error: float = 1.0):
    """Forward flow (h, w, 2) in a crop, and the mask of pixels passing the forward-backward check."""
    import cv2

    x0, y0, w, h = box
    g0 = cv2.cvtColor(image0[y0:y0 + h, x0:x0 + w], cv2.COLOR_RGB2GRAY)
    g1 = cv2.cvtColor(image1[y0:y0 + h, x0:x0 + w], cv2.COLOR_RGB2GRAY)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    forward = dis.calc(g0, g1, None)
    backward = dis.calc(g1, g0, None)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    back_at = cv2.remap(backward, xs + forward[..., 0], ys + forward[..., 1], cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=(1e3, 1e3))
    reliable = np.linalg.norm(forward + back_at, axis=-1) < max_fb_error
    return forward, reliable


def count_votes(labels_k: np.ndarray, candidates_k1: dict, flow: np.ndarray, reliable: np.ndarray) -> dict:
    """Agreeing pixels for each candidate labelling of frame k+1 (keys of ``candidates_k1``), per limb type."""
    h, w = labels_k.shape
    ys, xs = np.nonzero(reliable & (labels_k >= 3))
    tx = np.rint(xs + flow[ys, xs, 0]).astype(np.int64)
    ty = np.rint(ys + flow[ys, xs, 1]).astype(np.int64)
    inside = (tx >= 0) & (tx < w) & (ty >= 0) & (ty < h)
    ys, xs, tx, ty = ys[inside], xs[inside], tx[inside], ty[inside]
    src = labels_k[ys, xs]
    out = {}
    for key, labels in candidates_k1.items():
        dst = labels[ty, tx]
        arm = (np.isin(src, list(ARM_PARTS))) & np.isin(dst, list(ARM_PARTS))  # both arms: same type
        leg = (np.isin(src, list(LEG_PARTS))) & np.isin(dst, list(LEG_PARTS))
        out[key] = (int(np.sum(arm & (src == dst))), int(np.sum(leg & (src == dst))))
    return out


def swap(positions: np.ndarray, arms: bool, legs: bool) -> np.ndarray:
    return FIT_SKELETON.swap_limbs(positions, arms=arms, legs=legs)


def relabel(positions: np.ndarray, torso: bool, arms: bool, legs: bool) -> np.ndarray:
    """Poses (..., 15, 3) with the shoulders and hips, the arms and/or the legs exchanged left for right."""
    out = swap(positions, arms, legs)
    if torso:
        for a, b in _TORSO_PAIRS:
            out[..., [a, b], :] = out[..., [b, a], :]
    return out


_ARM_JOINTS = [FIT_JOINTS.index(j) for j in ("l_elbow", "l_wrist", "r_elbow", "r_wrist")]
_LEG_JOINTS = [FIT_JOINTS.index(j) for j in ("l_knee", "l_ankle", "r_knee", "r_ankle")]


class PosePrior:
    """E_DB (eq. 3): angle-space distance to the nearest database pose.

    The swings live in 28 dimensions, where a KD-tree visits most of its leaves anyway (measured: 2.6 ms per
    query on 35k poses); a blocked float32 matrix product finds the nearest pose of thousands of queries at once
    (about 40x faster here). Above MAX_POSES poses every k-th database frame stands for its neighbours.
    """

    MAX_POSES = 12000

    def __init__(self, swings: np.ndarray):
        flat = np.asarray(swings, dtype=np.float64).reshape(len(swings), -1)
        if len(flat) > self.MAX_POSES:
            # consecutive database frames are a few hundredths of a radian apart: every k-th keeps the coverage
            flat = flat[::-(-len(flat) // self.MAX_POSES)]
        self.swings = flat
        self.points = flat.astype(np.float32)
        self.sq = (self.points ** 2).sum(axis=1)
        self._twice = np.ascontiguousarray(2.0 * self.points.T)  # (28, P): doubling is exact

    @classmethod
    def from_database(cls, db) -> "PosePrior":
        return cls(np.asarray(db.pose_swing, dtype=np.float64)[:, 1:])

    def nearest(self, swings: np.ndarray, block: int = 256) -> tuple[np.ndarray, np.ndarray]:
        """(distances (N,), indices (N,)) of the nearest database swings to ``swings`` (N, 28)."""
        q = np.asarray(swings, dtype=np.float64).reshape(len(swings), -1)
        dist = np.empty(len(q))
        idx = np.empty(len(q), np.int64)
        for start in range(0, len(q), block):  # blocks of (block, P) float32 that stay in the cache
            part = q[start:start + block].astype(np.float32)
            d2 = part @ self._twice
            np.subtract(self.sq[None], d2, out=d2)  # |p|^2 - 2 q.p; |q|^2 added after the minimum
            k = np.argmin(d2, axis=1)
            idx[start:start + len(part)] = k
            # the exact distance of the winner, in float64
            diff = q[start:start + len(part)] - self.swings[k]
            dist[start:start + len(part)] = np.sqrt((diff ** 2).sum(axis=1))
        return dist, idx

    def distance(self, positions: np.ndarray) -> np.ndarray:
        """(F,) distance of each pose's swing angles to the nearest database pose (radians, Euclidean)."""
        swings = FIT_SKELETON.inverse(positions).swing[:, 1:]
        return self.nearest(swings)[0]


@dataclass
class ConsistencyResult:
    frames: np.ndarray
    positions: np.ndarray  # (F, 15, 3) consistent labelling
    flips: np.ndarray  # (F, 2) bool: arms, legs swapped relative to the initial stage
    criterion: list[str]  # per frame: "start", "flow", "temporal"; then "+global" where the global step flipped
    energies: dict = field(default_factory=dict)
    chosen: np.ndarray | None = None  # (F,) which of the initial stage's candidates each frame took (0: its best)

    def extra(self) -> dict:
        out = {"flips_vs_initial": self.flips.astype(int).tolist(), "criterion": self.criterion, "global": self.energies}
        if self.chosen is not None:
            out["candidate"] = np.asarray(self.chosen).astype(int).tolist()
        return out


def _motion(a: np.ndarray, b: np.ndarray, joints) -> float:
    return float(np.linalg.norm(a[joints] - b[joints], axis=-1).sum())


def label_sequence(frames, positions, prior: PosePrior, pair_costs=None, lambda_db: float = LAMBDA_DB,
                   lambda_t: float = LAMBDA_T) -> tuple[np.ndarray, list[str]]:
    """The flip state (arms, legs) of every frame, jointly optimal over each segment (Viterbi).

    Unary cost: lambda_DB * E_DB of the frame's pose under that labelling.
    Pairwise cost between consecutive frames: lambda_t * how far the limb
    joints move (metres) for that relative flip, or, where ``pair_costs``
    gives flow evidence for a frame pair, that instead. One mislabelled frame
    thus cannot flip everything after it, as a greedy chain would.
    """
    F = len(frames)
    states = np.zeros((F, 2), bool)
    how = ["temporal"] * F
    for seg in segments(frames):
        idx = list(range(seg.start, seg.stop))
        unary = np.stack([lambda_db * prior.distance(swap(positions[seg], *flip)) for flip in FLIPS], axis=1)  # (n, 4)
        n = len(idx)
        cost = unary[0].copy()
        back = np.zeros((n, 4), np.int64)
        for t in range(1, n):
            a, b = idx[t - 1], idx[t]
            pair = np.zeros((4, 4))
            evidence = pair_costs.get((a, b)) if pair_costs else None
            for i, fa in enumerate(FLIPS):
                for j, fb in enumerate(FLIPS):
                    rel = (fa[0] ^ fb[0], fa[1] ^ fb[1])
                    if evidence is not None:
                        pair[i, j] = evidence[rel]
                    else:
                        moved = swap(positions[b], *rel)
                        pair[i, j] = lambda_t * (_motion(moved, positions[a], _ARM_JOINTS) + _motion(moved, positions[a], _LEG_JOINTS))
            total = cost[:, None] + pair  # (from, to)
            back[t] = np.argmin(total, axis=0)
            cost = total[back[t], np.arange(4)] + unary[t]
            if evidence is not None:
                how[b] = "flow"
        state = int(np.argmin(cost))
        for t in range(n - 1, -1, -1):
            states[idx[t]] = FLIPS[state]
            state = back[t, state] if t > 0 else state
        how[seg.start] = "start"
    return states, how


def flow_pair_costs(frames, positions, cameras, shifts, seen, template, footage, lambda_t: float = LAMBDA_T,
                    lambda_flow: float = 1.0, votes_only: bool = False) -> dict:
    """{(a, b): {relative flip: cost}} for consecutive frame pairs with optical-flow evidence.

    The cost of a relative flip is the 3D motion term (left out with ``votes_only``) plus ``lambda_flow``
    times the share of limb votes that disagree with it (arms and legs each).
    Pairs with fewer than MIN_VOTES votes for a limb type keep the motion term alone for it.
    """
    parts = vertex_parts(template)
    out = {}
    for seg in segments(frames):
        idx = list(range(seg.start, seg.stop))
        verts = {i: posed_vertices(template, positions[i][None])[0] for i in idx}
        for a, b in zip(idx[:-1], idx[1:]):
            arm_votes = {False: 0, True: 0}
            leg_votes = {False: 0, True: 0}
            cands = None
            for c, cam in enumerate(cameras):
                if not (seen[a, c] and seen[b, c]):
                    continue
                img0, img1 = footage(c, int(frames[a])), footage(c, int(frames[b]))
                if img0 is None or img1 is None:
                    continue
                if cands is None:  # the arms-swapped and legs-swapped candidates at frame b, skinned once
                    cands = {flip: posed_vertices(template, swap(positions[b], *flip)[None])[0]
                             for flip in ((True, False), (False, True))}
                    cands[(False, False)] = verts[b]
                box = _box(cam, [verts[a]] + list(cands.values()), shifts[a, c])
                if box is None:
                    continue
                labels_k = splat_labels(verts[a], parts, cam, shifts[a, c], box)
                labels = {flip: splat_labels(v, parts, cam, shifts[b, c], box) for flip, v in cands.items()}
                flow, reliable = flow_between(img0, img1, box)
                votes = count_votes(labels_k, labels, flow, reliable)
                arm_votes[False] += votes[(False, False)][0]
                arm_votes[True] += votes[(True, False)][0]
                leg_votes[False] += votes[(False, False)][1]
                leg_votes[True] += votes[(False, True)][1]
            costs = {}
            for rel in FLIPS:
                moved = swap(positions[b], *rel)
                cost = 0.0 if votes_only else \
                    lambda_t * (_motion(moved, positions[a], _ARM_JOINTS) + _motion(moved, positions[a], _LEG_JOINTS))
                for votes, flipped in ((arm_votes, rel[0]), (leg_votes, rel[1])):
                    total = votes[False] + votes[True]
                    if total >= MIN_VOTES:
                        cost += lambda_flow * (1.0 - votes[flipped] / total)
                costs[rel] = cost
            if sum(arm_votes.values()) + sum(leg_votes.values()) >= MIN_VOTES:
                out[a, b] = costs
    return out


@dataclass
class ConsistencyWeights:
    """Weights of the sequence labelling (eq. 2 with the local evidence): every term is made dimensionless by a
    typical size, so that a weight of 1 means "one typical unit of this term".

    * ``t``: E_t, the triangulation error of the chosen combination (per 0.01 = 1 px at a 100 px player);
    * ``db``: E_DB (eq. 3), radians of angle-space distance to the nearest database pose (per 0.3 rad);
    * ``motion``: how fast the body moves between frames, joints relative to the pelvis and the pelvis itself
      (per 0.03 m in 0.04 s, a walk's typical step from frame to frame at 25 fps; at 60 fps the same speed is
      0.0125 m per frame, so the term is a speed and its weight means the same at every frame rate);
    * ``heading``: a moving player mostly faces where he goes: 1 - cos of the angle between the torso's facing
      and the direction of travel, where the player moves faster than 0.6 m/s.
    """

    t: float = 1.0
    db: float = 0.5
    motion: float = 1.0
    heading: float = 0.5
    flow: float = 1.0


SCALE_T, SCALE_DB, SCALE_MOTION = 0.01, 0.3, 0.03
MOTION_FPS = 25.0  # the frame rate SCALE_MOTION is a typical move per frame at
MOVING_M_S = 0.6


def facing(positions: np.ndarray) -> np.ndarray:
    """(..., 2) unit horizontal direction the torso faces (left hip minus right hip, crossed with up)."""
    lateral = positions[..., FIT_JOINTS.index("l_hip"), :] - positions[..., FIT_JOINTS.index("r_hip"), :]
    lateral = lateral + positions[..., FIT_JOINTS.index("l_shoulder"), :] - positions[..., FIT_JOINTS.index("r_shoulder"), :]
    f = np.stack([lateral[..., 1], -lateral[..., 0]], axis=-1)  # lateral x up, horizontal part
    return f / np.maximum(np.linalg.norm(f, axis=-1, keepdims=True), 1e-9)


def travel_directions(frames: np.ndarray, pelvis: np.ndarray, fps: float, half: int = 3) -> np.ndarray:
    """(F, 2) unit direction of travel where the pelvis moves faster than MOVING_M_S (zeros elsewhere), from a
    track smoothed over +-``half`` frames."""
    F = len(frames)
    out = np.zeros((F, 2))
    for seg in segments(frames):
        idx = np.arange(seg.start, seg.stop)
        if len(idx) < 3:
            continue
        xy = pelvis[idx, :2]
        for k, t in enumerate(idx):
            a, b = max(0, k - half), min(len(idx) - 1, k + half)
            if b == a:
                continue
            v = (xy[b] - xy[a]) * fps / (frames[idx[b]] - frames[idx[a]])
            speed = np.linalg.norm(v)
            if speed > MOVING_M_S:
                out[t] = v / speed
    return out


def _motion_costs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, B) mean distance (m) the joints move from poses a (A, 15, 3) to poses b (B, 15, 3), each relative to
    its pelvis, plus the pelvis's own move."""
    ra, rb = a - a[:, :1], b - b[:, :1]
    rel = np.linalg.norm(ra[:, None] - rb[None], axis=-1).mean(axis=-1)
    root = np.linalg.norm(a[:, None, 0] - b[None, :, 0], axis=-1)
    return rel + root


def candidate_prior_distances(candidates: np.ndarray, errors: np.ndarray, prior: "PosePrior") -> np.ndarray:
    """(F, M * L) E_DB of every candidate (F, M, 15, 3) under every labelling of :data:`LABELLINGS`, the unary term
    :func:`choose_sequence` spends most of its time on (the initial stage keeps it for the consistency stage)."""
    flat, _valid, safe = _labelled_candidates(candidates, errors)
    F, ML = flat.shape[:2]
    return prior.distance(safe.reshape(-1, 15, 3)).reshape(F, ML)


def _labelled_candidates(candidates: np.ndarray, errors: np.ndarray):
    """(every candidate under every labelling (F, M * L, 15, 3), which are valid (F, M * L), the same with the invalid
    ones zeroed)."""
    M = errors.shape[1]
    L = len(LABELLINGS)
    flat = np.stack([relabel(candidates[:, m], *lab) for m in range(M) for lab in LABELLINGS], axis=1)  # (F, M*L, 15, 3)
    valid = np.repeat(np.isfinite(errors), L, axis=1) & np.all(np.isfinite(flat), axis=(2, 3))
    return flat, valid, np.where(valid[..., None, None], flat, 0.0)


def choose_sequence(frames, candidates: np.ndarray, errors: np.ndarray, prior: "PosePrior", weights: ConsistencyWeights,
                    fps: float = 25.0, pair_costs=None, prior_distances: np.ndarray | None = None):
    """Per frame the candidate combination and the labelling (arms, legs swapped) that together minimise, over
    each segment (Viterbi), the unary terms (E_t, E_DB, heading) plus the motion between frames.

    ``candidates`` (F, M, 15, 3) and ``errors`` (F, M) come from the initial stage (NaN / +inf: no candidate).
    ``pair_costs`` optionally add flow evidence per frame pair and relative flip. Returns (choice (F,),
    states (F, 3) bool: torso, arms, legs swapped (:data:`LABELLINGS`), how (F,) the evidence that linked each
    frame to the previous one). ``prior_distances`` (:func:`candidate_prior_distances` of the same candidates)
    spare computing E_DB again.
    """
    F, M = errors.shape
    L = len(LABELLINGS)
    choice = np.zeros(F, np.int64)
    states = np.zeros((F, 3), bool)
    how = ["temporal"] * F
    if F == 0:
        return choice, states, how
    flat, valid, safe = _labelled_candidates(candidates, errors)
    e_t = np.repeat(np.where(np.isfinite(errors), errors, 0.0), L, axis=1)
    if prior_distances is not None and np.shape(prior_distances) == (F, M * L):
        e_db = np.asarray(prior_distances)
    else:
        e_db = prior.distance(safe.reshape(-1, 15, 3)).reshape(F, M * L)
    best = np.where(np.isfinite(errors[:, 0])[:, None, None], candidates[:, 0], 0.0)
    travel = travel_directions(np.asarray(frames), best[:, 0], fps)
    heading = 1.0 - np.einsum("fsk,fk->fs", facing(safe), travel)
    heading[np.linalg.norm(travel, axis=1) == 0] = 0.0
    unary = weights.t * e_t / SCALE_T + weights.db * e_db / SCALE_DB + weights.heading * heading
    unary[~valid] = np.inf
    # the relative (arms, legs) flip between two labellings, for the flow evidence
    rel_flip = np.array([[FLIPS.index((a[1] ^ b[1], a[2] ^ b[2])) for b in LABELLINGS] for a in LABELLINGS])
    motion_scale = SCALE_MOTION * MOTION_FPS / fps  # a typical move per frame at this frame rate
    for seg in segments(frames):
        idx = list(range(seg.start, seg.stop))
        n = len(idx)
        cost = unary[idx[0]].copy()
        back = np.zeros((n, M * L), np.int64)
        for k in range(1, n):
            a, b = idx[k - 1], idx[k]
            pair = weights.motion * _motion_costs(safe[a], safe[b]) / motion_scale
            evidence = pair_costs.get((a, b)) if pair_costs else None
            if evidence is not None:
                table = np.array([evidence[f] for f in FLIPS])
                pair = pair + weights.flow * table[np.tile(rel_flip, (M, M))]
                how[b] = "flow"
            total = cost[:, None] + pair
            back[k] = np.argmin(total, axis=0)
            cost = total[back[k], np.arange(M * L)] + unary[b]
        state = int(np.argmin(cost))
        for k in range(n - 1, -1, -1):
            choice[idx[k]], lab = divmod(state, L)
            states[idx[k]] = LABELLINGS[lab]
            state = back[k, state] if k > 0 else state
        how[seg.start] = "start"
    return choice, states, how


def make_consistent(frames: np.ndarray, positions: np.ndarray, error: np.ndarray, cameras: list[Camera],
                    shifts: np.ndarray, seen: np.ndarray, template: Template, prior: PosePrior, footage=None,
                    lambda_db: float = LAMBDA_DB, lambda_t: float = LAMBDA_T, evidence: str = "temporal",
                    lambda_flow: float = 0.3, candidates: np.ndarray | None = None,
                    candidate_error: np.ndarray | None = None, weights: ConsistencyWeights | None = None,
                    fps: float = 25.0, candidate_prior: np.ndarray | None = None) -> ConsistencyResult:
    """Consistent left/right labelling of one player's initial poses.

    With ``candidates`` (the initial stage's best combinations per frame, (F, M, 15, 3), and their E_t) the
    sequence also chooses among them (:func:`choose_sequence`): a flip in one camera alone, or a front/back
    confusion, is another combination, not a relabelling of the 3D joints. Without them only the labelling of
    ``positions`` is chosen (:func:`label_sequence`, the paper's eq. 2 over segments).

    ``evidence`` "flow" adds the optical-flow votes of the cameras with
    footage (``footage(camera_index, frame)`` returns an RGB image or None) to
    the 3D temporal criterion; "temporal" uses the criterion alone. Measured
    (see the notes): on the independent sample, whose kit is one dark colour,
    the flow votes on the thin arms mislead, so "temporal" is the default.
    ``shifts`` (F, C, 2) are the initial stage's camera shifts and ``seen``
    (F, C) says which cameras saw the player in each frame. ``candidate_prior`` is the candidates' E_DB when the
    initial stage kept it (:func:`candidate_prior_distances`).
    """
    if evidence not in ("flow", "temporal"):
        raise ValueError(f"evidence must be 'flow' or 'temporal', not {evidence!r}")
    use_flow = evidence == "flow" and footage is not None
    with_candidates = candidates is not None and candidate_error is not None and len(frames) > 0
    # with candidates the Viterbi has its own motion term: the flow costs are the votes' disagreement alone
    pair_costs = flow_pair_costs(frames, positions, cameras, shifts, seen, template, footage, lambda_t, lambda_flow,
                                 votes_only=with_candidates) if use_flow else {}
    chosen = np.zeros(len(frames), np.int64)
    if with_candidates:
        chosen, states, how = choose_sequence(frames, candidates, candidate_error, prior, weights or ConsistencyWeights(),
                                              fps, pair_costs, candidate_prior)
        base = candidates[np.arange(len(frames)), chosen]
        error = candidate_error[np.arange(len(frames)), chosen]
    else:
        states, how = label_sequence(frames, positions, prior, pair_costs, lambda_db, lambda_t)
        base = positions
    out = np.stack([(relabel(p, *st) if len(st) == 3 else swap(p, *st)) for p, st in zip(base, states)]) \
        if len(base) else positions.copy()
    result = ConsistencyResult(np.asarray(frames), out, states, how,
                               segment_energies(frames, out, error, prior, lambda_db, lambda_t))
    result.chosen = chosen
    return result


def segment_energies(frames, positions: np.ndarray, error: np.ndarray, prior: "PosePrior",
                     lambda_db: float = LAMBDA_DB, lambda_t: float = LAMBDA_T) -> dict:
    """{"first-last": {E_DB, E_t, E_g}} per run of consecutive ``frames`` of the chosen poses: what
    make_consistent reports."""
    energies = {}
    for seg in segments(frames):
        e_db = float(prior.distance(positions[seg]).mean())
        e_t = float(np.mean(error[seg])) if len(error) else 0.0
        energies[f"{int(frames[seg.start])}-{int(frames[seg.stop - 1])}"] = {
            "E_DB": round(e_db, 5), "E_t": round(e_t, 5), "E_g": round(lambda_db * e_db + lambda_t * e_t, 5)}
    return energies


def _box(camera: Camera, vertex_sets, shift, margin: int = 6):
    uv = np.concatenate([camera.project(v, shift) for v in vertex_sets])
    x0, y0 = np.floor(uv.min(axis=0)).astype(int) - margin
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + margin
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, camera.width - 1), min(y1, camera.height - 1)
    if x1 <= x0 or y1 <= y0:
        return None
    return int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)


def flip_from(frames: np.ndarray, positions: np.ndarray, frame: int, arms: bool = False, legs: bool = False) -> np.ndarray:
    """The one-click fix: swap the arms and/or legs from ``frame`` to the end of its segment."""
    out = positions.copy()
    frames = np.asarray(frames)
    for seg in segments(frames):
        if frames[seg.start] <= frame <= frames[seg.stop - 1]:
            start = seg.start + int(np.searchsorted(frames[seg], frame))
            out[start:seg.stop] = swap(positions[start:seg.stop], arms, legs)
            return out
    raise ValueError(f"frame {frame} is not a fitted frame")
