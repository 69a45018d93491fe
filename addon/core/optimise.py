"""Space-time pose optimisation (paper, section V, eq. 4-9), for whole sequences at once.

Variables: per frame the root position, the root orientation (rotation vector)
and two swing angles per bone; per sequence the bone lengths, initialised as
the mean of the per-frame lengths and shared by all frames; per camera and
frame the 2D camera shift. Energy per frame, Table I weights:

    E = w_s E_s + w_f E_f + w_DB E_DB + w_rot E_rot + w_p E_p + w_l E_l

* E_s (eq. 5): over the cameras that see the player and the points J+ (the 15
  joints and the midpoint of every bone), the Euclidean distance transform of
  the silhouette at the point's projection (with the shift), sampled
  bilinearly, divided by the larger side of the silhouette's bounding box.
* E_f (eq. 6): for the silhouette's cells of the 40x32 raster (every
  ``cell_stride``-th, not possibly occluded), the distance from the cell's
  back-projected ray to the nearest point, averaged (the minimum inside the
  sum, as the method notes say). The points are J+ by default: with the
  joints alone, cells of the torso pull the shoulders and hips inward (the
  benchmark's run: RR 47 mm with joints, 36 mm with J+; ``filling_points``).
* E_DB (eq. 3): angle-space distance of the swings to the nearest database pose.
* E_rot (eq. 7), E_p (eq. 8): squared change of the angles (root orientation
  included) and of the root position against the neighbouring frames.
* E_l (eq. 9): squared change of the bone lengths against their initial values.

Optimiser. The paper searches lines along random directions, coordinate by
coordinate (``paper_settings()``: 20 iterations, 10 directions per variable). Here every group of variables (root position, root orientation,
each bone's two angles, each camera's shift) gets seeded random directions
and steps of decreasing size; all groups and all frames of one parity (even or
odd, so that each frame's neighbours stay fixed) are evaluated in one
vectorised call per frame, and each frame takes the best move of every group
that lowers its energy (checked together, else the single best). The bone
lengths can be searched the same way once per sweep against the summed energy
(``step_length_m``); by default they stay at the sequence mean, which measured
more accurate (the notes give the numbers). Deterministic for a seed.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from .camera import Camera
from .capture import Capture, player_silhouette
from .silhouette import fit_to_grid
from .skeleton import FIT_SKELETON, AnglePose

N_JOINTS = FIT_SKELETON.n_joints
_SEGMENTS = np.arange(1, N_JOINTS)


@dataclass
class OptimiseSettings:
    w_s: float = 9.0
    w_f: float = 15.0
    w_db: float = 0.05
    w_rot: float = 0.1
    w_p: float = 1.0
    w_l: float = 1.0
    iterations: int = 8
    directions: int = 1  # random directions per variable group and iteration
    step_root_m: float = 0.04
    step_rot_rad: float = 0.08
    step_swing_rad: float = 0.12
    step_shift_px: float = 1.5
    step_length_m: float = 0.0  # 0: lengths stay at the sequence mean (measured better, see notes); paper: searched
    decay: float = 0.88  # step sizes shrink by this per iteration
    cell_stride: int = 3
    # eq. 6 names the joints; the joints and bone midpoints (J+, as E_s uses) measured better on the benchmark
    filling_points: str = "joints+midpoints"
    seed: int = 0


@dataclass
class View:
    """What one camera sees of the player in one frame."""

    camera: Camera
    dt: np.ndarray  # distance transform of the silhouette's complement, over a crop
    origin: tuple[int, int]  # crop's top-left pixel
    size: float  # larger side of the silhouette's bounding box, px
    cells: np.ndarray  # (M, 2) pixels of the silhouette's grid cells
    base_dirs: np.ndarray  # (M, 3) unnormalised ray directions at zero shift
    shift_dirs: np.ndarray  # (2, 3) change of the directions per pixel of shift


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

    def extra(self) -> dict:
        return {"energy_before": round(self.energy_before, 5), "energy_after": round(self.energy_after, 5),
                "E_s": np.round(self.silhouette_error, 6).tolist(),
                "terms_before": self.terms_before, "terms_after": self.terms_after,
                "bone_lengths": np.round(self.lengths, 4).tolist(), "seconds": round(self.seconds, 3),
                "shifts": np.round(self.shifts, 3).tolist()}


def prepare_views(capture: Capture, player: int, frames: np.ndarray, seen: np.ndarray, cell_stride: int = 3):
    """views[t][c]: View or None, from the masks (one decode per camera-frame)."""
    import cv2

    views = []
    for t, frame in enumerate(frames):
        row = []
        for c, cam in enumerate(capture.cameras):
            if not seen[t, c]:
                row.append(None)
                continue
            mine, others = player_silhouette(capture.read_mask(cam.name, int(frame)), player)
            ys, xs = np.nonzero(mine)
            if len(xs) == 0:
                row.append(None)
                continue
            x0, y0, x1, y1 = xs.min(), ys.min(), xs.max(), ys.max()
            size = float(max(x1 - x0 + 1, y1 - y0 + 1))
            margin = int(size)
            cx0, cy0 = max(0, x0 - margin), max(0, y0 - margin)
            cx1, cy1 = min(cam.width, x1 + margin + 1), min(cam.height, y1 + margin + 1)
            crop = mine[cy0:cy1, cx0:cx1]
            dt = cv2.distanceTransform((~crop).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32)
            grid, occluded, fit = fit_to_grid(mine, others)
            rr, cc = np.nonzero(grid & ~occluded)
            pick = slice(None, None, max(1, cell_stride))
            cells = fit.grid_to_image(np.stack([cc[pick] + 0.5, rr[pick] + 0.5], axis=-1))
            K_inv = np.linalg.inv(cam.K)
            base = np.c_[cells, np.ones(len(cells))] @ K_inv.T @ cam.R  # R^T K^-1 [u, 1]
            shift_dirs = -(K_inv[:, :2].T @ cam.R)  # d(dir)/d(shift): the ray through u - s
            row.append(View(cam, dt, (cx0, cy0), size, cells, base, shift_dirs))
        views.append(row)
    return views


def _sample(dt: np.ndarray, origin, uv: np.ndarray) -> np.ndarray:
    """Bilinear distance-transform values at pixels uv (..., 2); beyond the crop, the distance grows on."""
    x = uv[..., 0] - origin[0]
    y = uv[..., 1] - origin[1]
    h, w = dt.shape
    xc, yc = np.clip(x, 0, w - 1.001), np.clip(y, 0, h - 1.001)
    outside = np.hypot(x - xc, y - yc)
    x0, y0 = np.floor(xc).astype(np.int64), np.floor(yc).astype(np.int64)
    fx, fy = xc - x0, yc - y0
    v = (dt[y0, x0] * (1 - fx) * (1 - fy) + dt[y0, x0 + 1] * fx * (1 - fy)
         + dt[y0 + 1, x0] * (1 - fx) * fy + dt[y0 + 1, x0 + 1] * fx * fy)
    return v + outside


def _points_plus(positions: np.ndarray) -> np.ndarray:
    """J+: the joints and the midpoint of every bone, (N, 15 + 14, 3)."""
    mid = 0.5 * (positions[:, _SEGMENTS] + positions[:, FIT_SKELETON.parents[_SEGMENTS]])
    return np.concatenate([positions, mid], axis=1)


class Problem:
    def __init__(self, views, prior_swings: np.ndarray, lengths0: np.ndarray, settings: OptimiseSettings):
        self.views = views
        self.prior = prior_swings.reshape(len(prior_swings), -1)
        self.prior_sq = (self.prior ** 2).sum(axis=1)
        self.lengths0 = lengths0
        self.s = settings
        self.C = len(views[0]) if views else 0

    # x layout per frame: root position 3, root rotation 3, swings 28 (segments 1..14), shifts 2C
    def unpack(self, x: np.ndarray, lengths: np.ndarray):
        n = len(x)
        swing = np.zeros((n, N_JOINTS, 2))
        swing[:, 1:] = x[:, 6:34].reshape(n, N_JOINTS - 1, 2)
        # lengths: (J,) shared, or (n, J) when candidates try different lengths
        pose = AnglePose(x[:, :3], x[:, 3:6], swing, np.broadcast_to(lengths, (n, N_JOINTS)).copy())
        return pose, x[:, 34:].reshape(n, self.C, 2)

    def pack(self, pose: AnglePose, shifts: np.ndarray) -> np.ndarray:
        n = len(pose)
        return np.concatenate([pose.root_position, pose.root_rotation, pose.swing[:, 1:].reshape(n, -1),
                               shifts.reshape(n, -1)], axis=1)

    def terms(self, t: int, x: np.ndarray, lengths: np.ndarray, prev: np.ndarray | None, nxt: np.ndarray | None) -> dict:
        """Energy terms (each (N,)) of candidates x (N, D) for frame t, neighbours fixed."""
        pose, shifts = self.unpack(x, lengths)
        positions = FIT_SKELETON.forward(pose)
        points = _points_plus(positions)
        n = len(x)
        e_s = np.zeros(n)
        e_f = np.zeros(n)
        used = 0
        for c, view in enumerate(self.views[t]):
            if view is None:
                continue
            used += 1
            uv = view.camera.project(points) + shifts[:, c][:, None, :]
            e_s += _sample(view.dt, view.origin, uv).mean(axis=1) / view.size
            if len(view.cells):
                dirs = view.base_dirs[None] + np.einsum("nk,kd->nd", shifts[:, c], view.shift_dirs)[:, None]
                dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)  # (N, M, 3)
                targets = points if self.s.filling_points == "joints+midpoints" else positions
                rel = targets - view.camera.centre  # (N, 15 or 29, 3)
                # squared distance of a joint to a ray: |v|^2 - (v . d)^2, as one batched product
                along = np.einsum("nmk,njk->nmj", dirs, rel)  # (N, M, 15)
                dist2 = (rel ** 2).sum(-1)[:, None, :] - along ** 2
                e_f += np.sqrt(np.maximum(dist2.min(axis=2), 0.0)).mean(axis=1)
        if used:
            e_s /= used
            e_f /= used
        flat = x[:, 6:34]
        d2 = (flat ** 2).sum(1)[:, None] + self.prior_sq[None] - 2 * flat @ self.prior.T
        e_db = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
        e_rot = np.zeros(n)
        e_p = np.zeros(n)
        for other in (prev, nxt):
            if other is not None:
                e_rot += ((x[:, 3:34] - other[3:34]) ** 2).sum(axis=1)
                e_p += ((x[:, :3] - other[:3]) ** 2).sum(axis=1)
        return {"E_s": e_s, "E_f": e_f, "E_DB": e_db, "E_rot": e_rot, "E_p": e_p}

    def energy(self, t, x, lengths, prev, nxt) -> np.ndarray:
        s = self.s
        k = self.terms(t, x, lengths, prev, nxt)
        return s.w_s * k["E_s"] + s.w_f * k["E_f"] + s.w_db * k["E_DB"] + s.w_rot * k["E_rot"] + s.w_p * k["E_p"]

    def mean_terms(self, X, lengths, neighbours) -> dict:
        acc = {}
        for t in range(len(X)):
            prev, nxt = neighbours(t)
            for key, val in self.terms(t, X[t:t + 1], lengths, prev, nxt).items():
                acc[key] = acc.get(key, 0.0) + float(val[0]) / len(X)
        acc["E_l"] = float(((lengths - self.lengths0) ** 2).sum())
        return {k: round(v, 6) for k, v in acc.items()}


def _groups(C: int) -> list[np.ndarray]:
    groups = [np.arange(0, 3), np.arange(3, 6)]
    groups += [np.arange(6 + 2 * k, 8 + 2 * k) for k in range(N_JOINTS - 1)]
    groups += [np.arange(34 + 2 * c, 36 + 2 * c) for c in range(C)]
    return groups


def optimise(frames: np.ndarray, positions: np.ndarray, shifts: np.ndarray, views, prior_swings: np.ndarray,
             settings: OptimiseSettings | None = None, lengths: np.ndarray | None = None) -> OptimiseResult:
    """Minimise eq. 4 over one player's sequence (frames in runs; neighbours only within a run).

    ``lengths`` are the sequence's bone lengths when known (re-optimising a segment of a fitted sequence);
    by default the mean of the per-frame lengths.
    """
    from .joints import frame_runs

    settings = settings or OptimiseSettings()
    started = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    F = len(frames)
    angles = FIT_SKELETON.inverse(positions)
    lengths0 = angles.lengths.mean(axis=0) if lengths is None else np.asarray(lengths, dtype=np.float64)
    angles = angles.with_lengths(lengths0)
    lengths = lengths0.copy()
    problem = Problem(views, prior_swings, lengths0, settings)
    C = problem.C
    X = problem.pack(angles, np.nan_to_num(shifts))
    run_of = np.zeros(F, np.int64)
    for k, run in enumerate(frame_runs(frames)):
        run_of[run] = k

    def neighbours(t):
        prev = X[t - 1] if t > 0 and run_of[t - 1] == run_of[t] else None
        nxt = X[t + 1] if t + 1 < F and run_of[t + 1] == run_of[t] else None
        return prev, nxt

    terms_before = problem.mean_terms(X, lengths, neighbours)
    groups = _groups(C)
    steps = np.array([settings.step_root_m, settings.step_rot_rad] + [settings.step_swing_rad] * (N_JOINTS - 1)
                     + [settings.step_shift_px] * C)
    scale = 1.0
    energy_before = _sequence_energy(problem, X, lengths, neighbours)
    for _iteration in range(settings.iterations):
        for parity in (0, 1):
            for t in range(parity, F, 2):
                prev, nxt = neighbours(t)
                base = X[t]
                cands, owners = [], []
                for g, idx in enumerate(groups):
                    for _d in range(settings.directions):
                        direction = rng.normal(size=len(idx))
                        direction /= np.linalg.norm(direction)
                        for step in (1.0, -1.0, 0.35, -0.35):
                            cand = base.copy()
                            cand[idx] += direction * step * steps[g] * scale
                            cands.append(cand)
                            owners.append(g)
                cands = np.array(cands)
                owners = np.array(owners)
                energies = problem.energy(t, np.vstack([base[None], cands]), lengths, prev, nxt)
                e0, e = energies[0], energies[1:]
                combined = base.copy()
                improved = []
                for g in range(len(groups)):
                    mine = np.flatnonzero(owners == g)
                    best = mine[np.argmin(e[mine])]
                    if e[best] < e0:
                        combined[groups[g]] = cands[best][groups[g]]
                        improved.append(best)
                if not improved:
                    continue
                e_comb = problem.energy(t, combined[None], lengths, prev, nxt)[0]
                single = int(np.argmin(e))
                X[t] = combined if e_comb <= e[single] else cands[single]
        lengths = _search_lengths(problem, X, lengths, neighbours, rng, settings.step_length_m * scale)
        scale *= settings.decay
    energy_after = _sequence_energy(problem, X, lengths, neighbours)
    pose, out_shifts = problem.unpack(X, lengths)
    final = FIT_SKELETON.forward(pose)
    e_s = np.array([problem.terms(t, X[t:t + 1], lengths, None, None)["E_s"][0] for t in range(F)])
    return OptimiseResult(np.asarray(frames), final, FIT_SKELETON.inverse(final), lengths, out_shifts,
                          energy_before, energy_after, time.perf_counter() - started,
                          terms_before, problem.mean_terms(X, lengths, neighbours), e_s)


def _sequence_energy(problem: Problem, X, lengths, neighbours) -> float:
    total = problem.s.w_l * float(((lengths - problem.lengths0) ** 2).sum())
    for t in range(len(X)):
        prev, nxt = neighbours(t)
        # each temporal pair appears in both frames' terms: count it once
        k = problem.terms(t, X[t:t + 1], lengths, prev, nxt)
        s = problem.s
        total += float(s.w_s * k["E_s"][0] + s.w_f * k["E_f"][0] + s.w_db * k["E_DB"][0]
                       + 0.5 * (s.w_rot * k["E_rot"][0] + s.w_p * k["E_p"][0]))
    return total


def _search_lengths(problem: Problem, X, lengths, neighbours, rng, step: float) -> np.ndarray:
    """One pass over the shared bone lengths: every +-step trial is evaluated on all frames at once
    (a trial is one more candidate row per frame); the best trial is kept if it lowers the summed energy."""
    trials = [lengths.copy()]
    for j in np.arange(1, N_JOINTS):
        mirror = FIT_SKELETON.mirror[j]
        if mirror < j:
            continue  # left and right bones keep one length
        for delta in (step, -step):
            trial = lengths.copy()
            trial[[j, mirror]] = np.maximum(0.02, lengths[j] + delta)
            trials.append(trial)
    trials = np.array(trials)
    totals = problem.s.w_l * ((trials - problem.lengths0) ** 2).sum(axis=1)
    for t in range(len(X)):
        prev, nxt = neighbours(t)
        totals += problem.energy(t, np.repeat(X[t:t + 1], len(trials), axis=0), trials, prev, nxt)
    best = int(np.argmin(totals))
    return trials[best] if totals[best] < totals[0] else lengths


def paper_settings() -> OptimiseSettings:
    """The paper's schedule: 20 global iterations, 10 directions per variable, the bone lengths searched too."""
    return OptimiseSettings(iterations=20, directions=10, step_length_m=0.015)


def settings_dict(settings: OptimiseSettings) -> dict:
    return asdict(settings)
