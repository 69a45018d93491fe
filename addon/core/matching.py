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

    def frame_errors(self, query: Query) -> np.ndarray:
        """(T, E) float32 per-frame normalised pixel errors d_t(e) (NaN where the query frame is missing)."""
        q = query.grids.reshape(len(query.grids), GRID_CELLS).astype(np.float32)
        v = query.valid.reshape(len(query.grids), GRID_CELLS).astype(np.float32)
        n_valid = v.sum(axis=1)
        weights = (v - 2.0 * v * q).T  # (1280, T)
        base = (v * q).sum(axis=1)
        out = np.empty((len(q), self.n_entries), np.float32)
        for start in range(0, self.n_entries, self.chunk):
            block = self._matrix(start)
            out[:, start:start + len(block)] = (block @ weights).T
        out += base[:, None]
        usable = query.present & (n_valid > 0)
        out[usable] /= n_valid[usable, None]
        out[~usable] = np.nan
        out[:, ~self.nonempty] = np.inf
        return out

    def window_errors(self, rows: np.ndarray, present: np.ndarray, window: int = DEFAULT_WINDOW) -> np.ndarray:
        """Eq. 1 for every query frame and entry: (T, E), +inf where no window term is usable."""
        T, E = rows.shape
        V = self.db.n_views
        theta = gaussian_weights(window)
        half = window // 2
        clip = np.asarray(self.db.clip_of_pose)
        frame = np.asarray(self.db.frame_of_pose)
        n_in_clip = np.asarray(self.db.clip_n_poses)[clip]
        pose_frame = np.repeat(frame, V)
        pose_len = np.repeat(n_in_clip, V)
        total = np.zeros((T, E), np.float32)
        weight = np.zeros((T, E), np.float32)
        finite_rows = np.where(np.isfinite(rows), rows, 0.0).astype(np.float32)
        for k, i in enumerate(range(-half, half + 1)):
            has_neighbour = (pose_frame + i >= 0) & (pose_frame + i < pose_len)  # (E,)
            t_src = np.arange(T) + i
            t_ok = (t_src >= 0) & (t_src < T)
            t_ok[t_ok] &= present[t_src[t_ok]]
            if not t_ok.any():
                continue
            shift = i * V
            # entry e's neighbour e + shift; slices keep everything vectorised
            lo, hi = max(0, -shift), min(E, E - shift)
            targets = np.nonzero(t_ok)[0]
            mask = has_neighbour[lo:hi].astype(np.float32) * theta[k]
            src = finite_rows[t_src[targets]][:, lo + shift:hi + shift]
            total[targets, lo:hi] += src * mask
            weight[targets, lo:hi] += mask
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(weight > 0, total / np.maximum(weight, 1e-12), np.inf)
        out[:, ~self.nonempty] = np.inf
        out[~present] = np.inf
        return out.astype(np.float32)


def top_hypotheses(errors: np.ndarray, db: PoseDatabase, k: int = 2, candidates: int = 64,
                   min_view_gap_deg: float = 45.0, min_frame_gap: int = 3) -> np.ndarray:
    """(T, k) entry indices (-1 where none): the best entries that are not near-duplicates of each other.

    The two nearest entries are often one pose seen from neighbouring virtual
    views (method notes); a candidate is skipped when an already chosen one has
    the same clip, a frame within ``min_frame_gap`` and a view within
    ``min_view_gap_deg`` of azimuth. Ties break on the lower entry index.
    """
    T, E = errors.shape
    out = np.full((T, k), -1, np.int64)
    m = min(candidates, E)
    V = db.n_views
    azimuth = np.asarray(db.view_azimuth)
    clip = np.asarray(db.clip_of_pose)
    frame = np.asarray(db.frame_of_pose)
    for t in range(T):
        row = errors[t]
        if not np.isfinite(row).any():
            continue
        part = np.argpartition(row, m - 1)[:m]
        order = part[np.lexsort((part, row[part]))]
        chosen = []
        for e in order:
            if not np.isfinite(row[e]):
                break
            p, v = e // V, e % V
            duplicate = False
            for c in chosen:
                pc, vc = c // V, c % V
                gap = abs((azimuth[v] - azimuth[vc] + 180.0) % 360.0 - 180.0)
                if clip[p] == clip[pc] and abs(int(frame[p]) - int(frame[pc])) < min_frame_gap and gap < min_view_gap_deg:
                    duplicate = True
                    break
            if not duplicate:
                chosen.append(e)
                if len(chosen) == k:
                    break
        out[t, :len(chosen)] = chosen
    return out
