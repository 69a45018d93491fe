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

from ..database.format import PoseDatabase
from ..database.silhouette import GRID_CELLS, pack, unpack
from ..database.silhouette import popcount_rows as _popcount_rows

DEFAULT_WINDOW = 5


def window_offsets(window: int, frame_ratio: float = 1.0) -> np.ndarray:
    """Capture-frame offsets of eq. 1's window terms: term i (i = -(n//2) .. n//2) compares the database
    neighbour i frames on with the capture frame nearest to that neighbour's time.

    ``frame_ratio`` is the capture's frame rate over the database's (2.4 for 60 fps on a 25 fps database, 1.1988
    for 29.97): neighbour i lies i / database_fps seconds on, which is i * frame_ratio capture frames. Rounded half
    away from zero, so the window stays symmetric. A single-frame window never looks at the rate.
    """
    if window <= 1:
        return np.zeros(1, np.int64)
    half = window // 2
    x = np.arange(-half, half + 1, dtype=np.float64) * float(frame_ratio)
    return (np.sign(x) * np.floor(np.abs(x) + 0.5)).astype(np.int64)


def frame_ratio(capture_fps: float, database_fps: float, window: int) -> float:
    """The capture's frame rate over the database's, for eq. 1's window (1.0 for a single-frame window, which
    compares no times)."""
    if window <= 1:
        return 1.0
    return float(capture_fps) / float(database_fps)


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

    def __init__(self, db: PoseDatabase, chunk: int = 1 << 16, cache_limit_bytes: int = 1 << 30,
                 exhaustive: bool = False):
        from ..database.index import SilhouetteIndex

        self.db = db
        self.chunk = chunk
        self.n_entries = db.n_entries
        self._cache = {} if self.n_entries * GRID_CELLS * 4 <= cache_limit_bytes else None
        self.nonempty = np.asarray(db.bits).any(axis=1)  # entries whose body left the render are never matched
        self.index = SilhouetteIndex.of(db)
        self.exhaustive = exhaustive  # scan every entry even where the database has an index
        # per entry, how many frames its clip has before and after it: whether a window neighbour exists
        pose_frame = np.asarray(db.frame_of_pose).astype(np.int64)
        pose_len = np.asarray(db.clip_n_poses)[np.asarray(db.clip_of_pose)].astype(np.int64)
        self._frames_around = np.repeat(np.stack([pose_frame, pose_len - 1 - pose_frame]), db.n_views,
                                        axis=1).astype(np.int32)  # (before, after) x entries
        self._bits64 = np.ascontiguousarray(np.asarray(db.bits)).view(np.uint64)  # (E, 20) words of the silhouettes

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
                      start: int = 0, halo: int = 0, frame_ratio: float = 1.0) -> np.ndarray:
        """Eq. 1 for every query frame and entry: (T, E'), +inf where no window term is usable.

        ``rows`` cover entries [start - halo, start - halo + rows.shape[1]); the
        result covers the same range less ``halo`` entries at both ends (all of it when halo is 0).
        The database neighbour i frames on pairs with the query frame nearest to its time
        (:func:`window_offsets`: ``i * frame_ratio`` frames on, rounded). A neighbour that does not exist, or whose
        silhouette is empty (the body left the render), is a missing term: its weight is zero, not its error.
        """
        T, width = rows.shape
        first = start - halo
        V = self.db.n_views
        theta = gaussian_weights(window)
        half = window // 2
        offsets = window_offsets(window, frame_ratio)
        entries = np.arange(first, first + width)
        pose = entries // V
        pose_frame = np.asarray(self.db.frame_of_pose)[pose]
        pose_len = np.asarray(self.db.clip_n_poses)[np.asarray(self.db.clip_of_pose)[pose]]
        total = np.zeros((T, width), np.float32)
        weight = np.zeros((T, width), np.float32)
        finite = np.isfinite(rows)
        finite_rows = np.where(finite, rows, 0.0).astype(np.float32)
        for k, i in enumerate(range(-half, half + 1)):
            has_neighbour = (pose_frame + i >= 0) & (pose_frame + i < pose_len)  # (width,)
            t_src = np.arange(T) + offsets[k]
            t_ok = (t_src >= 0) & (t_src < T)
            t_ok[t_ok] &= present[t_src[t_ok]]
            if not t_ok.any():
                continue
            shift = i * V
            # entry e's neighbour is e + shift (same clip and view): slices keep everything vectorised
            lo, hi = max(0, -shift), min(width, width - shift)
            targets = np.nonzero(t_ok)[0]
            mask = has_neighbour[lo:hi].astype(np.float32) * theta[k]
            usable = finite[t_src[targets]][:, lo + shift:hi + shift] * mask
            total[targets, lo:hi] += finite_rows[t_src[targets]][:, lo + shift:hi + shift] * usable
            weight[targets, lo:hi] += usable
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(weight > 0, total / np.maximum(weight, 1e-12), np.inf)
        out[:, ~self.nonempty[first:first + width]] = np.inf
        out[~present] = np.inf
        core = out[:, halo:width - halo] if halo else out
        return core.astype(np.float32)

    def candidates(self, query: Query, window: int = DEFAULT_WINDOW, count: int = 64,
                   block: int = 1 << 17, frame_ratio: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """The ``count`` best entries per query frame under eq. 1: (T, count) indices and costs, best first.

        A database with an index (:mod:`.index`) is searched through it; a small one is scanned in blocks
        (with a halo of window neighbours), so memory stays bounded by T x block whatever its size. Ties
        break on the lower entry index; -1 / +inf pad frames with fewer usable entries.
        """
        if self.index is not None and not self.exhaustive:
            return self._indexed_candidates(query, window, count, frame_ratio)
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
                errors = self._window_padded(padded, query.present, window, start, halo, frame_ratio)
            else:
                errors = np.where(np.isfinite(rows), rows, np.inf)
            idx = np.arange(start, stop)
            m = min(count, stop - start)
            part = np.argpartition(errors, m - 1, axis=1)[:, :m]
            best_idx = np.concatenate([best_idx, idx[part]], axis=1)
            best_cost = np.concatenate([best_cost, np.take_along_axis(errors, part, axis=1)], axis=1)
        return _ranked(best_idx, best_cost, count)

    def _shifted(self, entries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(entries k frames on (same clip and view), whether they exist)."""
        if k == 0:
            return entries, np.ones(entries.shape, bool)
        ok = self._frames_around[int(k > 0), entries] >= abs(k)
        return entries + k * self.db.n_views, ok

    def _indexed_candidates(self, query: Query, window: int, count: int, frame_ratio: float, frame_block: int = 16,
                            rerank: int = 192, union: bool = True, neighbour_shortlist: int = 768,
                            pre_span: int = 3):
        """Eq. 1 over the index's survivors (see :mod:`.index`).

        Candidates of frame t: every window frame's shortlist moved back to t. They are ranked by the windowed
        PCA distance (a cheap stand-in for eq. 1: per term the approximate count of mismatching valid cells, occluded
        cells left out as :class:`~..database.index.SilhouetteIndex` explains, over |P_s|), and the best ``rerank``
        of them get the exact eq. 1. The pre-ranking leaves out the terms more than ``pre_span`` frames from the
        survivor a candidate comes from (the window's far end, for a survivor of one end): their weight is small,
        and over a window of 5 they are two of the nine tables of PCA distances. Frames go ``frame_block`` at a time
        as the rows of padded (frames, candidates) arrays.
        """
        T = len(query.present)
        V = self.db.n_views
        half = window // 2 if window > 1 else 0
        theta = gaussian_weights(window) if window > 1 else np.ones(1)
        offsets = np.arange(-half, half + 1)
        query_offsets = window_offsets(window, frame_ratio)  # capture frames of each window term
        z = self.index.project(query.grids, query.valid)
        hidden = self.index.hidden(query.valid, query.present)  # occlusion terms of partly occluded frames
        offset = self.index.offset(query.grids, query.valid)
        grids, valid = (np.append(pack(a).view(np.uint64), np.zeros((1, GRID_CELLS // 64), np.uint64), axis=0)
                        for a in (query.grids, query.valid))  # frame T: none
        # an occluded frame's best survivors of the PCA distance are re-scored by their exact mismatching valid cells
        lists, survivor_distances = self.index.search(z, query.present, hidden, (self._bits64, grids, valid, offset))
        best_idx = np.full((T, count), -1, np.int64)
        best_cost = np.full((T, count), np.inf, np.float32)
        lengths = np.array([len(s) for s in lists], np.int64)
        if not lengths.any():
            return best_idx, best_cost
        S = int(lengths.max())
        shortlists = np.zeros((T, S), np.int64)  # padded with entry 0, which ``lengths`` masks
        for t, s in enumerate(lists):
            shortlists[t, :len(s)] = s
        # the window terms whose frames' survivors are candidates, and how many of each frame's survivors
        parts = list(enumerate(offsets)) if union else [(half, 0)]
        widths = [S if i == 0 else min(S, neighbour_shortlist) for _, i in parts]
        present = np.flatnonzero(query.present)
        n_valid = np.append(query.valid.reshape(T, GRID_CELLS).sum(axis=1), 0).astype(np.float32)
        frame_ok = np.append(query.present, False) & (n_valid > 0)  # frame T: no query frame

        def window_mean(terms):  # eq. 1's weighted mean of the window terms (k, values, usable); values are 0
            total = weight = None  # where not usable (term_parts)
            for k, e, use in terms:
                if total is None:
                    total, weight = np.zeros(e.shape, np.float32), np.zeros(e.shape, np.float32)
                total += e * theta[k]
                weight += use * theta[k]
            with np.errstate(invalid="ignore", divide="ignore"):
                return np.where(weight > 0, total / np.maximum(weight, 1e-12), np.inf)

        def term_parts(e):  # window_mean's (values, usable) of a term's values; inf or NaN: no term
            use = np.isfinite(e)
            return np.where(use, e, 0.0), use

        def frames_of(rows, k):  # term k's query frames of frames ``rows``, T where there is none
            s = rows + query_offsets[k]
            inside = (s >= 0) & (s < T)
            inside[inside] = query.present[s[inside]]
            return np.where(inside, s, T)

        pre_rank = sum(widths) > rerank
        if pre_rank:
            # Term k of a candidate that is part p's survivor y (of frame t + o_p, moved back by i_p) compares y
            # moved by i_k - i_p with frame s = t + o_k: survivor y of frame s + o_p - o_k. Keyed by those two
            # differences, one table of PCA distances serves every frame's candidates (neighbouring frames share
            # most); +inf where y has no such neighbour, and in row T (no query frame).
            keys = sorted({(query_offsets[p] - query_offsets[k], offsets[k] - i) for k in range(len(offsets))
                           for p, i in parts if abs(offsets[k] - i) <= pre_span})
            key_of = {key: n for n, key in enumerate(keys)}
            # key (0, 0), frame s's own survivors, has the search's distances; the others gather coordinates
            centre = key_of[(0, 0)]
            moved_keys = np.array([n for n in range(len(keys)) if n != centre], np.intp)
            frames_on, moved = np.array(keys)[moved_keys].T
            moved = moved[:, None]
            row_width = (len(keys) + 1) * S
            table = np.full((T + 1, len(keys) + 1, S), np.inf, np.float32)  # the last block: terms left out
            # which neighbours exist, as one flat look-up: (before, after) of entry e at e, E + e
            around = self._frames_around.ravel()
            around_at = np.where(moved > 0, self.n_entries, 0)
            span = np.arange(S)
            for s in present:
                source = s + frames_on
                inside = (source >= 0) & (source < T)
                # only the cells a candidate reads: a survivor (not padding) of a frame inside the sequence, whose
                # neighbour exists; the rest stay +inf, and their coordinates are not gathered
                source = np.where(inside, source, 0)
                y = shortlists[source]
                exists = span < np.where(inside, lengths[source], 0)[:, None]
                exists &= around.take(around_at + y) >= np.abs(moved)
                d = self.index.distances(z[s], (y + moved * V)[exists], hidden[s], offset[s])
                # ~ eq. 1's d_s: the mismatching valid cells over |P_s|
                table[s, moved_keys[np.nonzero(exists)[0]], np.nonzero(exists)[1]] = d / max(n_valid[s], 1.0)
                # (an occluded frame's: its exact count, so eq. 1's d_s itself)
                table[s, centre, :lengths[s]] = (survivor_distances[s] + offset[s]) / max(n_valid[s], 1.0)
            # window_mean's parts once for the table rather than per gathered term: a term of the pre-ranking is
            # then two flat gathers
            table_value, table_usable = term_parts(table.reshape(T + 1, row_width))
            # term k's table column of each candidate column (the parts side by side)
            columns = [np.concatenate([key_of.get((query_offsets[p] - query_offsets[k], offsets[k] - i), len(keys)) * S
                                       + np.arange(width) for (p, i), width in zip(parts, widths)])
                       for k in range(len(offsets))]

        for b0 in range(0, len(present), frame_block):
            rows = present[b0:b0 + frame_block]
            cands, usable = [], []
            for (p, i), width in zip(parts, widths):
                s = rows + query_offsets[p]
                inside = (s >= 0) & (s < T)
                s = np.where(inside, s, 0)
                # the other frames' survivors, best first, moved back to frame t
                back, ok = self._shifted(shortlists[s, :width], -i)
                cands.append(back)
                usable.append(ok & inside[:, None] & (np.arange(width) < lengths[s, None]))
            c, usable = np.concatenate(cands, axis=1), np.concatenate(usable, axis=1)
            # np.unique per row: sorting (entry, column) in one int64 keeps where each candidate came from
            bits = max(1, int(c.shape[1] - 1).bit_length())
            key = np.where(usable, c, self.n_entries) << bits | np.arange(c.shape[1])
            key.sort(axis=1)
            c, order = key >> bits, key & ((1 << bits) - 1)
            first = c < self.n_entries
            first[:, 1:] &= c[:, 1:] != c[:, :-1]
            n = first.sum(axis=1)
            keep = first
            if n.max(initial=0) > rerank:
                # a repeated candidate has the same PCA cost; repeats count once (+inf)
                at = [frames_of(rows, k)[:, None] * row_width + columns[k] for k in range(len(offsets))]  # flat
                approx = window_mean((k, table_value.take(at[k]), table_usable.take(at[k])) for k in range(len(at)))
                approx = np.where(first, np.take_along_axis(approx, order, axis=1), np.inf)
                kth = np.partition(approx, rerank - 1, axis=1)[:, rerank - 1:rerank]
                keep = first & ((approx <= kth) | (n <= rerank)[:, None])
                # ties at the cut: the same partial sort of the same costs as a one-frame argpartition
                for r in np.flatnonzero(keep.sum(axis=1) > rerank):
                    unique = np.flatnonzero(first[r])
                    keep[r] = False
                    keep[r, unique[np.argpartition(approx[r, unique], rerank - 1)[:rerank]]] = True
            c, n = _left_packed(c, keep)
            padding = np.arange(c.shape[1]) >= n[:, None]

            # the (window neighbour, query frame) pairs of every term; neighbouring frames' candidates share most
            terms = []
            for k, i in enumerate(offsets):
                s = frames_of(rows, k)
                fwd, ok = self._shifted(c, i)
                e = np.where(ok, fwd, c)
                terms.append(np.where(ok & frame_ok[s][:, None] & self.nonempty[e], e * (T + 1) + s[:, None], -1))
            pairs, where_from = np.unique(np.stack(terms), return_inverse=True)
            e, s = pairs // (T + 1), pairs % (T + 1)  # pair -1 (no term) is entry -1, frame T
            # the mismatching valid cells as a popcount of the packed bits: an integer, as the dense product of
            # _matrix rows is, so the division by |P_t| gives the very same float32
            x = self._bits64[e]
            x ^= grids[s]
            x &= valid[s]
            mismatched = _popcount_rows(x).astype(np.float32)
            with np.errstate(invalid="ignore", divide="ignore"):
                errors = np.where(pairs >= 0, mismatched / n_valid[s], np.inf)[where_from.reshape(len(terms), *c.shape)]
            cost = window_mean((k, *term_parts(e)) for k, e in enumerate(errors))
            cost[~self.nonempty[c] | padding] = np.inf
            order = np.argsort(cost, axis=1, kind="stable")[:, :count]  # ties on the lower index: rows ascend
            best_idx[rows, :order.shape[1]] = np.take_along_axis(c, order, axis=1)
            best_cost[rows, :order.shape[1]] = np.take_along_axis(cost, order, axis=1)
        best_idx[~np.isfinite(best_cost)] = -1
        return best_idx, best_cost

    def _window_padded(self, padded: np.ndarray, present: np.ndarray, window: int, start: int, halo: int,
                       frame_ratio: float = 1.0) -> np.ndarray:
        """window_errors over a block whose halo may run past the database's ends (those columns are NaN)."""
        first = start - halo
        clip_lo, clip_hi = max(0, first), min(self.n_entries, first + padded.shape[1])
        # evaluate on the in-range part; the window never reads past a clip, so the NaN padding is never used
        inner = self.window_errors(padded[:, clip_lo - first:clip_hi - first], present, window, start=clip_lo, halo=0,
                                   frame_ratio=frame_ratio)
        return inner[:, start - clip_lo:start - clip_lo + (padded.shape[1] - 2 * halo)]


def _left_packed(values: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's kept values moved to its front in order, zero padded: ((rows, most kept), kept per row)."""
    n = keep.sum(axis=1)
    out = np.zeros((len(values), n.max(initial=0)), values.dtype)
    rows = np.nonzero(keep)[0]
    out[rows, np.cumsum(keep, axis=1)[keep] - 1] = values[keep]
    return out, n


def _ranked(idx: np.ndarray, cost: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` best (lowest cost, then lowest index) of candidate rows (T, N); -1 / +inf pad."""
    order = np.lexsort((idx, cost), axis=1)[:, :count]
    idx = np.take_along_axis(idx, order, axis=1)
    cost = np.take_along_axis(cost, order, axis=1)
    idx = np.where(np.isfinite(cost), idx, -1)
    if idx.shape[1] < count:
        pad = count - idx.shape[1]
        idx = np.concatenate([idx, np.full((len(idx), pad), -1, np.int64)], axis=1)
        cost = np.concatenate([cost, np.full((len(cost), pad), np.inf, np.float32)], axis=1)
    return idx, cost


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
