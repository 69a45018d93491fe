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

import itertools
import time
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .capture import Capture, player_silhouette
from .database import PoseDatabase
from .matching import DEFAULT_WINDOW, Matcher, Query, top_hypotheses
from .silhouette import GRID_H, GRID_W, fit_to_grid
from .skeleton import FIT_JOINTS, FIT_SKELETON, AnglePose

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


@dataclass
class InitialSettings:
    window: int = DEFAULT_WINDOW  # n of eq. 1; 1 is the single-frame match of Germann et al. 2010
    hypotheses: int = 2  # k per camera
    shift_iterations: int = 4
    max_shift_px: float = MAX_SHIFT_PX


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

    def extra(self) -> dict:
        """The per-camera details written beside the joints in result.json."""
        cams = {}
        for c, name in enumerate(self.cameras):
            cams[name] = {"entries": self.entries[:, c].tolist(),
                          "shifts": np.round(self.shifts[:, c], 3).tolist(),
                          "joints2d": np.round(np.nan_to_num(self.joints2d[:, c], nan=-1.0), 2).tolist()}
        return {"E_t": np.round(self.error, 5).tolist(), "cameras": cams,
                "E_t_definition": "mean joint reprojection error (px) / silhouette height (px), after camera shifts"}


def observe(capture: Capture, player_ids: list[int], frames: range | None = None) -> dict:
    """{(player, camera): Observations}, reading every mask once for all players."""
    frames = frames or capture.frames
    T = len(frames)
    out = {}
    buffers = {}
    for cam in capture.cameras:
        for pid in player_ids:
            buffers[pid, cam.name] = (np.zeros((T, GRID_H, GRID_W), bool), np.zeros((T, GRID_H, GRID_W), bool),
                                      np.zeros(T, bool), [None] * T, np.zeros(T))
        for t, frame in enumerate(frames):
            labels = capture.read_mask(cam.name, frame)
            for pid in player_ids:
                mine, others = player_silhouette(labels, pid)
                if mine.sum() < MIN_PIXELS:
                    continue
                fitted = fit_to_grid(mine, others)
                grids, valid, present, fits, heights = buffers[pid, cam.name]
                grids[t], occluded, fits[t] = fitted
                valid[t] = ~occluded
                present[t] = valid[t].any()
                rows = np.flatnonzero(mine.any(axis=1))
                heights[t] = rows[-1] - rows[0] + 1
    for (pid, name), (grids, valid, present, fits, heights) in buffers.items():
        out[pid, name] = Observations(capture.camera(name), np.array(list(frames)), Query(grids, valid, present), fits, heights)
    return out


def triangulate(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Least-squares closest points to rays: origins (C, 3), directions (C, J, 3) unit -> (J, 3)."""
    eye = np.eye(3)
    proj = eye - directions[..., :, None] * directions[..., None, :]  # (C, J, 3, 3)
    A = proj.sum(axis=0)
    b = np.einsum("cjab,cb->ja", proj, origins)
    return np.linalg.solve(A, b[..., None])[..., 0]


def _translation_jacobian(camera: Camera, point: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """(2, 3) image motion of ``point`` per metre of 3D translation."""
    base = camera.project(point)
    return np.stack([(camera.project(point + eps * np.eye(3)[k]) - base) / eps for k in range(3)], axis=1)


def lift(cameras: list[Camera], uv: np.ndarray, heights: np.ndarray, settings: InitialSettings):
    """Triangulate joints seen in C cameras (uv (C, 15, 2)) with camera shifts.

    Returns (points (15, 3), shifts (C, 2), E_t).
    """
    C = len(cameras)
    shifts = np.zeros((C, 2))
    for _ in range(max(1, settings.shift_iterations)):
        rays = [cam.rays(uv[c], shifts[c]) for c, cam in enumerate(cameras)]
        X = triangulate(np.array([r[0] for r in rays]), np.stack([r[1] for r in rays]))
        if settings.shift_iterations <= 0:
            break
        residual = np.stack([(uv[c] - cam.project(X)).mean(axis=0) for c, cam in enumerate(cameras)])  # (C, 2)
        J = np.concatenate([_translation_jacobian(cam, X[_PELVIS]) for cam in cameras])  # (2C, 3)
        s = residual.ravel()
        s = s - J @ np.linalg.lstsq(J, s, rcond=None)[0]  # drop what a 3D translation explains
        shifts = np.clip(s.reshape(C, 2), -settings.max_shift_px, settings.max_shift_px)
    rays = [cam.rays(uv[c], shifts[c]) for c, cam in enumerate(cameras)]
    X = triangulate(np.array([r[0] for r in rays]), np.stack([r[1] for r in rays]))
    reproj = np.stack([np.linalg.norm(cam.project(X, shifts[c]) - uv[c], axis=-1) for c, cam in enumerate(cameras)])
    error = float(reproj.mean() / max(np.mean(heights), 1.0))
    return X, shifts, error


def estimate_initial(capture: Capture, db: PoseDatabase, player: int, settings: InitialSettings | None = None,
                     observations: dict | None = None, matcher: Matcher | None = None) -> InitialResult:
    """The initial 3D poses of one player over the capture's frames."""
    settings = settings or InitialSettings()
    matcher = matcher or Matcher(db)
    t0 = time.perf_counter()
    observations = observations or observe(capture, [player])
    t1 = time.perf_counter()
    cams = capture.cameras
    T = len(capture.frames)
    hyps = {}  # camera -> (entries (T, k), costs (T, k))
    for cam in cams:
        obs = observations[player, cam.name]
        candidates, costs = matcher.candidates(obs.query, settings.window)
        hyps[cam.name] = top_hypotheses(candidates, costs, db, settings.hypotheses)
    t2 = time.perf_counter()
    joints2d_grid = np.asarray(db.joints2d)
    fitted_frames, positions, errs, entries, shifts, uvs = [], [], [], [], [], []
    for t in range(T):
        seen = [c for c, cam in enumerate(cams)
                if observations[player, cam.name].query.present[t] and hyps[cam.name][0][t, 0] >= 0]
        if len(seen) < 2:
            continue  # one camera gives no 3D pose: not fitted, never made up
        options = []
        for c in seen:
            entries_t, costs_t = hyps[cams[c].name][0][t], hyps[cams[c].name][1][t]
            options.append([(int(e), float(cost)) for e, cost in zip(entries_t, costs_t) if e >= 0])
        best = None
        for choice in itertools.product(*options):
            combo = tuple(e for e, _cost in choice)
            uv = np.stack([observations[player, cams[c].name].fits[t].grid_to_image(joints2d_grid[e])
                           for c, e in zip(seen, combo)])
            if not np.all(np.isfinite(uv)):
                continue
            heights = np.array([observations[player, cams[c].name].heights[t] for c in seen])
            X, s, err = lift([cams[c] for c in seen], uv, heights, settings)
            match_cost = sum(cost for _e, cost in choice)
            key = (round(err, 9), round(match_cost, 9), combo)  # deterministic tie-break, never float noise
            if best is None or key < best[0]:
                best = (key, X, s, uv, combo)
        if best is None:
            continue
        _key, X, s, uv, combo = best
        row_entries = np.full(len(cams), -1)
        row_shifts = np.zeros((len(cams), 2))
        row_uv = np.full((len(cams), len(FIT_JOINTS), 2), np.nan)
        for k, (c, e) in enumerate(zip(seen, combo)):
            row_entries[c], row_shifts[c], row_uv[c] = e, s[k], uv[k]
        fitted_frames.append(capture.frames[t])
        positions.append(X)
        errs.append(_key[0])
        entries.append(row_entries)
        shifts.append(row_shifts)
        uvs.append(row_uv)
    t3 = time.perf_counter()
    F = len(fitted_frames)
    positions = np.array(positions).reshape(F, len(FIT_JOINTS), 3)
    return InitialResult(
        player=str(player), frames=np.array(fitted_frames, dtype=np.int64), positions=positions,
        angles=FIT_SKELETON.inverse(positions) if F else AnglePose(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 15, 2)), np.zeros((0, 15))),
        error=np.array(errs), cameras=[c.name for c in cams],
        entries=np.array(entries, dtype=np.int64).reshape(F, len(cams)), shifts=np.array(shifts).reshape(F, len(cams), 2),
        joints2d=np.array(uvs).reshape(F, len(cams), len(FIT_JOINTS), 2),
        timings={"observe_s": t1 - t0, "match_s": t2 - t1, "lift_s": t3 - t2, "frames": T},
    )
