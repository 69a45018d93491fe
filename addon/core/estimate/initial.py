"""Initial pose estimation (paper, section IV-B): silhouette matching per camera, then lifting to 3D.

For every player, camera and frame the silhouette is cut from the label mask
and fitted to the database grid; eq. 1 ranks database entries over a window
of frames (:mod:`.matching`). The best ``k`` hypotheses per camera are mapped
from grid to image coordinates through the query's bounding box, and every
combination across cameras is triangulated (least-squares closest point to
the joints' rays) with a 2D shift per camera (Germann et al. 2010) that
absorbs calibration error. The combination with the lowest triangulation
error wins.

Triangulation error E_t: the mean reprojection distance of the 15 joints in
all cameras, in pixels, divided by the player's silhouette height in pixels
(mean over cameras), after the camera shifts. The shifts carry no component
that a 3D translation of the player could explain (that part is a gauge
freedom): they are projected onto the complement of the translation's image
motion.

A camera where the player is absent or fully occluded is left out of that
frame; a frame seen by fewer than two cameras is not fitted.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..capture.camera import Camera
from ..capture.format import Capture, player_silhouette
from ..database.format import PoseDatabase
from .matching import DEFAULT_WINDOW, Matcher, Query, frame_ratio, top_hypotheses
from ..database.silhouette import GRID_H, GRID_W, GridFit, bounding_box, fit_to_grid
from ..skeleton import FIT_JOINTS, FIT_SKELETON, AnglePose

MIN_PIXELS = 20  # fewer visible pixels than this: the player counts as absent in that camera
MAX_SHIFT_PX = 25.0
_PELVIS = FIT_JOINTS.index("pelvis")


@dataclass
class Observations:
    """One player in one camera over the frames: grid silhouettes, occlusion, fits."""

    camera: Camera
    frames: np.ndarray
    query: Query
    fits: list  # GridFit or None per frame
    heights: np.ndarray  # (T,) silhouette bounding-box height in pixels (0 where absent)
    # per frame the optimisation's SilhouetteCrop (None where absent or past CROP_BUDGET_BYTES); None: not kept
    crops: list | None = None


@dataclass
class InitialSettings:
    window: int = DEFAULT_WINDOW  # n of eq. 1; 1 is the single-frame match of Germann et al. 2010
    hypotheses: int = 2  # k per camera
    shift_iterations: int = 4
    max_shift_px: float = MAX_SHIFT_PX
    flips: bool = True  # try every camera's hypotheses relabelled left for right before lifting (Fig. 4)
    labellings: str = "all"  # which relabellings (LABELLING_SETS); "all" measured best on the development set
    prior_weight: float = 0.5  # the database prior's weight in each frame's choice (0: the lowest E_t alone)
    candidates: int = 8  # best combinations kept per frame for the consistency stage


@dataclass
class InitialResult:
    player: str
    frames: np.ndarray  # (F,) fitted frames
    positions: np.ndarray  # (F, 15, 3)
    angles: AnglePose
    error: np.ndarray  # (F,) E_t
    cameras: list[str]
    entries: np.ndarray  # (F, C) chosen database entry per camera (-1: camera not used)
    shifts: np.ndarray  # (F, C, 2) camera shifts in pixels
    joints2d: np.ndarray  # (F, C, 15, 2) the chosen hypotheses' joints in image pixels (NaN: not used)
    timings: dict = field(default_factory=dict)
    flips: np.ndarray | None = None  # (F, C, 3) the chosen 2D labelling per camera (torso, arms, legs swapped)
    candidates: np.ndarray | None = None  # (F, M, 15, 3) the best combinations, best first (NaN: fewer)
    candidate_error: np.ndarray | None = None  # (F, M) their E_t (+inf: none)
    candidate_shifts: np.ndarray | None = None  # (F, M, C, 2)
    candidate_entries: np.ndarray | None = None  # (F, M, C) database entry per camera (-1: camera not used)
    # (F, M * 8) E_DB of every candidate under every 3D labelling (consistency.candidate_prior_distances), which the
    # initial stage's choice computes and the consistency stage's needs again; None: not kept
    candidate_prior: np.ndarray | None = None
    # (F, C, 15) the bone lengths each camera's chosen hypothesis implies on its own (hypothesis_lengths; NaN: camera
    # not used); None: not known (a result read back), and eq. 4's start then takes the triangulated lengths alone
    hypothesis_lengths: np.ndarray | None = None

    def extra(self) -> dict:
        """The per-camera details written beside the joints in result.json."""
        cams = {}
        for c, name in enumerate(self.cameras):
            cams[name] = {"entries": self.entries[:, c].tolist(),
                          "shifts": np.round(self.shifts[:, c], 3).tolist(),
                          "joints2d": np.round(np.nan_to_num(self.joints2d[:, c], nan=-1.0), 2).tolist()}
            if self.hypothesis_lengths is not None:  # so that a resumed run's eq. 4 starts where this one's did
                cams[name]["hypothesis_lengths"] = np.round(np.nan_to_num(self.hypothesis_lengths[:, c], nan=-1.0),
                                                            5).tolist()
        out = {"E_t": np.round(self.error, 5).tolist(), "cameras": cams,
               "E_t_definition": "mean joint reprojection error (px) / silhouette height (px), after camera shifts"}
        if self.candidates is not None:  # what the consistency stage chooses among, kept for --resume
            finite = np.isfinite(self.candidate_error)
            out["candidates"] = {
                "positions": np.round(np.nan_to_num(self.candidates, nan=0.0), 4).tolist(),
                "E_t": np.round(np.where(finite, self.candidate_error, -1.0), 6).tolist(),
                "shifts": np.round(self.candidate_shifts, 3).tolist(),
                "note": "per frame the best combinations of the cameras' hypotheses, best first; E_t -1: none"}
        return out


# A capture camera closer to the player than this share of the database's view distance sees the body in a
# perspective of its own (from 3 m and 2 m high the pelvis sits at 0.44 of the silhouette's height, from 50 m at
# 0.40): the database's 2D joints are then corrected for it before lifting. Broadcast cameras are left as they are.
PERSPECTIVE_RATIO = 0.5
_HEAD_TOP_M, _SOLE_M = 0.12, 0.07  # the body's extent beyond the head and ankle joints, for its bounding box


def _view_projection(points: np.ndarray, target: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray,
                     distance: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (..., P, 2) of points (..., P, 3) seen from ``distance`` metres away in the
    direction (azimuth, elevation) (degrees; (...) each) from ``target`` (..., 3), looking at it (the database's
    view cameras, at any distance)."""
    a, e = np.radians(azimuth), np.radians(elevation)
    back = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)  # target -> camera
    forward = -back
    right = np.cross(forward, np.array([0.0, 0.0, 1.0]))
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(forward, right)
    q = points - (target + distance[..., None] * back)[..., None, :]
    depth = np.maximum(np.einsum("...pk,...k->...p", q, forward), 1e-6)
    return np.stack([np.einsum("...pk,...k->...p", q, right) / depth,
                     np.einsum("...pk,...k->...p", q, down) / depth], axis=-1)


def _grid_normalised(xy: np.ndarray, body: np.ndarray) -> np.ndarray:
    """Points (..., P, 2) in grid cells relative to the box of ``body`` (..., B, 2), as fit_to_grid places them."""
    lo, hi = body.min(axis=-2), body.max(axis=-2)
    size = np.maximum((hi - lo)[..., 1] / GRID_H, (hi - lo)[..., 0] / GRID_W)
    return (xy - (0.5 * (lo + hi))[..., None, :]) / np.maximum(size, 1e-12)[..., None, None]


def _view_distance(db: PoseDatabase) -> float:
    """Metres from the database's view cameras to the body they render (older headers keep it at the top)."""
    return float(db.header.get("view_camera", {}).get("distance_m", db.header.get("distance_m", 50.0)))


def perspective_offsets(db: PoseDatabase, entries: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """(..., 15, 2) grid-cell corrections of database entries' 2D joints (``entries`` (...), -1 for none) seen from
    ``distance`` metres (...) instead of the database's view distance: the entry's own 3D pose projected from its
    view direction at both distances, each relative to the body's box."""
    far = _view_distance(db)
    entries = np.asarray(entries)
    out = np.zeros(entries.shape + (len(FIT_JOINTS), 2))
    use = (entries >= 0) & (np.asarray(distance) < PERSPECTIVE_RATIO * far) & np.isfinite(distance)
    if not use.any():
        return out
    e = entries[use]
    view = db.view_of(e)
    joints = FIT_SKELETON.forward(db.angle_poses(db.pose_of(e)))
    head, thorax = joints[:, FIT_JOINTS.index("head")], joints[:, FIT_JOINTS.index("thorax")]
    up = (head - thorax) / np.maximum(np.linalg.norm(head - thorax, axis=-1, keepdims=True), 1e-9)
    soles = joints[:, [FIT_JOINTS.index("l_ankle"), FIT_JOINTS.index("r_ankle")]] - np.array([0.0, 0.0, _SOLE_M])
    body = np.concatenate([joints, (head + _HEAD_TOP_M * up)[:, None], soles], axis=1)
    az, el = np.asarray(db.view_azimuth)[view], np.asarray(db.view_elevation)[view]
    pelvis = joints[:, _PELVIS]
    shifted = []
    for d in (np.full(len(e), far), np.asarray(distance, dtype=np.float64)[use]):
        xy = _view_projection(body, pelvis, az, el, d)
        shifted.append(_grid_normalised(xy[:, :len(FIT_JOINTS)], xy))
    out[use] = shifted[1] - shifted[0]
    return out


def camera_distances(capture: Capture, observations: dict, player: int) -> np.ndarray:
    """(T, C) distance in metres from each camera to the player, from the rays through the centres of the
    silhouettes' boxes (NaN where fewer than two cameras see the player)."""
    from ..capture.tracking import closest_point

    cams = capture.cameras
    T = len(capture.frames)
    out = np.full((T, len(cams)), np.nan)
    for t in range(T):
        seen = [c for c, cam in enumerate(cams) if observations[player, cam.name].query.present[t]]
        if len(seen) < 2:
            continue
        origins, dirs = [], []
        for c in seen:
            fit = observations[player, cams[c].name].fits[t]
            o, d = cams[c].rays(fit.grid_to_image(np.array([GRID_W / 2.0, GRID_H / 2.0])))
            origins.append(o)
            dirs.append(d)
        point, _spread = closest_point(np.array(origins), np.array(dirs))
        for c in seen:
            out[t, c] = np.linalg.norm(point - cams[c].centre)
    return out


def hypothesis_lengths(db: PoseDatabase, cameras: list[Camera], fits: list[list], entries: np.ndarray,
                       pelvis: np.ndarray) -> np.ndarray:
    """(F, C, 15) the bone lengths of each chosen hypothesis on its own: its database entry's segments, scaled from
    the database's view to the player's metres per grid cell (NaN where ``entries`` (F, C) is -1).

    Triangulation averages the cameras' hypotheses, and where they are different poses (a silhouette says little
    about depth) the average's bones are short: on the leave-one-subject-out suite the triangulated lengths sum to
    0.964 of the truth's, 0.92-0.95 on its thin bodies, and shorter the more the cameras disagree (E_t). A single
    hypothesis is one whole pose: its entry's lengths at the player's scale sum to 0.983 (``bench.energy_bias
    --lengths``). The scale: a grid cell of the query spans ``fit.scale`` pixels, at the player's depth (from the
    triangulated pelvis ``pelvis`` (F, 3)) that many metres over the focal length; a grid cell of the entry spans
    its render's pixels per cell (the entry's 3D joints, projected from its view, against its grid joints) at the
    database's view distance. ``fits`` [c][f] are the GridFits of the frames."""
    F, C = entries.shape
    out = np.full((F, C, len(FIT_JOINTS)), np.nan)
    f_idx, c_idx = np.nonzero(entries >= 0)
    if not len(f_idx):
        return out
    e = entries[f_idx, c_idx]
    poses = db.pose_of(e)
    joints = FIT_SKELETON.forward(db.angle_poses(poses))
    view = db.view_of(e)
    far = _view_distance(db)
    xy = _view_projection(joints, joints[:, _PELVIS], np.asarray(db.view_azimuth)[view],
                          np.asarray(db.view_elevation)[view], np.full(len(e), far))  # metres per metre of depth
    grid = np.asarray(db.joints2d)[e].astype(np.float64)
    spread = lambda a: np.sqrt(((a - a.mean(axis=1, keepdims=True)) ** 2).sum(axis=(1, 2)))  # noqa: E731
    entry_m_per_cell = far * spread(xy) / np.maximum(spread(grid), 1e-9)
    player_m_per_cell = np.empty(len(e))
    for n, (f, c) in enumerate(zip(f_idx.tolist(), c_idx.tolist())):
        cam = cameras[c]
        depth = float((cam.R @ pelvis[f] + cam.t)[2])
        player_m_per_cell[n] = float(fits[c][f].scale[1]) * depth / float(cam.K[1, 1])
    out[f_idx, c_idx] = np.asarray(db.pose_lengths)[poses] * (player_m_per_cell / entry_m_per_cell)[:, None]
    return out


# The masks' crops kept for the optimisation (Observations.crops) stop at this many bytes; the frames past it are
# read again there. A broadcast player's crop takes a few hundred bytes, a 1,500 px person's some 50 kB.
CROP_BUDGET_BYTES = 256 << 20


def observe(capture: Capture, player_ids: list[int], frames: range | None = None, keep_crops: bool = True) -> dict:
    """{(player, camera): Observations}, reading every mask once for all players; with ``keep_crops`` each
    camera-frame's SilhouetteCrop is kept too, so that the optimisation need not read the mask again."""
    from .optimise import SilhouetteCrop

    frames = frames or capture.frames
    T = len(frames)
    out = {}
    buffers = {}
    kept_bytes = 0
    for cam in capture.cameras:
        for pid in player_ids:
            buffers[pid, cam.name] = (np.zeros((T, GRID_H, GRID_W), bool), np.zeros((T, GRID_H, GRID_W), bool),
                                      np.zeros(T, bool), [None] * T, np.zeros(T), [None] * T)
        for t, frame in enumerate(frames):
            # the mask's rows that may hold labels: the others are empty, and the grid fit pads with empty rows
            labels, first = capture.read_mask_rows(cam.name, frame)
            for pid in player_ids:
                mine, others = player_silhouette(labels, pid)
                if np.count_nonzero(mine) < MIN_PIXELS:
                    continue
                box = bounding_box(mine)
                grid, occluded, fit = fit_to_grid(mine, others, box)
                bbox = (box[0], box[1] + first, box[2], box[3] + first)  # in the image
                grids, valid, present, fits, heights, crops = buffers[pid, cam.name]
                grids[t], fits[t] = grid, GridFit(fit.origin + np.array([0.0, first]), fit.scale)
                valid[t] = ~occluded
                present[t] = valid[t].any()
                heights[t] = bbox[3] - bbox[1] + 1
                if keep_crops and kept_bytes < CROP_BUDGET_BYTES:
                    crops[t] = SilhouetteCrop.of(cam.width, cam.height, mine, others, bbox, first)
                    kept_bytes += crops[t].packed.nbytes + 200
    for (pid, name), (grids, valid, present, fits, heights, crops) in buffers.items():
        out[pid, name] = Observations(capture.camera(name), np.array(list(frames)), Query(grids, valid, present), fits,
                                      heights, crops if keep_crops else None)
    return out


def triangulate(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Least-squares closest points to rays: origins (C, 3), directions (..., C, J, 3) unit -> (..., J, 3)."""
    # sum_c (I - d d^T) X = sum_c (I - d d^T) o_c, without forming the (..., C, J, 3, 3) projectors
    C = directions.shape[-3]
    A = C * np.eye(3) - np.einsum("...cja,...cjb->...jab", directions, directions)
    along = np.einsum("...cja,ca->...cj", directions, origins)
    b = origins.sum(axis=0) - np.einsum("...cja,...cj->...ja", directions, along)
    return np.linalg.solve(A, b[..., None])[..., 0]


def _translation_jacobian(camera: Camera, point: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """(..., 2, 3) image motion of ``point`` (..., 3) per metre of 3D translation."""
    base = camera.project(point)
    return np.stack([(camera.project(point + eps * np.eye(3)[k]) - base) / eps for k in range(3)], axis=-1)


def lift(cameras: list[Camera], uv: np.ndarray, heights: np.ndarray, settings: InitialSettings):
    """Triangulate joints seen in C cameras with camera shifts, for N combinations at once.

    ``uv`` (C, 15, 2) or (N, C, 15, 2); ``heights`` (C,) the silhouette heights in pixels, or (N, C) one row per
    combination (combinations of several frames lifted at once). Cameras with lens distortion work, at the cost of
    undistorting every ray; :func:`lift_frame` passes pinhole cameras and undistorted pixels instead.
    Returns (points (..., 15, 3), shifts (..., C, 2), E_t (...)).
    """
    uv = np.asarray(uv, dtype=np.float64)
    single = uv.ndim == 3
    if single:
        uv = uv[None]
    N, C = uv.shape[:2]
    origins = np.array([cam.centre for cam in cameras])
    shifts = np.zeros((N, C, 2))

    def solve(shifts):
        dirs = np.stack([cam.rays(uv[:, c], shifts[:, c, None, :])[1] for c, cam in enumerate(cameras)], axis=1)
        return triangulate(origins, dirs)

    for _ in range(max(1, settings.shift_iterations)):
        X = solve(shifts)
        if settings.shift_iterations <= 0:
            break
        residual = np.stack([(uv[:, c] - cam.project(X)).mean(axis=1) for c, cam in enumerate(cameras)], axis=1)  # (N, C, 2)
        J = np.concatenate([_translation_jacobian(cam, X[:, _PELVIS]) for cam in cameras], axis=1)  # (N, 2C, 3)
        s = residual.reshape(N, 2 * C)
        # drop what a 3D translation explains: s - J (J^T J)^-1 J^T s
        JtJ = np.einsum("nka,nkb->nab", J, J) + 1e-9 * np.eye(3)
        coef = np.linalg.solve(JtJ, np.einsum("nka,nk->na", J, s)[..., None])[..., 0]
        s = s - np.einsum("nka,na->nk", J, coef)
        shifts = np.clip(s.reshape(N, C, 2), -settings.max_shift_px, settings.max_shift_px)
    X = solve(shifts)
    reproj = np.stack([np.linalg.norm(cam.project(X) + shifts[:, c, None, :] - uv[:, c], axis=-1)
                       for c, cam in enumerate(cameras)], axis=1)  # (N, C, 15)
    heights = np.asarray(heights, dtype=np.float64)
    size = np.maximum(heights.mean(axis=-1), 1.0) if heights.ndim == 2 else max(float(np.mean(heights)), 1.0)
    error = reproj.mean(axis=(1, 2)) / size
    if single:
        return X[0], shifts[0], float(error[0])
    return X, shifts, error


# The 2D labellings tried per camera and hypothesis (paper, Fig. 4), as (torso, arms, legs) swapped left for
# right: "limbs" the arms and the legs each; "mirror" the whole body at once (a silhouette seen from the back);
# "all" every combination of the three.
LABELLINGS = ((False, False, False), (False, True, False), (False, False, True), (False, True, True))
LABELLING_SETS = {
    "limbs": LABELLINGS,
    "mirror": ((False, False, False), (True, True, True)),
    "all": tuple((t, a, l) for t in (False, True) for a in (False, True) for l in (False, True)),
    "none": ((False, False, False),),
}
_TORSO_2D = [(FIT_JOINTS.index(a), FIT_JOINTS.index(b)) for a, b in (("l_shoulder", "r_shoulder"), ("l_hip", "r_hip"))]
_ARM_2D = [(FIT_JOINTS.index(a), FIT_JOINTS.index(b)) for a, b in (("l_elbow", "r_elbow"), ("l_wrist", "r_wrist"))]
_LEG_2D = [(FIT_JOINTS.index(a), FIT_JOINTS.index(b)) for a, b in (("l_knee", "r_knee"), ("l_ankle", "r_ankle"))]


def relabel_2d(uv: np.ndarray, torso: bool, arms: bool, legs: bool) -> np.ndarray:
    """2D joints (..., 15, 2) with the shoulders and hips, the arms and/or the legs exchanged left for right."""
    out = uv.copy()
    for a, b in (_TORSO_2D if torso else []) + (_ARM_2D if arms else []) + (_LEG_2D if legs else []):
        out[..., [a, b], :] = uv[..., [b, a], :]
    return out


def _combinations(sizes: list[int]) -> np.ndarray:
    """(N, C) every choice of one option per camera."""
    grids = np.meshgrid(*[np.arange(n) for n in sizes], indexing="ij")
    return np.stack([g.ravel() for g in grids], axis=1)


# Every combination of the cameras' options is lifted up to this many (two or three cameras: 2 hypotheses x 8
# labellings each give 256 or 4,096). With more cameras (16^4 = 65,536 for four) the cameras are added one at a
# time, each time keeping the BEAM_WIDTH combinations the cameras so far triangulate best.
MAX_COMBINATIONS = 4096
BEAM_WIDTH = 256


def _beam_combinations(cams: list[Camera], per_option: list[np.ndarray], heights: np.ndarray,
                       settings: InitialSettings) -> np.ndarray:
    """(N, C) the combinations of one option per camera to lift: all of them, or a beam over the cameras.

    A beam keeps both of a combination and its all-swapped twin (they tie), so the canonical choice among the
    final ones is the same as among all."""
    sizes = [len(o) for o in per_option]
    if int(np.prod(sizes, dtype=np.float64)) <= MAX_COMBINATIONS:
        return _combinations(sizes)
    C = len(cams)
    combos = _combinations(sizes[:2])
    rough = replace(settings, shift_iterations=min(settings.shift_iterations, 1))  # a ranking, not the final lift
    for c in range(2, C):
        if len(combos) > BEAM_WIDTH:
            uv = np.stack([per_option[k][combos[:, k]] for k in range(c)], axis=1)
            finite = np.all(np.isfinite(uv), axis=(1, 2, 3))
            _X, _S, error = lift(cams[:c], np.where(finite[:, None, None, None], uv, 0.0), heights[:c], rough)
            error = np.where(finite, np.round(error, 9), np.inf)
            combos = combos[np.lexsort((np.arange(len(combos)), error))[:BEAM_WIDTH]]
        combos = np.concatenate([np.repeat(combos, sizes[c], axis=0),
                                 np.tile(np.arange(sizes[c]), len(combos))[:, None]], axis=1)
    return combos


def lift_frame(cams: list[Camera], options: list[list[tuple]], heights: np.ndarray, settings: InitialSettings):
    """Every combination of one option per camera, triangulated at once, best first.

    ``options[c]`` are (entry, match cost, labelling (torso, arms, legs), uv (15, 2)) for camera c. Swapping left and right
    in every camera gives the same points with the labels exchanged, the same error (an exact tie the method
    notes warn about): of each such pair only the one with fewer swapped cameras is kept (the consistency
    stage decides the labels). Returns (order of the kept combinations, combos (N, C), X, shifts, E_t, swaps).
    """
    combined = _frame_combinations(cams, options, heights, settings)
    if len(combined.keep) == 0:
        return combined.keep, combined.combos, None, None, None, None
    return combined.best_first(*lift(combined.cameras, combined.uv, heights, settings))


@dataclass
class _Combinations:
    """One frame's combinations to lift (what :func:`lift_frame` does before and after the lift)."""

    cameras: list  # the frame's cameras without lens distortion
    options: list
    combos: np.ndarray  # (N, C) one option per camera
    labels: np.ndarray  # (N, C, 3) their labellings
    counts: np.ndarray  # (N, 3) cameras swapped per part
    keep: np.ndarray  # the combinations lifted (canonical, finite)
    uv: np.ndarray  # (len(keep), C, 15, 2) their undistorted joints

    def best_first(self, X, shifts, error):
        """lift_frame's result from the lift of ``uv``: the kept combinations best first."""
        C = len(self.cameras)
        costs = [np.array([o[1] for o in self.options[c]]) for c in range(C)]
        match = sum(costs[c][self.combos[self.keep, c]] for c in range(C))
        swaps = self.counts[self.keep].sum(axis=1)
        order = np.lexsort((self.keep, np.round(match, 9), swaps, np.round(error, 9)))  # deterministic, never float noise
        return self.keep[order], self.combos, X[order], shifts[order], error[order], self.labels


def _frame_combinations(cams: list[Camera], options: list[list[tuple]], heights: np.ndarray,
                        settings: InitialSettings) -> _Combinations:
    C = len(cams)
    # lens distortion removed once per option, not once per combination and shift iteration: the lifting then
    # works on pinhole cameras (identical where a camera has no distortion; the shifts act on undistorted pixels)
    per_option = [cam.undistorted_pixels(np.stack([o[3] for o in options[c]])) for c, cam in enumerate(cams)]
    cams = [cam.without_distortion() for cam in cams]
    combos = _beam_combinations(cams, per_option, heights, settings)
    uv = np.stack([per_option[c][combos[:, c]] for c in range(C)], axis=1)  # (N, C, 15, 2)
    labels = np.stack([np.array([options[c][k][2] for k in range(len(options[c]))], bool)[combos[:, c]]
                       for c in range(C)], axis=1)  # (N, C, 3): torso, arms, legs swapped
    counts = labels.sum(axis=1)  # (N, 3)
    # of a combination and its all-swapped twin keep the one with fewer swaps (ties: the first camera as matched)
    canonical = np.all((2 * counts < C) | ((2 * counts == C) & ~labels[:, 0, :]), axis=1)
    finite = np.all(np.isfinite(uv), axis=(1, 2, 3))
    keep = np.flatnonzero(canonical & finite)
    return _Combinations(cams, options, combos, labels, counts, keep, uv[keep])


# Consecutive frames are lifted together, up to about this many combinations in one call per set of cameras
# (each combination's numbers are its own: lifted together or apart, they are the same)
LIFT_BATCH = 8192


def _lift_frames(frames, settings: InitialSettings):
    """lift_frame of every frame of ``frames`` (an iterable of (key, seen cameras (tuple), cameras, options,
    heights)), as (key, lift_frame's result) in order. Frames go in batches of about LIFT_BATCH combinations, so
    that memory stays bounded whatever the length of the sequence."""
    pending, rows = [], 0
    for item in frames:
        combined = _frame_combinations(*item[2:], settings)
        pending.append((item, combined))
        rows += len(combined.keep)
        if rows >= LIFT_BATCH:
            yield from _lift_pending(pending, settings)
            pending, rows = [], 0
    yield from _lift_pending(pending, settings)


def _lift_pending(pending: list, settings: InitialSettings) -> list:
    """[(key, lift_frame's result)] of pending (item, _Combinations), one lift per set of cameras."""
    results = [None] * len(pending)
    groups = {}  # seen cameras -> indices in pending
    for i, (item, combined) in enumerate(pending):
        if len(combined.keep) == 0:
            results[i] = (item[0], (combined.keep, combined.combos, None, None, None, None))
        else:
            groups.setdefault(item[1], []).append(i)
    for batch in groups.values():
        uv = np.concatenate([pending[i][1].uv for i in batch])
        heights = np.concatenate([np.repeat(np.asarray(pending[i][0][4], np.float64)[None], len(pending[i][1].keep),
                                            axis=0) for i in batch])
        X, S, E = lift(pending[batch[0]][1].cameras, uv, heights, settings)
        start = 0
        for i in batch:
            item, combined = pending[i]
            n = len(combined.keep)
            results[i] = (item[0], combined.best_first(X[start:start + n], S[start:start + n], E[start:start + n]))
            start += n
    return results


def estimate_initial(capture: Capture, db: PoseDatabase, player: int, settings: InitialSettings | None = None,
                     observations: dict | None = None, matcher: Matcher | None = None, prior=None) -> InitialResult:
    """The initial 3D poses of one player over the capture's frames.

    Per frame every combination of the cameras' hypotheses and their relabellings is triangulated; the best
    ``settings.candidates`` by E_t are kept for the consistency stage. The frame's own pose is the candidate and
    3D labelling with the lowest E_t / 0.01 + ``settings.prior_weight`` E_DB / 0.3 (:mod:`.consistency`'s units):
    the exact tie of a whole-body mirror (front or back) is broken by the database prior, a knee bending
    forward, not by a rule. ``prior`` is the database's PosePrior (made here when not given).
    """
    settings = settings or InitialSettings()
    matcher = matcher or Matcher(db)
    t0 = time.perf_counter()
    observations = observations or observe(capture, [player])
    t1 = time.perf_counter()
    cams = capture.cameras
    T = len(capture.frames)
    hyps = {}  # camera -> (entries (T, k), costs (T, k))
    # eq. 1's window compares the capture at the database neighbours' times, whatever the two frame rates
    ratio = frame_ratio(capture.fps, database_fps(db), settings.window)
    for cam in cams:
        obs = observations[player, cam.name]
        candidates, costs = matcher.candidates(obs.query, settings.window, frame_ratio=ratio)
        hyps[cam.name] = top_hypotheses(candidates, costs, db, settings.hypotheses)
    # close cameras: the database's 2D joints corrected for the perspective of each camera's distance
    distances = camera_distances(capture, observations, player)
    offsets = {cam.name: perspective_offsets(db, hyps[cam.name][0], np.repeat(distances[:, c:c + 1],
                                                                             settings.hypotheses, axis=1))
               for c, cam in enumerate(cams)}
    t2 = time.perf_counter()
    joints2d_grid = np.asarray(db.joints2d)
    labellings = LABELLING_SETS[settings.labellings] if settings.flips else LABELLING_SETS["none"]
    M = settings.candidates
    C = len(cams)
    J = len(FIT_JOINTS)
    fitted_frames, cand_pos, cand_err, cand_shift, cand_entries, cand_uv, cand_flips = [], [], [], [], [], [], []

    def frames_to_lift():  # per frame seen by two cameras: ((t, seen, options), seen, cameras, options, heights)
        for t in range(T):
            seen = [c for c, cam in enumerate(cams)
                    if observations[player, cam.name].query.present[t] and hyps[cam.name][0][t, 0] >= 0]
            if len(seen) < 2:
                continue  # one camera gives no 3D pose: not fitted, never made up
            options = []
            for c in seen:
                obs = observations[player, cams[c].name]
                entries_t, costs_t = hyps[cams[c].name][0][t], hyps[cams[c].name][1][t]
                row = []
                for j, (e, cost) in enumerate(zip(entries_t, costs_t)):
                    if e < 0:
                        continue
                    uv = obs.fits[t].grid_to_image(joints2d_grid[e] + offsets[cams[c].name][t, j])
                    row += [(int(e), float(cost), lab, relabel_2d(uv, *lab)) for lab in labellings]
                options.append(row)
            heights = np.array([observations[player, cams[c].name].heights[t] for c in seen])
            yield (t, seen, options), tuple(seen), [cams[c] for c in seen], options, heights

    for (t, seen, options), (order, combos, X, S, err, labels) in _lift_frames(frames_to_lift(), settings):
        if len(order) == 0:
            continue
        m = min(M, len(order))
        pos_m = np.full((M, J, 3), np.nan)
        err_m = np.full(M, np.inf)
        shift_m = np.zeros((M, C, 2))
        entries_m = np.full((M, C), -1, np.int64)
        uv_m = np.full((M, C, J, 2), np.nan)
        flips_m = np.zeros((M, C, 3), bool)
        pos_m[:m], err_m[:m] = X[:m], np.round(err[:m], 9)
        for i in range(m):
            for k, c in enumerate(seen):
                e, _cost, lab, uv = options[k][combos[order[i], k]]
                entries_m[i, c], shift_m[i, c], uv_m[i, c], flips_m[i, c] = e, S[i, k], uv, lab
        fitted_frames.append(capture.frames[t])
        cand_pos.append(pos_m)
        cand_err.append(err_m)
        cand_shift.append(shift_m)
        cand_entries.append(entries_m)
        cand_uv.append(uv_m)
        cand_flips.append(flips_m)
    F = len(fitted_frames)
    cand_pos = np.array(cand_pos).reshape(F, M, J, 3)
    cand_err = np.array(cand_err).reshape(F, M)
    cand_shift = np.array(cand_shift).reshape(F, M, C, 2)
    cand_entries = np.array(cand_entries, dtype=np.int64).reshape(F, M, C)
    cand_uv = np.array(cand_uv).reshape(F, M, C, J, 2)
    cand_flips = np.array(cand_flips, bool).reshape(F, M, C, 3)
    chosen = np.zeros(F, np.int64)
    states = np.zeros((F, 3), bool)
    candidate_prior = None
    if F and settings.prior_weight > 0:
        from .consistency import ConsistencyWeights, PosePrior, candidate_prior_distances, choose_sequence

        prior = prior or PosePrior.from_database(db)
        weights = ConsistencyWeights(t=1.0, db=settings.prior_weight, motion=0.0, heading=0.0)
        candidate_prior = candidate_prior_distances(cand_pos, cand_err, prior)
        chosen, states, _how = choose_sequence(np.arange(F) * 2, cand_pos, cand_err, prior, weights,  # no two frames linked
                                               prior_distances=candidate_prior)
    rows = np.arange(F)
    positions = np.stack([_relabel_3d(cand_pos[f, chosen[f]], states[f]) for f in range(F)]) if F else np.zeros((0, J, 3))
    joints2d = np.stack([relabel_2d(cand_uv[f, chosen[f]], *states[f]) for f in range(F)]) if F else np.zeros((0, C, J, 2))
    flips = cand_flips[rows, chosen] ^ states[:, None, :] if F else np.zeros((0, C, 3), bool)
    chosen_entries = cand_entries[rows, chosen]
    frame_index = {frame: t for t, frame in enumerate(capture.frames)}
    fits = [[observations[player, cam.name].fits[frame_index[frame]] for frame in fitted_frames] for cam in cams]
    implied_lengths = hypothesis_lengths(db, cams, fits, chosen_entries, positions[:, _PELVIS] if F else
                                         np.zeros((0, 3)))
    t3 = time.perf_counter()
    return InitialResult(
        player=str(player), frames=np.array(fitted_frames, dtype=np.int64), positions=positions,
        angles=FIT_SKELETON.inverse(positions) if F else AnglePose(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 15, 2)), np.zeros((0, 15))),
        error=cand_err[rows, chosen], cameras=[c.name for c in cams],
        entries=chosen_entries, shifts=cand_shift[rows, chosen], joints2d=joints2d,
        timings={"observe_s": t1 - t0, "match_s": t2 - t1, "lift_s": t3 - t2, "frames": T},
        flips=flips, candidates=cand_pos, candidate_error=cand_err, candidate_shifts=cand_shift,
        candidate_entries=cand_entries, candidate_prior=candidate_prior, hypothesis_lengths=implied_lengths,
    )


def _relabel_3d(positions: np.ndarray, state) -> np.ndarray:
    from .consistency import relabel

    return relabel(positions, *state)


def database_fps(db: PoseDatabase) -> float:
    """The frame rate the database's clips were resampled to (its temporal neighbours are that far apart)."""
    return float(db.header.get("fps", 25.0))
