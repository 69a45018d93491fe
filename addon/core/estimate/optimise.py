"""Space-time pose optimisation (paper, section V, eq. 4-9), for whole sequences at once.

Variables: per frame the root position, the root orientation (rotation vector) and two swing angles per bone;
per sequence the bone lengths (left = right, shared by all frames, started from the initial poses' median) and
one 2D shift per camera (the cameras are static, so is their calibration error). Energy per frame, eq. 4:

    E = w_s E_s + w_f E_f + w_DB E_DB + w_rot E_rot + w_p E_p + w_l E_l

on the paper's definitions:

* E_s (eq. 5): the mean over cameras and the points J+ (the 15 joints and every bone's midpoint) of the
  distance transform at the point's projection (with the camera's shift), divided by the larger side of the
  silhouette's bounding box. Pixels of other players count as inside: a joint behind another player is not
  pulled into the part that is visible. With a depth (``inner_depth``, the default 0.8; 0 is the paper's), a
  point also pays what it lacks of lying that share of its body's radius inside the silhouette.
* E_f (eq. 6): the mean over the silhouette's grid cells (every ``cell_stride``-th, not possibly occluded) of
  the distance from the cell's back-projected ray (lens distortion included) to the nearest point of J+, the
  minimum inside the sum (method notes), in pixels at the player's depth divided by the same box side, so
  that E_s and E_f share a unit. By default (``filling_points="bones"``) the ray is measured against a body
  instead of points: a capsule around every bone, the skull, the hands and the feet, their girth measured per
  player from the silhouettes (``body_width``).
* E_DB (eq. 3): the angle-space distance of the swings to the nearest database pose.
* E_rot (eq. 7): 1 / (2 |J|) times the squared differences of the angles to both neighbouring frames, the root's
  orientation compared as the angle of the rotation between the two frames, not as a difference of rotation
  vectors (near a 180 degree heading those jump).
* E_p (eq. 8): the norm of the root's move to both neighbours.
  Both are rates in time, not per frame: a change from frame to frame is divided by the frame time in units of
  REFERENCE_FRAME_S (a change of change by its square), so that a weight means the same at 25, 50 or 60 fps
  (the weights were chosen at 25 fps, where the factor is 1).
* E_l (eq. 9): the mean squared change of the bone lengths from their initial values.

Optimiser: Levenberg-Marquardt on the whole sequence. E_s, E_f, E_DB and E_p are sums of distances, not of
squares; iteratively reweighted least squares turns each into a weighted sum of squares around the current
state, so that the minimised energy is the paper's. The Jacobian is numerical: each frame's residuals are
evaluated for that frame's 34 variables and the shared ones perturbed, all candidates in one vectorised call;
the temporal terms couple neighbouring frames, so the normal equations are block-tridiagonal with a dense
border for the shared variables, one sparse solve per iteration. A step is kept only when the true energy
drops. Deterministic.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ..capture.camera import Camera
from ..capture.format import Capture, player_silhouette
from ..database.silhouette import bounding_box, fit_to_grid
from ..skeleton import FIT_SKELETON, AnglePose

N_JOINTS = FIT_SKELETON.n_joints
_SEGMENTS = np.arange(1, N_JOINTS)
# One frame's state, in this order: the root position (m), the root orientation (rotation vector, rad) and two
# swing angles (rad) for each segment 1..14. FrameStates names these parts of an array of states.
ROOT_POSITION = slice(0, 3)
ROOT_ROTATION = slice(3, 6)
SWINGS = slice(6, 6 + 2 * (N_JOINTS - 1))
LOCAL = SWINGS.stop  # variables per frame (34)
# Levenberg-Marquardt. The numerical Jacobians move a state variable or a bone length by JACOBIAN_STEP (m or rad)
# and a camera shift by SHIFT_JACOBIAN_STEP_PX.
JACOBIAN_STEP = 1e-4
SHIFT_JACOBIAN_STEP_PX = 1e-2
# The IRLS floors of E_DB (an angle-space distance, rad) and of E_p (the root's move, m); E_s and E_f take
# OptimiseSettings.irls_floor.
PRIOR_IRLS_FLOOR = 0.05
MOVE_IRLS_FLOOR_M = 0.01
MIN_BONE_LENGTH_M = 0.02  # no step makes a bone shorter
# The damping drops by DAMPING_DOWN (to MIN_DAMPING at least) after a step that lowers the energy and grows by
# DAMPING_UP after one that does not; an iteration tries STEP_ATTEMPTS steps before it gives up (a minimum).
DAMPING_DOWN = 3.0
DAMPING_UP = 8.0
MIN_DAMPING = 1e-6
STEP_ATTEMPTS = 4
# The time unit of the temporal terms: the frame time of the 25 fps captures the weights were chosen on.
REFERENCE_FRAME_S = 1.0 / 25.0
DT_SIDE_PX = 256  # silhouettes larger than this get their distance transform at this size
# shared bone lengths: one variable per left/right pair (and per unpaired segment)
_LENGTH_GROUPS = [sorted({j, int(FIT_SKELETON.mirror[j])}) for j in range(1, N_JOINTS) if FIT_SKELETON.mirror[j] >= j]


@dataclass
class OptimiseSettings:
    """Weights and schedule. The defaults were chosen on the development set (see the notes and ``addon.cli
    tune``); ``EstimateSettings.paper()`` (:mod:`.settings`, with every range) gives Table I's weights on the
    paper's own terms."""

    w_s: float = 9.0
    w_f: float = 15.0
    # chosen by leave-one-subject-out (bench.heldout_choice --option w_db=0.0125,0.025,0.05,0.1): 0.025 on 8 of 8
    # folds against 0.05 (86.9 mm held out against 89.0) and on 6 of 8 against 0.0125; where the database holds no
    # close pose a lighter pull towards it lets the silhouettes take the fit below the coverage floor
    w_db: float = 0.025
    w_rot: float = 2.0
    w_p: float = 1.0
    w_l: float = 20.0
    # Levenberg-Marquardt iterations over the whole sequence at most (it stops earlier when no step lowers eq. 4).
    # Chosen by leave-one-subject-out over the held-out suite (bench.heldout_choice): 15 against 10 and 6 on every
    # fold (86.6, 87.8, 89.9 mm held out), then 25 against 15 on every fold (87.8 against 89.0 at w_db 0.05)
    iterations: int = 25
    # stop once an iteration lowers eq. 4 by less than this share of it (0: run all ``iterations``): a converged
    # sequence stops paying for iterations that move it by next to nothing. At 0.005 the suite runs 368 iterations
    # in all against 473 without the stop, for 86.05 mm held out against 85.75 (w_db 0.025, 25 iterations): the
    # 0.3 mm buys back the time the 25 iterations cost (issue 23's 0.1 s per player-frame)
    stop_gain: float = 0.005
    lengths: bool = True  # refine the shared bone lengths
    # where the bone lengths start (start_lengths): "median" robust over the triangulated frames the cameras agree
    # on; "hypotheses" the cameras' chosen hypotheses' own lengths at the player's scale; "scaled" the triangulated
    # proportions at the hypotheses' size; "blend" the geometric mean of "median" and "hypotheses"; "mean" the
    # triangulated lengths of every frame. "scaled" was chosen on 7 of 8 folds of leave-one-subject-out (81.36 mm
    # in-sample against 82.99 for "median", 81.64 "blend", 82.23 "hypotheses"; 81.76 held out; bench.heldout_choice
    # --option length_start=median,scaled,blend,hypotheses): the triangulated sizes were 0.964 of the truth's
    length_start: str = "scaled"
    shifts: bool = True  # optimise the per-camera shifts
    cell_stride: int = 3
    # what eq. 6 measures a silhouette cell's ray against: "bones", the body around its bones (each bone a
    # capsule, the skull above the head); "joints+midpoints" (J+) or "joints", the paper's points, which the
    # truth does not fill better than a distorted fit (measured on the development set)
    filling_points: str = "bones"
    # the body's girth for eq. 6's "bones": a factor on the template's capsule radii (_RADII); 0 measures it per
    # player, the factor whose capsule body covers as much of its unoccluded silhouettes as they cover
    # (measure_body_width). A fixed girth makes a heavy player's fit spread its limbs to fill his silhouette: on
    # held-out captures the truth then costs more than a wrong fit (the energy, not the search, at fault).
    body_width: float = 0.0
    # eq. 5 with depth: a point of J+ must also lie at least this share of its body's radius (eq. 6's capsules at
    # the player's girth, in pixels at his depth) inside the silhouette, not merely inside it (0: the paper's
    # eq. 5). Eq. 5 and 6 alone are one-sided: eq. 6 asks the body to cover the silhouette, eq. 5 only that the
    # points be inside it, so a limb may lie anywhere within its silhouette's width; with a depth its axis keeps
    # off the silhouette's edge, where the body around it would stick out. Chosen by leave-one-subject-out
    # (bench.heldout_choice --option inner_depth=0.8 against the suite's 0): 8 of 8 folds, 82.4 mm held out
    # against 85.1, better on 17 of 24 captures (2 cameras 106.5 -> 100.2 mm; with View.inner in float32, 82.8 in
    # float16 as shipped, make bench-heldout); 0.8 was the best of 0, 0.5 and 0.8
    # on two development captures (s09_run_3cam_exact 48.6 / 49.3 / 46.1 mm, s02_walk_3cam 33.6 / 33.5 / 31.0)
    inner_depth: float = 0.8
    irls_floor: float = 0.004  # distances (in box sides) below this are reweighted as this
    damping: float = 1e-3  # initial Levenberg-Marquardt damping
    # "velocity": eq. 7 and 8 as printed, on the change from frame to frame; summed over a whole sequence they
    # shrink the motion (a run's path gets shorter, a swing smaller). "acceleration": the same terms on the
    # change of that change, which a steady motion does not pay for (measured better, see the notes).
    temporal: str = "acceleration"


@dataclass
class View:
    """What one camera sees of the player in one frame."""

    camera: Camera
    dt: np.ndarray  # distance transform of the complement of the silhouette and its possible occluders, over a crop
    origin: tuple[int, int]  # crop's top-left pixel
    size: float  # larger side of the silhouette's bounding box, px
    cells: np.ndarray  # (M, 2) pixels of the silhouette's grid cells
    base_dirs: np.ndarray  # (M, 3) unnormalised ray directions at zero shift (distortion removed)
    shift_dirs: np.ndarray  # (2, 3) change of the directions per pixel of shift
    scale: float = 1.0  # dt's pixels per image pixel (a tall silhouette's distances are computed scaled down)
    bbox: tuple | None = None  # (x0, y0, x1, y1) of the silhouette, image pixels
    occluded: bool = False  # another player may hide part of it (some grid cells possibly occluded)
    inner: np.ndarray | None = field(default=None, repr=False)  # made by inner_dt when first asked for

    def inner_dt(self) -> np.ndarray:
        """The distance (image pixels) of every pixel of the crop inside the silhouette (or a possible occluder)
        to the nearest pixel outside it; 0 outside. Made on first use: only eq. 5 with a depth needs it."""
        if self.inner is None:
            import cv2

            # float16 (0.01 px at 10 px): a view keeps it beside its distance transform for the whole run
            self.inner = (cv2.distanceTransform((self.dt == 0).astype(np.uint8), cv2.DIST_L2, 5)
                          / self.scale).astype(np.float16)
        return self.inner


@dataclass
class OptimiseResult:
    frames: np.ndarray
    positions: np.ndarray
    angles: AnglePose
    lengths: np.ndarray
    shifts: np.ndarray  # (F, C, 2)
    energy_before: float
    energy_after: float
    seconds: float
    terms_before: dict = field(default_factory=dict)
    terms_after: dict = field(default_factory=dict)
    silhouette_error: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (F,) E_s per frame, final
    iterations: int = 0
    body_width: float = 1.0  # the factor on the capsule radii eq. 6 used (OptimiseSettings.body_width)
    energies: list = field(default_factory=list)  # eq. 4 per frame before the first iteration and after each

    def extra(self) -> dict:
        return {"energy_before": round(self.energy_before, 5), "energy_after": round(self.energy_after, 5),
                "E_s": np.round(self.silhouette_error, 6).tolist(),
                "terms_before": self.terms_before, "terms_after": self.terms_after,
                "bone_lengths": np.round(self.lengths, 4).tolist(), "seconds": round(self.seconds, 3),
                "iterations": self.iterations, "shifts": np.round(self.shifts, 3).tolist(),
                "body_width": round(self.body_width, 4),
                "energy_history": [round(e, 6) for e in self.energies]}


def prepare_views(capture: Capture, player: int, frames: np.ndarray, seen: np.ndarray, cell_stride: int = 3,
                  observations: dict | None = None):
    """views[t][c]: View or None, from the masks (one decode per camera-frame). ``observations`` (the initial
    stage's :func:`~.initial.observe`, which keeps each camera-frame's :class:`SilhouetteCrop`) spare the masks a
    second decode: the views made from them are the same."""
    views = []
    kept = {}
    for cam in capture.cameras:
        obs = (observations or {}).get((player, cam.name))
        if obs is not None and obs.crops is not None:
            kept[cam.name] = (obs, {int(f): t for t, f in enumerate(obs.frames)})
    for t, frame in enumerate(frames):
        row = []
        for c, cam in enumerate(capture.cameras):
            if not seen[t, c]:
                row.append(None)
                continue
            obs, index = kept.get(cam.name, (None, {}))
            k = index.get(int(frame))
            if k is not None and obs.crops[k] is not None:
                fitted = (obs.query.grids[k], ~obs.query.valid[k], obs.fits[k])
                row.append(view_from_crop(cam, obs.crops[k], fitted, cell_stride))
                continue
            mine, others = player_silhouette(capture.read_mask(cam.name, int(frame)), player)
            row.append(view_of(cam, mine, others, cell_stride))
        views.append(row)
    return views


@dataclass
class SilhouetteCrop:
    """What a View needs of a camera-frame's mask beside its grid fit: the silhouette's bounding box and, over the
    crop around it (the box grown by its larger side each way, within the image), the silhouette and the pixels
    that may occlude it. Kept bit-packed, only over the part of the crop they cover (a few hundred bytes for a
    broadcast player), so that the initial stage can keep one per camera-frame for the optimisation."""

    bbox: tuple[int, int, int, int]  # (x0, y0, x1, y1) inclusive, of the silhouette
    origin: tuple[int, int]  # the crop's top-left pixel
    shape: tuple[int, int]  # the crop's (height, width)
    part: tuple[int, int, int, int]  # (row, col, height, width) in the crop of the packed part; the rest is empty
    packed: np.ndarray  # np.packbits of that part

    @classmethod
    def of(cls, width: int, height: int, mine: np.ndarray, others: np.ndarray | None = None,
           bbox: tuple[int, int, int, int] | None = None, first_row: int = 0) -> "SilhouetteCrop | None":
        """The crop of a silhouette ``mine`` (bool image, ``bbox`` its bounding box when known) in a ``width`` x
        ``height`` camera, with ``others`` the pixels that may occlude it; None for an empty silhouette. ``mine``
        and ``others`` may be the image's rows from ``first_row`` on only (the rest empty); ``bbox`` is in the
        image's pixels."""
        if bbox is None:
            box = bounding_box(mine)
            if box is None:
                return None
            bbox = (box[0], box[1] + first_row, box[2], box[3] + first_row)
        x0, y0, x1, y1 = (int(v) for v in bbox)
        margin = max(x1 - x0 + 1, y1 - y0 + 1)
        cx0, cy0 = max(0, x0 - margin), max(0, y0 - margin)
        cx1, cy1 = min(width, x1 + margin + 1), min(height, y1 + margin + 1)
        r0 = max(cy0, first_row)
        r1 = max(r0, min(cy1, first_row + len(mine)))  # the crop's rows that mine and others hold
        inside = mine[r0 - first_row:r1 - first_row, cx0:cx1]
        if others is not None:  # a point on another player may be this one, hidden
            inside = inside | others[r0 - first_row:r1 - first_row, cx0:cx1]
        cover = bounding_box(inside) or (0, 0, -1, -1)
        part = inside[cover[1]:cover[3] + 1, cover[0]:cover[2] + 1]
        return cls((x0, y0, x1, y1), (cx0, cy0), (cy1 - cy0, cx1 - cx0), (r0 - cy0 + cover[1], cover[0]) + part.shape,
                   np.packbits(part, axis=None))

    def inside(self) -> np.ndarray:
        """(h, w) bool over the crop: the silhouette or a possible occluder."""
        out = np.zeros(self.shape, bool)
        r, c, h, w = self.part
        if h and w:
            out[r:r + h, c:c + w] = np.unpackbits(self.packed, count=h * w).reshape(h, w).astype(bool)
        return out


def view_of(cam: Camera, mine: np.ndarray, others: np.ndarray | None = None, cell_stride: int = 3) -> View | None:
    """The View of a silhouette ``mine`` (bool image) with ``others`` the pixels that may occlude it."""
    bbox = bounding_box(mine)
    if bbox is None:
        return None
    return view_from_crop(cam, SilhouetteCrop.of(cam.width, cam.height, mine, others, bbox),
                          fit_to_grid(mine, others, bbox), cell_stride)


def view_from_crop(cam: Camera, crop: SilhouetteCrop, fitted: tuple, cell_stride: int = 3) -> View:
    """The View of a silhouette's crop and its grid fit (``fit_to_grid``'s grid, occluded cells and GridFit)."""
    import cv2

    x0, y0, x1, y1 = crop.bbox
    size = float(max(x1 - x0 + 1, y1 - y0 + 1))
    inside = crop.inside()
    # E_s is in units of the box side, so a silhouette taller than DT_SIDE_PX loses nothing when its distance
    # transform is computed scaled down to that size: a 1,500 px person costs what a broadcast player costs
    scale = min(1.0, DT_SIDE_PX / size)
    if scale < 1.0:
        small = cv2.resize(inside.astype(np.float32), (max(1, round(inside.shape[1] * scale)),
                                                       max(1, round(inside.shape[0] * scale))),
                           interpolation=cv2.INTER_AREA) > 0.5
        scale = small.shape[1] / inside.shape[1]
        inside = small
    dt = cv2.distanceTransform((~inside).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32) / scale
    grid, occluded, fit = fitted
    rr, cc = np.nonzero(grid & ~occluded)
    pick = slice(None, None, max(1, cell_stride))
    cells = fit.grid_to_image(np.stack([cc[pick] + 0.5, rr[pick] + 0.5], axis=-1))
    return View(cam, dt, crop.origin, size, cells, *_ray_directions(cam, cells), scale=scale, bbox=crop.bbox,
                occluded=bool(occluded.any()))


def _ray_directions(cam: Camera, cells: np.ndarray, eps: float = 0.5):
    """Unnormalised world ray directions through pixels (distortion removed), and their change per pixel of shift."""
    def dirs(uv):
        xy = cam.undistort(cam.pixels_to_normalised(uv))
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1) @ cam.R

    base = dirs(cells)
    if len(cells) == 0:
        return base.reshape(0, 3), np.zeros((2, 3))
    # the ray through u - s: linear in s near the cells (the distortion varies slowly over a player)
    centre = cells.mean(axis=0, keepdims=True)
    shift_dirs = np.stack([(dirs(centre - eps * np.eye(2)[k]) - dirs(centre + eps * np.eye(2)[k]))[0] / (2 * eps)
                           for k in range(2)])
    return base, shift_dirs


def _sample(dt: np.ndarray, origin, uv: np.ndarray, scale: float = 1.0, inner: np.ndarray | None = None):
    """Bilinear distance-transform values (image pixels) at pixels uv (..., 2); beyond the crop, the distance grows
    on. ``dt`` holds image-pixel distances on a grid of ``scale`` cells per image pixel. With ``inner`` (a grid of
    dt's shape: the view's inner distances), (dt's values, inner's) at the same points from one set of bilinear
    weights, inner's beyond the crop its edge's."""
    x = (uv[..., 0] - origin[0]) * scale
    y = (uv[..., 1] - origin[1]) * scale
    h, w = dt.shape
    xc, yc = np.clip(x, 0, w - 1.001), np.clip(y, 0, h - 1.001)
    outside = np.hypot(x - xc, y - yc)
    x0, y0 = np.floor(xc).astype(np.int64), np.floor(yc).astype(np.int64)
    fx, fy = xc - x0, yc - y0

    def bilinear(grid):
        return (grid[y0, x0] * (1 - fx) * (1 - fy) + grid[y0, x0 + 1] * fx * (1 - fy)
                + grid[y0 + 1, x0] * (1 - fx) * fy + grid[y0 + 1, x0 + 1] * fx * fy)

    v = bilinear(dt) + outside / scale
    return v if inner is None else (v, bilinear(inner))


def _pixels_per_metre(cam: Camera, roots: np.ndarray) -> np.ndarray:
    """(N,) image pixels per metre at the depth of each pose's root (N, 3): eq. 5's depths and eq. 6's distances
    are metres on the body, measured in pixels at the player."""
    return cam.K[0, 0] / np.maximum(cam.to_camera(roots)[:, 2], 1e-3)


def _points_plus(positions: np.ndarray) -> np.ndarray:
    """J+: the joints and the midpoint of every bone, (N, 15 + 14, 3)."""
    mid = 0.5 * (positions[:, _SEGMENTS] + positions[:, FIT_SKELETON.parents[_SEGMENTS]])
    return np.concatenate([positions, mid], axis=1)


# The body around its bones, for the filling term: (from joint, to joint, radius in metres); then the skull
# above the head joint (the base of the skull), along the neck; then the hands and the feet, which the 15 joints
# end before. Without them a silhouette's feet and hands are cells no capsule covers: the truth pays for them
# (on held-out captures 40 % of its filling distance was nearest an ankle, 20 % a wrist) and a fit pulls its
# ankles and wrists into them. Their sizes are an adult's proportions, not fitted to any capture: a hand 8 cm
# on from the wrist along the forearm; a foot with its sole 5 cm below the ankle along the shin, its heel 3 cm
# behind and its toes 15 cm ahead (each 4 cm round, about 26 cm long). A foot points where the body faces
# (the hips' left-to-right axis crossed with the trunk), square to the shin, so that a pose whose legs are
# labelled left for right points its feet backwards.
_BONES = [(FIT_SKELETON.parents[j], j) for j in range(1, N_JOINTS)]
_RADII = {"thorax": 0.12, "head": 0.06, "l_shoulder": 0.06, "r_shoulder": 0.06, "l_elbow": 0.045, "r_elbow": 0.045,
          "l_wrist": 0.035, "r_wrist": 0.035, "l_hip": 0.09, "r_hip": 0.09, "l_knee": 0.065, "r_knee": 0.065,
          "l_ankle": 0.045, "r_ankle": 0.045}
SKULL_M, SKULL_RADIUS_M = 0.18, 0.09
HAND_M, HAND_RADIUS_M = 0.08, 0.04
SOLE_M, HEEL_M, TOES_M, FOOT_RADIUS_M = 0.05, 0.03, 0.15, 0.04
_BONE_RADII = np.array([_RADII[FIT_SKELETON.joints[j]] for _p, j in _BONES]
                       + [SKULL_RADIUS_M] + [HAND_RADIUS_M] * 2 + [FOOT_RADIUS_M] * 2)


# The body's radius at each point of J+ (the 15 joints, then the bones' midpoints), for eq. 5 with a depth: a
# midpoint takes its bone's, a joint the thinnest of the bones that meet there (a wrist the forearm's).
_JOINT_RADII = [min(_RADII[FIT_SKELETON.joints[j]] for p, j in _BONES if root in (p, j)) for root in range(N_JOINTS)]
_POINT_RADII = np.array(_JOINT_RADII + [_RADII[FIT_SKELETON.joints[j]] for _p, j in _BONES])

_BONE_FROM = [p for p, _j in _BONES]
_BONE_TO = [j for _p, j in _BONES]
_J = FIT_SKELETON.index
_HANDS = [(_J("l_elbow"), _J("l_wrist")), (_J("r_elbow"), _J("r_wrist"))]
_FEET = [(_J("l_knee"), _J("l_ankle")), (_J("r_knee"), _J("r_ankle"))]


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def _bone_segments(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) (N, S, 3) of the body's segments for poses (N, 15, 3): the bones, the skull above the head,
    the hands and the feet (in _BONE_RADII's order)."""
    a = positions[:, _BONE_FROM]
    b = positions[:, _BONE_TO]
    head, thorax = positions[:, _J("head")], positions[:, _J("thorax")]
    up = _unit(head - thorax)
    starts, ends = [a, head[:, None]], [b, (head + SKULL_M * up)[:, None]]
    for elbow, wrist in _HANDS:
        starts.append(positions[:, wrist, None])
        ends.append((positions[:, wrist] + HAND_M * _unit(positions[:, wrist] - positions[:, elbow]))[:, None])
    facing = np.cross(positions[:, _J("l_hip")] - positions[:, _J("r_hip")], thorax - positions[:, _J("pelvis")])
    for knee, ankle in _FEET:
        shin = _unit(positions[:, ankle] - positions[:, knee])
        ahead = _unit(facing - (facing * shin).sum(axis=-1, keepdims=True) * shin)
        sole = positions[:, ankle] + SOLE_M * shin
        starts.append((sole - HEEL_M * ahead)[:, None])
        ends.append((sole + TOES_M * ahead)[:, None])
    return np.concatenate(starts, axis=1), np.concatenate(ends, axis=1)


def _ray_to_bones(origin: np.ndarray, dirs: np.ndarray, positions: np.ndarray,
                  ray_of: np.ndarray | None = None, radii: np.ndarray = _BONE_RADII) -> np.ndarray:
    """(N, M) distance from each ray (unit ``dirs`` (K, M, 3) from ``origin``) to the body of poses (N, 15, 3): to
    the nearest bone, less that bone's radius (``radii`` (S,), zero inside). Candidate n's rays are
    ``dirs[ray_of[n]]`` (by default ``dirs[n]``).

    The candidates of a numerical Jacobian each move one variable, so most of their bones, and their rays, are
    those of candidate 0: only the (candidate, bone) pairs whose bone or rays differ from candidate 0's are
    computed, the others take candidate 0's distances (the same numbers, computed once)."""
    a, b = _bone_segments(positions)  # (N, S, 3)
    N, S = a.shape[:2]
    M = dirs.shape[1]
    ray_of = np.arange(N) if ray_of is None else np.asarray(ray_of)
    w0 = a - origin  # (N, S, 3)
    u0 = b - a
    ww0 = (w0 ** 2).sum(-1)
    uu0 = (u0 ** 2).sum(-1)
    wu0 = np.einsum("nsk,nsk->ns", w0, u0)
    fresh = ~((a == a[:1]).all(axis=2) & (b == b[:1]).all(axis=2))  # (N, S): the bone is not candidate 0's
    fresh[0] = True
    fresh[ray_of != ray_of[0]] = True  # other rays: every bone
    n_idx, s_idx = np.nonzero(fresh)  # candidate 0's bones first, in order
    rays = ray_of[n_idx]
    dist = np.empty((len(n_idx), M))
    for k in np.unique(rays):
        sel = np.flatnonzero(rays == k)
        pn, ps = n_idx[sel], s_idx[sel]
        # components perpendicular to each ray: w = w0 - (w0.d) d, u = u0 - (u0.d) d
        wd = np.einsum("pk,mk->pm", w0[pn, ps], dirs[k])
        ud = np.einsum("pk,mk->pm", u0[pn, ps], dirs[k])
        dist[sel] = _segment_distances(wd, ud, ww0[pn, ps, None], uu0[pn, ps, None], wu0[pn, ps, None],
                                       radii[ps, None])
    every = np.empty((N, S, M))
    every[:] = dist[:S]
    every[n_idx, s_idx] = dist
    return np.maximum(every.min(axis=1), 0.0)


_FRAME_BLOCK = 16  # frames per block of Problem.frame_terms's filling term


def _cell_rays_to_bones(origin: np.ndarray, dirs: np.ndarray, positions: np.ndarray, frame_of: np.ndarray,
                        radii: np.ndarray = _BONE_RADII) -> np.ndarray:
    """(M,) :func:`_ray_to_bones` of rays of several frames: ray m (unit ``dirs[m]`` from ``origin``) to the body of
    the pose ``positions[frame_of[m]]`` (poses (G, 15, 3))."""
    return np.maximum(_rays_to_segments(origin, dirs, positions, frame_of, radii).min(axis=1), 0.0)


def _rays_to_segments(origin: np.ndarray, dirs: np.ndarray, positions: np.ndarray, frame_of: np.ndarray,
                      radii) -> np.ndarray:
    """(M, S) distance from ray m to each segment of the pose ``positions[frame_of[m]]``, less its radius."""
    a, b = _bone_segments(positions)  # (G, S, 3)
    w0 = a - origin
    u0 = b - a
    ww0 = (w0 ** 2).sum(-1)
    uu0 = (u0 ** 2).sum(-1)
    wu0 = np.einsum("nsk,nsk->ns", w0, u0)
    wd = np.einsum("msk,mk->ms", w0[frame_of], dirs)  # (M, S)
    ud = np.einsum("msk,mk->ms", u0[frame_of], dirs)
    return _segment_distances(wd, ud, ww0[frame_of], uu0[frame_of], wu0[frame_of], radii)


MIN_BODY_WIDTH, MAX_BODY_WIDTH = 0.6, 2.2  # measured girths are kept within these factors of the template's
_WIDTH_SAMPLES = 48  # samples across the silhouette's larger side when measuring a body's girth
_WIDTH_VIEWS = 96  # camera-frames a measurement looks at (evenly spread; more change it by little)


def measure_body_width(views, positions: np.ndarray, camera_shifts: np.ndarray) -> float:
    """The factor on the capsule radii at which the capsule body of ``positions`` (F, 15, 3) covers as many pixels
    as the player's silhouettes do, pooled over the camera-frames no other player may hide (1.0 without any).

    A pixel is inside the capsule body at factor k when its ray passes within k r_s of some segment s, i.e. when
    q = min_s d_s / r_s <= k: the factor is the n-th smallest q over the sampled pixels, n the sampled pixels
    inside the silhouettes. Pixels are sampled over each silhouette's box grown by a quarter of its side (where
    the capsules of a pose that fills it lie); the silhouette is the box's inside pixels (another player's lie
    outside the box of an unoccluded silhouette). The pose need not be exact: the area of a body changes little
    with its pose, so the earlier stages' poses measure what the truth would (on held-out captures, 1.50 against
    1.56 for a heavy body, 0.99 against 0.95 for a slim one)."""
    picks = [(t, c) for t, row in enumerate(views) for c, v in enumerate(row) if v is not None and not v.occluded]
    if not picks:
        return 1.0
    picks = [picks[i] for i in np.unique(np.linspace(0, len(picks) - 1, _WIDTH_VIEWS).round().astype(int))]
    inside_count, qs = 0, []
    for t, c in picks:
        view = views[t][c]
        x0, y0, x1, y1 = view.bbox
        grow = 0.25 * view.size
        step = view.size / _WIDTH_SAMPLES
        xs = np.arange(x0 - grow, x1 + grow + 1, step)
        ys = np.arange(y0 - grow, y1 + grow + 1, step)
        u, v = np.meshgrid(xs, ys)
        u, v = u.ravel(), v.ravel()
        # the distance transform is zero inside; outside the crop (off the image) nothing is inside. Pixel (0, 0)'s
        # centre is at (0, 0): pixel j spans [j - 0.5, j + 0.5)
        col = np.floor((u - view.origin[0] + 0.5) * view.scale).astype(np.int64)
        row = np.floor((v - view.origin[1] + 0.5) * view.scale).astype(np.int64)
        on = (col >= 0) & (row >= 0) & (col < view.dt.shape[1]) & (row < view.dt.shape[0])
        inside = np.zeros(len(u), bool)
        inside[on] = view.dt[row[on], col[on]] == 0
        inside &= (u >= x0 - 0.5) & (u < x1 + 0.5) & (v >= y0 - 0.5) & (v < y1 + 0.5)
        origin, dirs = view.camera.rays(np.stack([u, v], axis=-1), camera_shifts[c])
        axis = _rays_to_segments(origin, dirs, positions[t:t + 1], np.zeros(len(u), np.int64), 0.0)
        qs.append((axis / _BONE_RADII).min(axis=1))
        inside_count += int(inside.sum())
    q = np.concatenate(qs)
    if inside_count == 0:
        return 1.0
    k = float(np.partition(q, inside_count - 1)[inside_count - 1])
    return float(np.clip(k, MIN_BODY_WIDTH, MAX_BODY_WIDTH))


def _segment_distances(wd, ud, ww0, uu0, wu0, radii) -> np.ndarray:
    """Distances from rays to segments, less the segments' radii, from the rays' dot products with the segments'
    start (``wd``, from the ray's origin) and direction (``ud``) and the segments' own products (|w0|^2 ``ww0``,
    |u0|^2 ``uu0``, w0.u0 ``wu0``, broadcast to them): the closest point of the segment at s* in [0, 1].
    Computed in place in ``wd`` and ``ud`` (what ww0 - wd^2 + 2 s* wu + s*^2 uu is, operation by operation)."""
    ww = np.subtract(ww0, np.square(wd))  # components perpendicular to the ray: w = w0 - (w0.d) d, u = u0 - (u0.d) d
    uu = np.subtract(uu0, np.square(ud))
    wu = np.multiply(wd, ud)
    np.subtract(wu0, wu, out=wu)
    s_star = np.maximum(uu, 1e-12, out=wd)
    np.divide(wu, s_star, out=s_star)
    np.negative(s_star, out=s_star)
    np.clip(s_star, 0.0, 1.0, out=s_star)
    term = np.multiply(s_star, 2.0, out=ud)
    term *= wu
    ww += term  # ww + 2 s* wu
    np.square(s_star, out=term)
    term *= uu
    ww += term  # + s*^2 uu
    np.maximum(ww, 0.0, out=ww)
    np.sqrt(ww, out=ww)
    ww -= radii
    return ww


def _state_part(part: slice, doc: str) -> property:
    def read(self) -> np.ndarray:
        return self.x[..., part]

    def write(self, value) -> None:
        self.x[..., part] = value

    return property(read, write, doc=doc)


class FrameStates:
    """Named views of states ``x`` (..., LOCAL), one row per frame or candidate: a part read is a view of ``x``,
    a part written writes ``x``."""

    __slots__ = ("x",)

    def __init__(self, x: np.ndarray):
        self.x = x

    root_position = _state_part(ROOT_POSITION, "(..., 3) metres")
    root_rotation = _state_part(ROOT_ROTATION, "(..., 3) rotation vector, radians")
    swings = _state_part(SWINGS, "(..., 28) two swing angles per segment 1..14, radians")

    @property
    def segment_swings(self) -> np.ndarray:
        """(..., 14, 2) the swings of segments 1..14."""
        return self.swings.reshape(self.x.shape[:-1] + (N_JOINTS - 1, 2))


class Problem:
    """Eq. 4 on one player's sequence: the data terms of a frame for many candidate states at once."""

    def __init__(self, views, prior_swings: np.ndarray, lengths0: np.ndarray, settings: OptimiseSettings,
                 body_width: float = 1.0):
        from .consistency import PosePrior

        self.radii = _BONE_RADII * body_width  # eq. 6's capsules
        self.point_depths = _POINT_RADII * body_width * settings.inner_depth  # eq. 5's depths, metres
        self.views = views
        self.prior = PosePrior(np.asarray(prior_swings, dtype=np.float64).reshape(len(prior_swings), -1))
        self.lengths0 = np.asarray(lengths0, dtype=np.float64)
        self.settings = settings
        self.n_cameras = len(views[0]) if views else 0

    @staticmethod
    def unpack(x: np.ndarray, lengths: np.ndarray) -> AnglePose:
        """The poses of states x (N, LOCAL) on bone lengths (15,) or (N, 15)."""
        states = FrameStates(x)
        n = len(x)
        swing = np.zeros((n, N_JOINTS, 2))
        swing[:, 1:] = states.segment_swings
        return AnglePose(states.root_position, states.root_rotation, swing,
                         np.broadcast_to(lengths, (n, N_JOINTS)).copy())

    @staticmethod
    def pack(pose: AnglePose) -> np.ndarray:
        """The states (N, LOCAL) of poses."""
        n = len(pose)
        states = FrameStates(np.empty((n, LOCAL)))
        states.root_position = pose.root_position
        states.root_rotation = pose.root_rotation
        states.swings = pose.swing[:, 1:].reshape(n, -1)
        return states.x

    def distances(self, t: int, x: np.ndarray, lengths: np.ndarray, shifts: np.ndarray) -> dict:
        """Per candidate the unsummed distances of the data terms at frame t: ``s`` (N, P_s), ``f`` (N, P_f) in box
        sides, and per-point weights (P_s,), (P_f,) that make their weighted sums E_s and E_f.

        ``lengths`` (15,) or (N, 15); ``shifts`` (C, 2) or (N, C, 2).
        """
        pose = self.unpack(x, lengths)
        positions = FIT_SKELETON.forward(pose)
        points = _points_plus(positions)
        targets = points if self.settings.filling_points == "joints+midpoints" else positions
        n = len(x)
        shifts = np.broadcast_to(shifts, (n, self.n_cameras, 2))
        used = [c for c, v in enumerate(self.views[t]) if v is not None]
        s_parts, f_parts, s_w, f_w = [], [], [], []
        for c in used:
            view = self.views[t][c]
            cam = view.camera
            uv = cam.project(points) + shifts[:, c][:, None, :]
            s_parts.append(self.silhouette_distances(view, uv, positions[:, 0]))
            s_w.append(np.full(points.shape[1], 1.0 / (len(used) * points.shape[1])))
            if len(view.cells):
                # the rays of each distinct shift once (the candidates of a Jacobian share candidate 0's but those
                # that move a shift); candidate n's are dirs[ray_of[n]]
                shift = shifts[:, c]
                other = np.flatnonzero((shift != shift[0]).any(axis=1))
                ray_of = np.zeros(n, np.int64)
                ray_of[other] = np.arange(1, len(other) + 1)
                dirs = view.base_dirs[None] + np.einsum("nk,kd->nd", shift[np.r_[0, other]], view.shift_dirs)[:, None]
                dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)  # (K, M, 3)
                if self.settings.filling_points == "bones":
                    metres = _ray_to_bones(cam.centre, dirs, positions, ray_of, self.radii)
                else:
                    rel = targets - cam.centre
                    along = np.einsum("nmk,njk->nmj", dirs[ray_of], rel)
                    dist2 = (rel ** 2).sum(-1)[:, None, :] - along ** 2
                    metres = np.sqrt(np.maximum(dist2.min(axis=2), 0.0))
                f_parts.append(metres * _pixels_per_metre(cam, positions[:, 0])[:, None] / view.size)
                f_w.append(np.full(len(view.cells), 1.0 / (len(used) * len(view.cells))))
        empty = np.zeros((n, 0))
        return {"s": np.concatenate(s_parts, axis=1) if s_parts else empty,
                "f": np.concatenate(f_parts, axis=1) if f_parts else empty,
                "s_w": np.concatenate(s_w) if s_w else np.zeros(0), "f_w": np.concatenate(f_w) if f_w else np.zeros(0)}

    def silhouette_distances(self, view: View, uv: np.ndarray, roots: np.ndarray) -> np.ndarray:
        """Eq. 5's distances (N, P) in box sides of the points of J+ projected at ``uv`` (N, P, 2), the poses'
        roots at ``roots`` (N, 3): outside the silhouette its distance transform; with a depth
        (``inner_depth``), plus what a point lacks of its depth inside (the two meet at the boundary)."""
        if self.settings.inner_depth <= 0:
            return _sample(view.dt, view.origin, uv, view.scale) / view.size
        s, depth = _sample(view.dt, view.origin, uv, view.scale, view.inner_dt())
        s = s + np.maximum(self.point_depths[None] * _pixels_per_metre(view.camera, roots)[:, None] - depth, 0.0)
        return s / view.size

    def frame_terms(self, x: np.ndarray, lengths: np.ndarray, shifts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(E_s (F,), E_f (F,)) of every frame at once, frame t in state ``x[t]`` (F, LOCAL), on ``lengths`` (15,)
        and ``shifts`` (C, 2): the sums of :meth:`distances` (frame t, state ``x[t:t + 1]``) weighted, the same
        numbers. The kinematics and the filling term's rays go for all frames of a camera together."""
        F = len(x)
        positions = FIT_SKELETON.forward(self.unpack(x, lengths))
        points = _points_plus(positions)
        targets = points if self.settings.filling_points == "joints+midpoints" else positions
        shifts = np.asarray(shifts, dtype=np.float64).reshape(self.n_cameras, 2)
        s_parts = [dict() for _ in range(F)]
        f_parts = [dict() for _ in range(F)]
        for c in range(self.n_cameras):
            groups = {}  # the frames that camera c sees, by camera (a sequence's views share one)
            for t in range(F):
                if self.views[t][c] is not None:
                    groups.setdefault(id(self.views[t][c].camera), []).append(t)
            for group in groups.values():
                cam = self.views[group[0]][c].camera
                uv = cam.project(points[group]) + shifts[c]
                for k, t in enumerate(group):
                    s_parts[t][c] = self.silhouette_distances(self.views[t][c], uv[k:k + 1], positions[t:t + 1, 0])
                filled = [t for t in group if len(self.views[t][c].cells)]
                if not filled:
                    continue
                dirs = np.concatenate([self.views[t][c].base_dirs[None]
                                       + np.einsum("nk,kd->nd", shifts[None, c], self.views[t][c].shift_dirs)[:, None]
                                       for t in filled], axis=1)[0]
                dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)  # (cells of every frame, 3)
                counts = [len(self.views[t][c].cells) for t in filled]
                frame_of = np.repeat(np.arange(len(filled)), counts)
                metres = np.empty(len(dirs))
                bounds = np.r_[0, np.cumsum(counts)]
                for b0 in range(0, len(filled), _FRAME_BLOCK):  # blocks of frames whose arrays stay in the cache
                    b1 = min(len(filled), b0 + _FRAME_BLOCK)
                    rays, frames = slice(bounds[b0], bounds[b1]), filled[b0:b1]
                    if self.settings.filling_points == "bones":
                        metres[rays] = _cell_rays_to_bones(cam.centre, dirs[rays], positions[frames], frame_of[rays] - b0,
                                                           self.radii)
                    else:
                        rel = targets[frames][frame_of[rays] - b0] - cam.centre  # (cells, J, 3)
                        along = np.einsum("mk,mjk->mj", dirs[rays], rel)
                        dist2 = (rel ** 2).sum(-1) - along ** 2
                        metres[rays] = np.sqrt(np.maximum(dist2.min(axis=1), 0.0))
                start = 0
                for t, n in zip(filled, counts):
                    view = self.views[t][c]
                    f_parts[t][c] = (metres[None, start:start + n]
                                     * _pixels_per_metre(cam, positions[t:t + 1, 0])[:, None] / view.size)
                    start += n
        e_s, e_f = np.zeros(F), np.zeros(F)
        for t in range(F):
            used = [c for c, v in enumerate(self.views[t]) if v is not None]
            if not used:
                continue
            s = np.concatenate([s_parts[t][c] for c in used], axis=1)
            e_s[t] = float(s[0] @ np.concatenate([np.full(points.shape[1], 1.0 / (len(used) * points.shape[1]))
                                                 for _c in used]))
            cells = [c for c in used if c in f_parts[t]]
            if cells:
                f = np.concatenate([f_parts[t][c] for c in cells], axis=1)
                e_f[t] = float(f[0] @ np.concatenate([np.full(len(self.views[t][c].cells),
                                                              1.0 / (len(used) * len(self.views[t][c].cells)))
                                                      for c in cells]))
        return e_s, e_f

    def prior_distance(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """E_DB (N,) and the nearest database swings (N, 28)."""
        d, i = self.prior.nearest(FrameStates(x).swings)
        return d, self.prior.swings[i]


def _rotation_angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) angle of the rotation between rotation vectors a and b (N, 3)."""
    return (Rotation.from_rotvec(a).inv() * Rotation.from_rotvec(b)).magnitude()


def time_scale(fps: float) -> float:
    """Per-frame changes to rates per REFERENCE_FRAME_S: 1 at 25 fps, 2.4 at 60 fps."""
    return float(fps) * REFERENCE_FRAME_S


def temporal_terms(xa: np.ndarray, xb: np.ndarray, xc: np.ndarray | None = None,
                   scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """E_rot's sum of squared angle changes (N,) and the root's move (N,) between consecutive frames a, b; with a
    third frame c, of the change of change (a, b, c). ``scale`` (:func:`time_scale`) turns a change per frame into
    a rate per reference frame time (a change of change takes it squared)."""
    states = (xa, xb) if xc is None else (xa, xb, xc)
    swings, turn, move = temporal_differences(states)
    rate = rate_factor(scale, len(states))
    return rate ** 2 * ((swings ** 2).sum(axis=1) + turn ** 2) / (2.0 * N_JOINTS), rate * np.linalg.norm(move, axis=1)


def rate_factor(scale: float, n_states: int) -> float:
    """What turns the differences of :func:`temporal_differences` into rates per REFERENCE_FRAME_S: ``scale``
    (:func:`time_scale`) for a change from frame to frame (two states), its square for a change of change (three)."""
    return scale ** (n_states - 1)


def temporal_differences(states, turn: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """The change from frame to frame of two consecutive states (N, LOCAL), or the change of that change of three,
    per frame (unscaled): of the swings (N, 28), of the root's orientation as an angle (N,; None without ``turn``)
    and of the root's position (N, 3)."""
    if len(states) == 2:
        a, b = (FrameStates(x) for x in states)
        return (b.swings - a.swings, _rotation_angles(a.root_rotation, b.root_rotation) if turn else None,
                b.root_position - a.root_position)
    a, b, c = (FrameStates(x) for x in states)
    return (a.swings - 2.0 * b.swings + c.swings,
            _rotation_change(a.root_rotation, b.root_rotation, c.root_rotation) if turn else None,
            a.root_position - 2.0 * b.root_position + c.root_position)


def _rotation_change(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(N,) angle between the turn from a to b and the turn from b to c (rotation vectors (N, 3))."""
    ra, rb, rc = Rotation.from_rotvec(a), Rotation.from_rotvec(b), Rotation.from_rotvec(c)
    return ((ra.inv() * rb).inv() * (rb.inv() * rc)).magnitude()


def _shift_basis(problem: "Problem", states: np.ndarray, step_m: float = 1e-3) -> np.ndarray:
    """(2C, K) an orthonormal basis of the camera-shift changes that no 3D translation of the player explains.

    Moving the player by d and every camera's shift by minus the image motion of d changes no silhouette term:
    a gauge freedom that would let the player drift in the world (the initial stage removes it the same way).
    The shifts move only in the complement of the translations' image motion at the player's median position
    (differentiated numerically with steps of ``step_m``).
    """
    n_cameras = problem.n_cameras
    seen = [c for c in range(n_cameras) if any(row[c] is not None for row in problem.views)]
    if len(seen) < 2:
        return np.zeros((2 * n_cameras, 0))
    centre = np.median(FrameStates(states).root_position, axis=0)
    image_motion = np.zeros((2 * n_cameras, 3))  # pixels per metre of translation
    for c in seen:
        cam = next(row[c].camera for row in problem.views if row[c] is not None)
        base = cam.project(centre)
        image_motion[2 * c:2 * c + 2] = np.stack([(cam.project(centre + step_m * np.eye(3)[k]) - base) / step_m
                                                  for k in range(3)], axis=1)
    used = np.concatenate([[2 * c, 2 * c + 1] for c in seen])
    u, _sv, _vt = np.linalg.svd(image_motion[used], full_matrices=True)
    complement = u[:, 3:]  # orthogonal to the columns of image_motion
    basis = np.zeros((2 * n_cameras, complement.shape[1]))
    basis[used] = complement
    return basis


def _lengths_from_groups(base: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``base`` lengths (..., 15) with each length group's segments set to the group's value (..., groups)."""
    out = np.array(base, dtype=np.float64, copy=True)
    for g, joints in enumerate(_LENGTH_GROUPS):
        out[..., joints] = values[..., g, None]
    return out


def _length_group_values(lengths: np.ndarray) -> np.ndarray:
    """(groups,) the length of each length group (its segments share it)."""
    return np.array([lengths[joints[0]] for joints in _LENGTH_GROUPS])


def robust_lengths(positions: np.ndarray, errors: np.ndarray | None = None) -> np.ndarray:
    """(15,) bone lengths of a sequence of poses: the median over the frames where the cameras agree best (the
    better half by triangulation error E_t, when given), left and right taken together. The paper averages the
    triangulated lengths; the median ignores the frames where the cameras disagree."""
    per_frame = FIT_SKELETON.segment_lengths(positions)
    if errors is not None and len(errors) >= 4 and np.all(np.isfinite(errors)):
        per_frame = per_frame[errors <= np.median(errors)]
    return _group_medians(per_frame)


def _group_medians(rows: np.ndarray) -> np.ndarray:
    """(15,) per length group the median of rows (N, 15) of bone lengths over its segments (left and right
    together)."""
    out = np.zeros(N_JOINTS)
    for joints in _LENGTH_GROUPS:
        out[joints] = np.median(rows[:, joints])
    return out


LENGTH_STARTS = ("median", "scaled", "blend", "hypotheses", "mean")


def start_lengths(positions: np.ndarray, errors: np.ndarray | None = None, hypotheses: np.ndarray | None = None,
                  how: str = "median") -> np.ndarray:
    """(15,) eq. 4's starting bone lengths (``OptimiseSettings.length_start``). ``hypotheses`` (..., 15): the
    lengths the cameras' hypotheses imply one by one (:func:`.initial.hypothesis_lengths`; NaN rows: none), whose
    median per length group is "hypotheses"; without any, the rules that use them fall back to "median".
    Triangulated lengths come short where the cameras' hypotheses are different poses (the average of two poses
    has short bones), hypotheses' carry their database clips' proportions rather than the player's: "scaled" keeps
    the triangulated proportions at the hypotheses' overall size, "blend" takes the geometric mean of the two."""
    if how not in LENGTH_STARTS:
        raise ValueError(f"length_start must be one of {', '.join(LENGTH_STARTS)}, not {how!r}")
    if how == "mean":
        return FIT_SKELETON.segment_lengths(positions).mean(axis=0)
    triangulated = robust_lengths(positions, errors)
    rows = None if hypotheses is None else np.asarray(hypotheses, np.float64).reshape(-1, N_JOINTS)
    rows = None if rows is None else rows[np.isfinite(rows).all(axis=1)]
    if how == "median" or rows is None or not len(rows):
        return triangulated
    implied = _group_medians(rows)
    if how == "scaled":
        return triangulated * (implied[1:].sum() / max(triangulated[1:].sum(), 1e-9))
    return implied if how == "hypotheses" else np.sqrt(triangulated * implied)


# In a frame's Jacobian of the silhouette terms: the frame's own variables, then the shared ones.
_OWN = slice(0, LOCAL)
_SHARED = slice(LOCAL, None)


@dataclass(frozen=True)
class _StepLayout:
    """Where the variables of a Levenberg-Marquardt step sit: every frame's LOCAL, then the shared ones (one length
    per length group, then one coefficient per vector of the shift basis). In the normal equations the shared
    variables are the block after the frames'."""

    frames: int
    length_groups: int  # 0 when the lengths are held
    shift_modes: int  # 0 when the shifts are held

    @property
    def n_shared(self) -> int:
        return self.length_groups + self.shift_modes

    @property
    def size(self) -> int:
        return self.frames * LOCAL + self.n_shared

    @property
    def shared_block(self) -> int:
        """The block row and column of the shared variables in the normal equations."""
        return self.frames

    def frame(self, t: int) -> slice:
        return slice(t * LOCAL, (t + 1) * LOCAL)

    @property
    def all_frames(self) -> slice:
        return slice(0, self.frames * LOCAL)

    @property
    def shared(self) -> slice:
        return slice(self.frames * LOCAL, self.size)

    @property
    def lengths(self) -> slice:
        """The length groups among the shared variables."""
        return slice(0, self.length_groups)

    @property
    def shifts(self) -> slice:
        """The shift modes among the shared variables."""
        return slice(self.length_groups, self.n_shared)


class _NormalEquations:
    """J^T J (in blocks: frame and frame, frame and shared, shared and shared) and the gradient J^T r of a step."""

    def __init__(self, layout: _StepLayout):
        self.layout = layout
        self.blocks: dict = {}  # (block row, block col) -> dense block
        self.gradient = np.zeros(layout.size)

    def add(self, i: int, j: int, block) -> None:
        self.blocks[i, j] = self.blocks.get((i, j), 0.0) + block

    def solve(self, damping: float) -> np.ndarray:
        return _solve_banded_bordered(self.blocks, self.gradient, self.layout.frames, self.layout.n_shared, damping)


def _repeated(a: np.ndarray, n: int) -> np.ndarray:
    return np.repeat(a[None], n, axis=0)


@dataclass(frozen=True)
class _Step:
    """A Levenberg-Marquardt step."""

    states: np.ndarray  # (F, LOCAL)
    length_groups: np.ndarray  # (groups,), empty when the lengths are held
    shifts: np.ndarray  # (C, 2)


def _numerical_jacobian(residuals, states: list, k: int, r0: np.ndarray) -> np.ndarray:
    """(N, LOCAL, R) the forward-difference derivatives of ``residuals(states)`` (N, R), at r0, in the variables of
    ``states[k]``."""
    columns = []
    for v in range(LOCAL):
        moved = list(states)
        moved[k] = states[k] + JACOBIAN_STEP * np.eye(LOCAL)[v]
        columns.append((residuals(moved) - r0) / JACOBIAN_STEP)
    return np.stack(columns, axis=1)


class _Sequence:
    """The state of the optimisation and the energy of eq. 4 summed over the sequence."""

    def __init__(self, problem: Problem, frames: np.ndarray, states: np.ndarray, lengths: np.ndarray,
                 shifts: np.ndarray, fps: float = 25.0):
        from ..results.joints import frame_runs

        self.problem = problem
        self.time_scale = time_scale(fps)
        self.n_frames = len(states)
        self.states = states  # (F, LOCAL)
        self.lengths = lengths  # (15,)
        self.shifts = shifts  # (C, 2)
        self.shift_basis = _shift_basis(problem, states)  # (2C, K): the shift changes a 3D translation cannot make
        run_of = np.zeros(self.n_frames, np.int64)
        for k, run in enumerate(frame_runs(frames)):
            run_of[run] = k
        pairs = np.flatnonzero(run_of[1:] == run_of[:-1])  # pair k links frames k and k + 1
        if problem.settings.temporal == "acceleration":
            triples = pairs[np.isin(pairs + 1, pairs)]
            self.tuples = np.stack([triples, triples + 1, triples + 2], axis=1)
        else:
            self.tuples = np.stack([pairs, pairs + 1], axis=1)
        # every tuple appears in the energy of each of its frames (eq. 7 and 8 are per frame)
        self.tuple_weight = float(self.tuples.shape[1]) if len(self.tuples) else 0.0

    def energy(self, states=None, lengths=None, shifts=None, per_term: bool = False):
        """The sequence's energy (the sum over frames of eq. 4; a temporal pair appears in both its frames)."""
        problem, s = self.problem, self.problem.settings
        states = self.states if states is None else states
        lengths = self.lengths if lengths is None else lengths
        shifts = self.shifts if shifts is None else shifts
        acc = {"E_s": 0.0, "E_f": 0.0, "E_DB": 0.0, "E_rot": 0.0, "E_p": 0.0}
        e_s, e_f = problem.frame_terms(states, lengths, shifts)
        for t in range(self.n_frames):  # summed frame by frame, in order
            acc["E_s"] += float(e_s[t])
            acc["E_f"] += float(e_f[t])
        acc["E_DB"] = float(problem.prior_distance(states)[0].sum())
        if len(self.tuples):
            rot, move = temporal_terms(*(states[frames] for frames in self.tuples.T), scale=self.time_scale)
            acc["E_rot"] = self.tuple_weight * float(rot.sum())
            acc["E_p"] = self.tuple_weight * float(move.sum())
        acc["E_l"] = self.n_frames * float(((lengths - problem.lengths0)[1:] ** 2).mean())
        total = (s.w_s * acc["E_s"] + s.w_f * acc["E_f"] + s.w_db * acc["E_DB"] + s.w_rot * acc["E_rot"]
                 + s.w_p * acc["E_p"] + s.w_l * acc["E_l"])
        if per_term:
            return total, {k: round(v / max(self.n_frames, 1), 6) for k, v in acc.items()}
        return total

    def step(self, damping: float) -> _Step:
        """The Levenberg-Marquardt step at the current state."""
        return self.solve(self.normal_equations(), damping)

    def normal_equations(self) -> _NormalEquations:
        """Eq. 4 around the current state as a least-squares problem: the distance terms reweighted (IRLS), the
        Jacobians numerical."""
        s = self.problem.settings
        normal = _NormalEquations(_StepLayout(self.n_frames, len(_LENGTH_GROUPS) if s.lengths else 0,
                                              self.shift_basis.shape[1] if s.shifts else 0))
        for t in range(self.n_frames):
            self._add_silhouette_terms(normal, t)
        self._add_prior_term(normal)
        self._add_temporal_terms(normal)
        self._add_length_term(normal)
        return normal

    def solve(self, normal: _NormalEquations, damping: float) -> _Step:
        """The step of the normal equations damped by ``damping``."""
        layout = normal.layout
        delta = normal.solve(damping)
        shared = delta[layout.shared]
        if layout.shift_modes:
            shifts = (self.shift_basis @ shared[layout.shifts]).reshape(self.problem.n_cameras, 2)
        else:
            shifts = np.zeros((self.problem.n_cameras, 2))
        return _Step(delta[layout.all_frames].reshape(self.n_frames, LOCAL), shared[layout.lengths], shifts)

    def _jacobian_candidates(self, t: int, layout: _StepLayout):
        """Frame t's state and after it one candidate per variable of the frame's Jacobian, that variable moved by
        its step: the frame's own, the length groups, the shift modes. (states, lengths, shifts) of the candidates
        and the steps."""
        state, held = self.states[t], _repeated
        n_lengths, n_shifts = layout.length_groups, layout.shift_modes
        groups = _length_group_values(self.lengths)
        states = np.concatenate([held(state, 1), state + JACOBIAN_STEP * np.eye(LOCAL), held(state, layout.n_shared)])
        lengths = np.concatenate([held(self.lengths, 1 + LOCAL),
                                  _lengths_from_groups(held(self.lengths, n_lengths),
                                                       groups + JACOBIAN_STEP * np.eye(n_lengths, len(groups))),
                                  held(self.lengths, n_shifts)])
        modes = self.shift_basis[:, :n_shifts].T.reshape(n_shifts, self.problem.n_cameras, 2)
        shifts = np.concatenate([held(self.shifts, 1 + LOCAL + n_lengths), self.shifts + SHIFT_JACOBIAN_STEP_PX * modes])
        steps = np.r_[np.full(LOCAL + n_lengths, JACOBIAN_STEP), np.full(n_shifts, SHIFT_JACOBIAN_STEP_PX)]
        return states, lengths, shifts, steps

    def _add_silhouette_terms(self, normal: _NormalEquations, t: int) -> None:
        """E_s and E_f of frame t in its own variables and the shared ones."""
        s, layout = self.problem.settings, normal.layout
        states, lengths, shifts, steps = self._jacobian_candidates(t, layout)
        d = self.problem.distances(t, states, lengths, shifts)
        rows = []
        for key, weight in (("s", s.w_s), ("f", s.w_f)):
            e = d[key]
            if e.shape[1] == 0:
                continue
            # IRLS: w * sum(e) ~ sum(w / max(e0, floor) * e^2) around the current e0
            rows.append(e * np.sqrt(weight * d[key + "_w"] / np.maximum(e[0], s.irls_floor)))
        if not rows:
            return
        residuals = np.concatenate(rows, axis=1)  # (1 + variables, R): at the state, then per candidate
        jacobian = (residuals[1:] - residuals[0]) / steps[:, None]  # (variables, R)
        jj, jr = jacobian @ jacobian.T, jacobian @ residuals[0]
        normal.add(t, t, jj[_OWN, _OWN])
        normal.gradient[layout.frame(t)] += jr[_OWN]
        if layout.n_shared:
            shared = layout.shared_block
            normal.add(t, shared, jj[_OWN, _SHARED])
            normal.add(shared, t, jj[_SHARED, _OWN])
            normal.add(shared, shared, jj[_SHARED, _SHARED])
            normal.gradient[layout.shared] += jr[_SHARED]

    def _add_prior_term(self, normal: _NormalEquations) -> None:
        """E_DB, reweighted: w * d ~ w / max(d0, floor) * |swings - nearest|^2 (the nearest database pose held)."""
        distance, nearest = self.problem.prior_distance(self.states)
        weight = self.problem.settings.w_db / np.maximum(distance, PRIOR_IRLS_FLOOR)
        swings = FrameStates(self.states).swings
        for t in range(self.n_frames):
            block = np.zeros((LOCAL, LOCAL))
            block[SWINGS, SWINGS] = np.eye(swings.shape[1]) * weight[t]
            normal.add(t, t, block)
            FrameStates(normal.gradient[normal.layout.frame(t)]).swings += weight[t] * (swings[t] - nearest[t])

    def _temporal_residuals(self, states: list):
        """The E_rot and E_p residuals (N, R) of every tuple as a function of the tuples' states (one (N, LOCAL) array
        per position in a tuple). Their squares sum to the tuple's weighted E_rot and to its E_p reweighted around
        ``states``, both counted once per frame of the tuple."""
        s, count = self.problem.settings, self.tuple_weight
        rate = rate_factor(self.time_scale, len(states))
        _rot, move = temporal_terms(*states, scale=self.time_scale)
        rotation_scale = rate * np.sqrt(count * s.w_rot / (2.0 * N_JOINTS))
        # IRLS on E_p. ``move`` is a rate already, so with ``rate`` beside it this models E_p / rate away from 25
        # fps (E_p itself without it); kept so that the fits at other frame rates stay as they were
        move_scale = np.sqrt(count * s.w_p * rate / np.maximum(move, MOVE_IRLS_FLOOR_M))[:, None]

        rotations = [FrameStates(x).root_rotation for x in states]
        turns = []  # the turn at ``states``: the Jacobian moves the root's orientation in 3 of its 34 variables

        def residuals(tuple_states):
            same = all(np.array_equal(FrameStates(x).root_rotation, r) for x, r in zip(tuple_states, rotations))
            swings, turn, root_move = temporal_differences(tuple_states, turn=not (same and turns))
            if same and turns:
                turn = turns[0]
            elif same:
                turns.append(turn)
            return np.concatenate([rotation_scale * swings, rotation_scale * turn[:, None], move_scale * root_move],
                                  axis=1)

        return residuals

    def _add_temporal_terms(self, normal: _NormalEquations) -> None:
        """E_rot and E_p of every tuple, in the own variables of each of the tuple's frames."""
        if not len(self.tuples):
            return
        members = list(self.tuples.T)  # per position in the tuple, the frame of every tuple
        states = [self.states[frames] for frames in members]
        residuals = self._temporal_residuals(states)
        r0 = residuals(states)
        jacobians = [_numerical_jacobian(residuals, states, k, r0) for k in range(len(states))]  # (N, LOCAL, R) each
        for n in range(len(r0)):
            for ka, frames_a in enumerate(members):
                ta = frames_a[n]
                normal.gradient[normal.layout.frame(ta)] += jacobians[ka][n] @ r0[n]
                for kb, frames_b in enumerate(members):
                    normal.add(ta, frames_b[n], jacobians[ka][n] @ jacobians[kb][n].T)

    def _add_length_term(self, normal: _NormalEquations) -> None:
        """E_l on the length groups: F * w_l * mean over the 14 segments of (l - l0)^2."""
        layout = normal.layout
        if not layout.length_groups:
            return
        counts = np.array([len(joints) for joints in _LENGTH_GROUPS], dtype=np.float64)
        weight = self.n_frames * self.problem.settings.w_l * counts / (N_JOINTS - 1)
        block = np.zeros((layout.n_shared, layout.n_shared))
        block[layout.lengths, layout.lengths] = np.diag(weight)
        normal.add(layout.shared_block, layout.shared_block, block)
        change = _length_group_values(self.lengths) - _length_group_values(self.problem.lengths0)
        normal.gradient[layout.shared][layout.lengths] += weight * change

    def apply(self, step: _Step):
        """(states, lengths, shifts) after ``step``."""
        lengths = self.lengths
        if len(step.length_groups):
            values = _length_group_values(self.lengths) + step.length_groups
            lengths = _lengths_from_groups(self.lengths, np.maximum(values, MIN_BONE_LENGTH_M))
        return self.states + step.states, lengths, self.shifts + step.shifts


def _solve_banded_bordered(blocks: dict, g: np.ndarray, F: int, G: int, damping: float) -> np.ndarray:
    """Solve (A + damping diag(A)) d = -g for the Levenberg-Marquardt step.

    A's frame blocks couple frames at most two apart (the temporal tuples), so its frame part is banded; the
    shared variables (lengths, shifts) border it. Banded Cholesky on the frame part and a Schur complement for
    the border: linear in the number of frames.
    """
    from scipy.linalg import cho_factor, cho_solve, solveh_banded

    n = F * LOCAL
    reach = max([abs(i - j) for (i, j) in blocks if i < F and j < F] + [0])
    u = (reach + 1) * LOCAL - 1  # upper bandwidth
    ab = np.zeros((u + 1, n))
    E = np.zeros((n, G))
    D = np.zeros((G, G))
    r, c = np.meshgrid(np.arange(LOCAL), np.arange(LOCAL), indexing="ij")  # a block's rows and columns
    upper = r <= c
    for (i, j), block in blocks.items():
        block = np.asarray(block)
        if i < F and j < F:
            if j < i:
                continue  # the upper half holds it
            keep = upper if i == j else slice(None)
            ab[u + (i - j) * LOCAL + r[keep] - c[keep], j * LOCAL + c[keep]] += block[keep]
        elif i < F:
            E[i * LOCAL:(i + 1) * LOCAL] += block
        elif j == F and i == F:
            D += block
    # the damping scales the diagonal, floored so that it also holds a variable no term reaches; the ridge keeps
    # the matrix positive definite
    diagonal_floor, ridge = 1e-6, 1e-9
    diag = ab[u].copy()
    ab[u] += damping * np.maximum(diag, diagonal_floor) + ridge
    D = D + np.diag(damping * np.maximum(np.diag(D), diagonal_floor) + ridge)
    gl, gg = g[:n], g[n:]
    if G == 0:
        return -solveh_banded(ab, gl)
    X = solveh_banded(ab, np.concatenate([gl[:, None], E], axis=1))
    y, BE = X[:, 0], X[:, 1:]
    S = D - E.T @ BE
    dg = cho_solve(cho_factor(S), -(gg - E.T @ y))
    dl = -y - BE @ dg
    return np.concatenate([dl, dg])


def _camera_shifts(views, shifts: np.ndarray, n_frames: int, n_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """Which camera sees the player in which frame (F, C), and one shift per camera (C, 2): the median of the
    per-frame ``shifts`` (F, C, 2) where it sees the player, zero where it never does."""
    seen = np.array([[v is not None for v in row] for row in views]).reshape(n_frames, n_cameras)
    shifts = np.nan_to_num(np.asarray(shifts, dtype=np.float64)).reshape(n_frames, n_cameras, 2)
    camera_shifts = np.zeros((n_cameras, 2))
    for c in range(n_cameras):
        if seen[:, c].any():
            camera_shifts[c] = np.median(shifts[seen[:, c], c], axis=0)
    return seen, camera_shifts


def optimise(frames: np.ndarray, positions: np.ndarray, shifts: np.ndarray, views, prior_swings: np.ndarray,
             settings: OptimiseSettings | None = None, lengths: np.ndarray | None = None,
             errors: np.ndarray | None = None, fps: float = 25.0, on_iteration=None,
             hypothesis_lengths: np.ndarray | None = None) -> OptimiseResult:
    """Minimise eq. 4 over one player's sequence (frames in runs; neighbours only within a run).

    ``shifts`` (F, C, 2) are the earlier stages' per-frame camera shifts; the optimisation keeps one per camera,
    started from their median. ``lengths`` are the sequence's bone lengths when known (re-optimising a segment of
    a fitted sequence); by default :func:`start_lengths` as ``settings.length_start`` says, from the per-frame
    lengths (over the frames whose triangulation ``errors`` are lowest) and the ``hypothesis_lengths`` (F, C, 15)
    of the initial stage's hypotheses. ``fps`` is the capture's frame rate: the temporal terms are
    rates in time. ``on_iteration(i)`` is called after iteration i (progress).
    """
    settings = settings or OptimiseSettings()
    if settings.filling_points not in ("bones", "joints+midpoints", "joints"):
        raise ValueError(f"filling_points must be bones, joints+midpoints or joints, not {settings.filling_points!r}")
    if settings.temporal not in ("acceleration", "velocity"):
        raise ValueError(f"temporal must be acceleration or velocity, not {settings.temporal!r}")
    started = time.perf_counter()
    F = len(frames)
    if lengths is not None:
        lengths0 = np.asarray(lengths, dtype=np.float64)
    else:
        lengths0 = start_lengths(positions, errors, hypothesis_lengths, settings.length_start)
    angles = FIT_SKELETON.inverse(positions).with_lengths(lengths0)
    n_cameras = len(views[0]) if views else 0
    seen, camera_shifts = _camera_shifts(views, shifts, F, n_cameras)
    width = _body_width(settings, views, positions, camera_shifts)
    problem = Problem(views, prior_swings, lengths0, settings, width)
    seq = _Sequence(problem, np.asarray(frames), problem.pack(angles), lengths0.copy(), camera_shifts, fps)
    energy_before, terms_before = seq.energy(per_term=True)
    energy = energy_before
    damping = settings.damping
    done = 0
    history = [energy / max(F, 1)]
    for _ in range(settings.iterations):
        normal = seq.normal_equations()  # the state only changes when a step is kept: one linearisation per iteration
        for _attempt in range(STEP_ATTEMPTS):
            states, lengths_new, shifts_new = seq.apply(seq.solve(normal, damping))
            trial = seq.energy(states, lengths_new, shifts_new)
            if trial < energy:
                seq.states, seq.lengths, seq.shifts, energy = states, lengths_new, shifts_new, trial
                damping = max(damping / DAMPING_DOWN, MIN_DAMPING)
                break
            damping *= DAMPING_UP
        else:
            break  # no step lowers the energy: a minimum
        done += 1
        history.append(energy / max(F, 1))
        if on_iteration:
            on_iteration(done)
        if history[-2] - history[-1] < settings.stop_gain * history[-2]:
            break  # converged: the next iterations would move the fit by next to nothing
    energy_after, terms_after = seq.energy(per_term=True)
    pose = problem.unpack(seq.states, seq.lengths)
    final = FIT_SKELETON.forward(pose)
    e_s = problem.frame_terms(seq.states, seq.lengths, seq.shifts)[0]
    out_shifts = np.where(seen[..., None], seq.shifts[None], 0.0)
    return OptimiseResult(np.asarray(frames), final, FIT_SKELETON.inverse(final), seq.lengths, out_shifts,
                          energy_before / max(F, 1), energy_after / max(F, 1), time.perf_counter() - started,
                          terms_before, terms_after, e_s, done, width, history)


def _body_width(settings: OptimiseSettings, views, positions: np.ndarray, camera_shifts: np.ndarray) -> float:
    if settings.body_width > 0:
        return float(settings.body_width)
    return measure_body_width(views, positions, camera_shifts) if settings.filling_points == "bones" else 1.0


def sequence_energy(frames, positions, shifts, views, prior_swings, settings: OptimiseSettings | None = None,
                    lengths: np.ndarray | None = None, fps: float = 25.0,
                    body_width: float | None = None) -> tuple[float, dict]:
    """Eq. 4 per frame (and its terms) of given poses, e.g. of the truth beside a fit's: says whether the energy or
    the search is at fault when a fit is far from the truth. ``body_width``: the capsules' factor (a fit's
    OptimiseResult.body_width, so that the truth is measured on the fit's energy); by default as ``optimise``
    would choose it for these poses."""
    settings = settings or OptimiseSettings()
    F = len(frames)
    lengths = robust_lengths(positions) if lengths is None else lengths
    _seen, camera_shifts = _camera_shifts(views, shifts, F, len(views[0]) if views else 0)
    width = _body_width(settings, views, positions, camera_shifts) if body_width is None else body_width
    problem = Problem(views, prior_swings, lengths, settings, width)
    seq = _Sequence(problem, np.asarray(frames), problem.pack(FIT_SKELETON.inverse(positions).with_lengths(lengths)),
                    np.asarray(lengths, dtype=np.float64), camera_shifts, fps)
    total, terms = seq.energy(per_term=True)
    return total / max(F, 1), terms
