"""Space-time silhouette matching against the pose database (paper, section IV-B, eq. 1).

Per query frame t and database entry e the pixel error is

    d_t(e) = (1 / |P_t|) * sum_{p in P_t} |I_t(p) - I'_e(p)|

over the grid cells P_t that are not possibly occluded in the query frame.
For binary silhouettes |a - b| = a + b - 2ab, so with the database unpacked to
a (E, 1280) 0/1 matrix D, valid cells v_t and query q_t:

    |P_t| d_t = v_t . q_t + D @ (v_t - 2 v_t q_t)

which evaluates every frame of a sequence against every entry as one matrix
product (BLAS), instead of a Python loop over entries or pixels. Eq. 1 then
sums these rows over a window of n frames with a normalised Gaussian: entry
e's neighbour i frames later is e + i * V (same clip and view), so the window
is a sum of shifted slices, with the weights of missing neighbours or missing
query frames set to zero before normalising.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .database import PoseDatabase
from .silhouette import GRID_CELLS, unpack

DEFAULT_WINDOW = 5


def gaussian_weights(n: int, sigma: float | None = None) -> np.ndarray:
    """Window weights theta(i), i = -(n//2) .. n//2 (unnormalised; normalised per entry later)."""
    half = n // 2
    offsets = np.arange(-half, half + 1)
    sigma = sigma if sigma is not None else max(n / 4.0, 1e-6)
    return np.exp(-0.5 * (offsets / sigma) ** 2)


@dataclass
class Query:
    """One player's silhouettes in one camera over a sequence of frames (missing frames allowed)."""

    grids: np.ndarray  # (T, 40, 32) bool
    valid: np.ndarray  # (T, 40, 32) bool: not possibly occluded
    present: np.ndarray  # (T,) bool: the player is there (and not fully occluded) in that frame


class Matcher:
    """Evaluates queries against a database; keeps the unpacked database in float32 chunks."""

    def __init__(self, db: PoseDatabase, chunk: int = 1 << 16, cache_limit_bytes: int = 1 << 30):
        self.db = db
        self.chunk = chunk
        self.n_entries = db.n_entries
        self._cache = {} if self.n_entries * GRID_CELLS * 4 <= cache_limit_bytes else None
        self.nonempty = np.asarray(db.bits).any(axis=1)  # entries whose body left the render are never matched

    def _matrix(self, start: int) -> np.ndarray:
        if self._cache is not None and start in self._cache:
            return self._cache[start]
        block = unpack(np.asarray(self.db.bits[start:start + self.chunk])).reshape(-1, GRID_CELLS).astype(np.float32)
        if self._cache is not None:
            self._cache[start] = block
        return block

    def frame_errors(self, query: Query, start: int = 0, stop: int | None = None) -> np.ndarray:
        """(T, stop - start) float32 per-frame normalised pixel errors d_t(e) for entries [start, stop).

        NaN where the query frame is missing; +inf for empty database entries.
        """
        stop = self.n_entries if stop is None else stop
        q = query.grids.reshape(len(query.grids), GRID_CELLS).astype(np.float32)
        v = query.valid.reshape(len(query.grids), GRID_CELLS).astype(np.float32)
        n_valid = v.sum(axis=1)
        weights = (v - 2.0 * v * q).T  # (1280, T)
        base = (v * q).sum(axis=1)
        out = np.empty((len(q), stop - start), np.float32)
        for chunk_start in range(start - start % self.chunk, stop, self.chunk):
            block = self._matrix(chunk_start)
            lo, hi = max(start, chunk_start), min(stop, chunk_start + len(block))
            out[:, lo - start:hi - start] = (block[lo - chunk_start:hi - chunk_start] @ weights).T
        out += base[:, None]
        usable = query.present & (n_valid > 0)
        out[usable] /= n_valid[usable, None]
        out[~usable] = np.nan
        out[:, ~self.nonempty[start:stop]] = np.inf
        return out

    def window_errors(self, rows: np.ndarray, present: np.ndarray, window: int = DEFAULT_WINDOW,
                      start: int = 0, halo: int = 0) -> np.ndarray:
        """Eq. 1 for every query frame and entry: (T, E'), +inf where no window term is usable.

        ``rows`` cover entries [start - halo, start - halo + rows.shape[1]); the
        result covers the same range less ``halo`` entries at both ends (all of it when halo is 0).
        """
        T, width = rows.shape
        first = start - halo
        V = self.db.n_views
        theta = gaussian_weights(window)
        half = window // 2
        entries = np.arange(first, first + width)
        pose = entries // V
        pose_frame = np.asarray(self.db.frame_of_pose)[pose]
        pose_len = np.asarray(self.db.clip_n_poses)[np.asarray(self.db.clip_of_pose)[pose]]
        total = np.zeros((T, width), np.float32)
        weight = np.zeros((T, width), np.float32)
        finite_rows = np.where(np.isfinite(rows), rows, 0.0).astype(np.float32)
        for k, i in enumerate(range(-half, half + 1)):
            has_neighbour = (pose_frame + i >= 0) & (pose_frame + i < pose_len)  # (width,)
            t_src = np.arange(T) + i
            t_ok = (t_src >= 0) & (t_src < T)
            t_ok[t_ok] &= present[t_src[t_ok]]
            if not t_ok.any():
                continue
            shift = i * V
            # entry e's neighbour is e + shift (same clip and view): slices keep everything vectorised
            lo, hi = max(0, -shift), min(width, width - shift)
            targets = np.nonzero(t_ok)[0]
            mask = has_neighbour[lo:hi].astype(np.float32) * theta[k]
            total[targets, lo:hi] += finite_rows[t_src[targets]][:, lo + shift:hi + shift] * mask
            weight[targets, lo:hi] += mask
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(weight > 0, total / np.maximum(weight, 1e-12), np.inf)
        out[:, ~self.nonempty[first:first + width]] = np.inf
        out[~present] = np.inf
        core = out[:, halo:width - halo] if halo else out
        return core.astype(np.float32)

    def candidates(self, query: Query, window: int = DEFAULT_WINDOW, count: int = 64,
                   block: int = 1 << 17) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` best entries per query frame under eq. 1: (T, count) indices and costs, best first.

        The database is scanned in blocks (with a halo of window neighbours),
        so memory stays bounded by T x block whatever the database size. Ties
        break on the lower entry index; -1 / +inf pad frames with fewer usable entries.
        """
        T = len(query.present)
        halo = (window // 2) * self.db.n_views if window > 1 else 0
        best_idx = np.full((T, 0), -1, np.int64)
        best_cost = np.full((T, 0), np.inf, np.float32)
        for start in range(0, self.n_entries, block):
            stop = min(self.n_entries, start + block)
            lo, hi = max(0, start - halo), min(self.n_entries, stop + halo)
            rows = self.frame_errors(query, lo, hi)
            if window > 1:
                padded = np.full((T, (stop - start) + 2 * halo), np.nan, np.float32)
                padded[:, lo - (start - halo):hi - (start - halo)] = rows
                errors = self._window_padded(padded, query.present, window, start, halo)
            else:
                errors = np.where(np.isfinite(rows), rows, np.inf)
            idx = np.arange(start, stop)
            m = min(count, stop - start)
            part = np.argpartition(errors, m - 1, axis=1)[:, :m]
            best_idx = np.concatenate([best_idx, idx[part]], axis=1)
            best_cost = np.concatenate([best_cost, np.take_along_axis(errors, part, axis=1)], axis=1)
        order = np.lexsort((best_idx, best_cost), axis=1)[:, :count]
        idx = np.take_along_axis(best_idx, order, axis=1)
        cost = np.take_along_axis(best_cost, order, axis=1)
        idx[~np.isfinite(cost)] = -1
        return idx, cost

    def _window_padded(self, padded: np.ndarray, present: np.ndarray, window: int, start: int, halo: int) -> np.ndarray:
        """window_errors over a block whose halo may run past the database's ends (those columns are NaN)."""
        first = start - halo
        clip_lo, clip_hi = max(0, first), min(self.n_entries, first + padded.shape[1])
        # evaluate on the in-range part; the window never reads past a clip, so the NaN padding is never used
        inner = self.window_errors(padded[:, clip_lo - first:clip_hi - first], present, window, start=clip_lo, halo=0)
        return inner[:, start - clip_lo:start - clip_lo + (padded.shape[1] - 2 * halo)]


def top_hypotheses(candidates: np.ndarray, costs: np.ndarray, db: PoseDatabase, k: int = 2,
                   min_view_gap_deg: float = 45.0, min_frame_gap: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(T, k) entry indices (-1 where none) and their costs: the best candidates that are not near-duplicates.

    The two nearest entries are often one pose seen from neighbouring virtual
    views (method notes); a candidate is skipped when an already chosen one has
    the same clip, a frame within ``min_frame_gap`` and a view within
    ``min_view_gap_deg`` of azimuth. Candidates come ranked (ties on the lower index).
    """
    T = len(candidates)
    out = np.full((T, k), -1, np.int64)
    out_cost = np.full((T, k), np.inf, np.float32)
    V = db.n_views
    azimuth = np.asarray(db.view_azimuth)
    clip = np.asarray(db.clip_of_pose)
    frame = np.asarray(db.frame_of_pose)
    for t in range(T):
        chosen = []
        for e, cost in zip(candidates[t], costs[t]):
            if e < 0:
                break
            p, v = e // V, e % V
            duplicate = False
            for c, _ in chosen:
                pc, vc = c // V, c % V
                gap = abs((azimuth[v] - azimuth[vc] + 180.0) % 360.0 - 180.0)
                if clip[p] == clip[pc] and abs(int(frame[p]) - int(frame[pc])) < min_frame_gap and gap < min_view_gap_deg:
                    duplicate = True
                    break
            if not duplicate:
                chosen.append((e, cost))
                if len(chosen) == k:
                    break
        for j, (e, cost) in enumerate(chosen):
            out[t, j], out_cost[t, j] = e, cost
    return out, out_cost
