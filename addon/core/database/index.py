"""A silhouette index for large pose databases: PCA, clusters, and exact re-ranking of the survivors.

Scanning every entry costs one 1280-long dot product per entry and query frame; at a million entries that is
about 0.1 s per camera-frame. The index keeps, per entry, its silhouette's coordinates in a PCA basis (64
components, float32; databases built before store float16, converted at load) and groups the entries into clusters
by k-means on those coordinates (inverted lists).

A query frame is projected (occluded cells take the database mean, so they add nothing to the cross term), the
``probe`` nearest clusters are opened and their members ranked by PCA distance; the best ``shortlist`` of them
survive. A partly occluded frame's distances leave out the entry's energy in the occluded cells (the occlusion
term, :meth:`SilhouetteIndex.hidden`), as eq. 1 leaves out those cells: without it an entry whose limb lies behind
the occluder is charged for it. Even so the PCA distance ranks an occluded frame's best entries far worse than a
clean frame's (a few hundred to a few thousand among its probed members), so there the best of it get eq. 1's own
count of mismatching valid cells (a popcount of the packed silhouettes) before the shortlist is cut. Eq. 1 sums a
window of frames, and an entry can rank well over a window while no single frame ranks it high, so the candidates
of frame t are the survivors of every frame t + i of the window moved back by i frames (entry - i V, same clip and
view). Those candidates are pre-ranked by the windowed PCA distance and the best of them get the exact windowed
error (:mod:`.matching`), so the ranking among them is exact; what the index can miss is an entry that survives in
no frame of the window, or that the pre-ranking cuts.
``bench/bench_index.py`` measures the recall of the exhaustive top-2 and the time per camera-frame.
"""
from __future__ import annotations

import numpy as np

from .silhouette import GRID_CELLS, popcount_rows, unpack

COMPONENTS = 64
HIDDEN_FLOOR = 0.2  # the occlusion term's factor stops where less than this is left (SilhouetteIndex.hidden)
INDEX_MIN_ENTRIES = 60000  # below this the exhaustive scan is fast enough (about 2 ms per camera-frame)
INDEX_ARRAYS = ("index_mean", "index_basis", "index_coords", "index_centroids", "index_order", "index_offsets",
                "index_position")


def build_index(bits: np.ndarray, components: int = COMPONENTS, clusters: int | None = None, sample: int = 40000,
                iterations: int = 12, seed: int = 0, block: int = 1 << 16) -> dict:
    """The index arrays of bit-packed silhouettes (E, 160): PCA basis, coordinates, clusters as inverted lists."""
    rng = np.random.default_rng(seed)
    E = len(bits)
    nonempty = np.flatnonzero(np.asarray(bits).any(axis=1))
    pick = np.sort(rng.choice(nonempty, size=min(sample, len(nonempty)), replace=False))
    X = unpack(np.asarray(bits)[pick]).reshape(len(pick), GRID_CELLS).astype(np.float32)
    mean = X.mean(axis=0)
    X -= mean
    cov = (X.T @ X) / max(len(X) - 1, 1)
    _vals, vecs = np.linalg.eigh(cov.astype(np.float64))
    basis = np.ascontiguousarray(vecs[:, ::-1][:, :components]).astype(np.float32)  # (1280, k), largest first
    coords = np.zeros((E, components), np.float32)
    for start in range(0, E, block):
        rows = unpack(np.asarray(bits[start:start + block])).reshape(-1, GRID_CELLS).astype(np.float32)
        coords[start:start + len(rows)] = (rows - mean) @ basis
    C = clusters or max(1, int(round(np.sqrt(len(nonempty)))))
    train = coords[pick]
    centroids = train[rng.choice(len(train), size=min(C, len(train)), replace=False)].copy()
    for _ in range(iterations):
        label = _nearest(train, centroids)
        sums = np.zeros_like(centroids)
        np.add.at(sums, label, train)
        counts = np.bincount(label, minlength=len(centroids))
        empty = counts == 0
        centroids[~empty] = sums[~empty] / counts[~empty, None]
        if empty.any():  # restart empty clusters on random training points
            centroids[empty] = train[rng.choice(len(train), size=int(empty.sum()), replace=False)]
    label = np.full(E, -1, np.int64)
    for start in range(0, len(nonempty), block):
        part = nonempty[start:start + block]
        label[part] = _nearest(coords[part], centroids)
    order = np.argsort(label[nonempty], kind="stable")
    members = nonempty[order].astype(np.int32)
    offsets = np.concatenate([[0], np.cumsum(np.bincount(label[nonempty], minlength=len(centroids)))]).astype(np.int64)
    position = np.full(E, -1, np.int32)  # where each entry's coordinates are (-1: an empty entry, not indexed)
    position[members] = np.arange(len(members), dtype=np.int32)
    # coordinates in cluster order, so that a cluster is one contiguous slice (read straight from the file)
    # float32, so that a search memory-maps them as they are (float16 halves the file but costs a conversion per load)
    return {"index_mean": mean.astype(np.float32), "index_basis": basis, "index_coords": coords[members],
            "index_centroids": centroids.astype(np.float32), "index_order": members, "index_offsets": offsets,
            "index_position": position}


def _nearest(points: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    d = (centroids ** 2).sum(axis=1)[None] - 2.0 * points @ centroids.T
    return np.argmin(d, axis=1)


class SilhouetteIndex:
    """Shortlists of database entries per query frame, and PCA distances for the windowed re-ranking (module doc).

    Distances stand for eq. 1's count of mismatching valid cells: with x ~ m + B c (an entry's reconstruction) and
    the query's valid cells V, ``|V (q - m - B c)|^2 = |V (q - m)|^2 - 2 z.c + |c|^2 - |B_O c|^2`` where z is the
    query's projection with its occluded cells O at the mean (:meth:`project`). The last term, the entry's energy in
    the occluded cells, is what a plain PCA distance would wrongly charge it for; :meth:`hidden` factors it per
    frame (``|B_O c|^2 ~ |H^T c|^2``, H of rank <= k) and both :meth:`shortlists` and :meth:`distances` take it off.
    """

    def __init__(self, arrays: dict, probe: int = 24, shortlist: int = 768, pool: int = 8192, rescore: int = 1536):
        self.mean = np.asarray(arrays["index_mean"], np.float32)
        self.basis = np.asarray(arrays["index_basis"], np.float32)
        # (N, k) in cluster order. Stored float32 (databases built since) it is used as it is, memory-mapped; stored
        # float16 (databases built before) it is converted once here, which takes a second at the default size.
        stored = arrays["index_coords"]
        self._coords = np.asarray(stored, np.float32)  # a plain view of the memory map when float32
        self._sq = np.empty(len(stored), np.float32)  # squared norms: 40 ms at the default size, once
        for start in range(0, len(stored), 1 << 16):
            x = self._coords[start:start + (1 << 16)]
            self._sq[start:start + len(x)] = np.einsum("ij,ij->i", x, x)
        self.centroids = np.asarray(arrays["index_centroids"], np.float32)
        self.order = np.asarray(arrays["index_order"], np.int64)
        self.offsets = np.asarray(arrays["index_offsets"], np.int64)
        self.position = np.array(arrays["index_position"], np.int32)  # a copy: tests scramble it
        self.centroid_sq = (self.centroids ** 2).sum(axis=1)
        # 24 rather than 32 clusters find the same exhaustive top-2 at the default size (bench/out/index.md): what the
        # shortlists miss, they miss by the PCA distance's ranking, not in the clusters left unprobed
        self.probe = min(probe, len(self.centroids))
        self.shortlist = shortlist
        # an occluded frame's (about) ``pool`` best by the plain distance are re-scored with the occlusion term, and
        # the (about) ``rescore`` best of those by their exact mismatching valid cells (search's ``exact``): on
        # bench_index's 1,460 hits the PCA distance, even with the occlusion term, ranks most of an occluded frame's
        # missed exhaustive top-2 at a few hundred to a few thousand, and the plain distance beyond 4096
        self.pool = pool
        self.rescore = rescore

    @classmethod
    def of(cls, db, **kwargs) -> "SilhouetteIndex | None":
        """The database's stored index, or None when it has none (small databases are scanned)."""
        if not all(name in db.arrays for name in INDEX_ARRAYS):
            return None
        return cls(db.arrays, **kwargs)

    @property
    def sorted_coords(self) -> np.ndarray:
        """(N, k) float32 PCA coordinates in cluster order."""
        return np.asarray(self._coords)

    def project(self, grids: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(T, k) PCA coordinates of query silhouettes; occluded cells take the database mean."""
        q = grids.reshape(len(grids), GRID_CELLS).astype(np.float32)
        v = valid.reshape(len(grids), GRID_CELLS)
        q = np.where(v, q, self.mean[None])
        return (q - self.mean) @ self.basis

    def hidden(self, valid: np.ndarray, present: np.ndarray | None = None, floor: float = HIDDEN_FLOOR) -> list:
        """Per query frame, None when nothing is occluded (or the frame is not ``present``, or has no valid cell),
        else H (k, r) with ``|H^T c|^2 ~ |B_O c|^2`` (O: the occluded cells): the columns of a pivoted Cholesky
        factor of ``G = B_O^T B_O``, taken while the largest diagonal of what is left is at least ``floor`` (with
        ``floor`` 0, all of G). Each step takes out the component with the most energy left in O, so r is about the
        count of components the occluder hides a good part of. All occluded frames step together, one
        (frames, k, k) update a step: a quarter to a third of the time of the eigendecomposition truncated at the
        same floor that it replaces, with fewer columns (13 against 16 on average through bench_index's occluder,
        which makes the products with H cheaper too) and a coarser hidden energy (3.7 against 0.5 cells off on
        average), for the same recall of the exhaustive top-2."""
        v = valid.reshape(len(valid), GRID_CELLS)
        out = [None] * len(v)
        used = v.any(axis=1) if present is None else v.any(axis=1) & present
        frames = np.flatnonzero(~v.all(axis=1) & used)
        if not len(frames):
            return out
        k = self.basis.shape[1]
        left = np.empty((len(frames), k, k), np.float32)  # G, then what the columns taken so far leave of it
        for n, t in enumerate(frames):
            if (~v[t]).sum() <= GRID_CELLS // 2:
                b = self.basis[~v[t]]
                left[n] = b.T @ b
            else:  # mostly hidden: the complement is the shorter product
                b = self.basis[v[t]]
                left[n] = np.eye(k) - b.T @ b
        factor = np.zeros((len(frames), k, k), np.float32)
        rank = np.zeros(len(frames), np.int64)
        active = np.arange(len(frames))
        for step in range(k):
            diagonal = np.diagonal(left[active], axis1=1, axis2=2)
            pivot = np.argmax(diagonal, axis=1)
            top = diagonal[np.arange(len(active)), pivot]
            go = top >= max(floor, 1e-6)  # a frame that stops here stays stopped: the diagonal only shrinks
            active, pivot, top = active[go], pivot[go], top[go]
            if not len(active):
                break
            column = left[active, :, pivot] / np.sqrt(top)[:, None]
            left[active] -= column[:, :, None] * column[:, None, :]
            factor[active, :, step] = column
            rank[active] += 1
        for n, t in enumerate(frames):
            out[t] = np.ascontiguousarray(factor[n, :, :rank[n]])
        return out

    def offset(self, grids: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(T,) the constant of the distances: |V (q - m)|^2, so that they approximate mismatching valid cells."""
        q = grids.reshape(len(grids), GRID_CELLS).astype(np.float32)
        v = valid.reshape(len(grids), GRID_CELLS)
        return np.where(v, (q - self.mean) ** 2, 0.0).sum(axis=1).astype(np.float32)

    def shortlists(self, z: np.ndarray, present: np.ndarray, hidden: list | None = None) -> list[np.ndarray]:
        """Per query frame (PCA coordinates ``z`` (T, k)), the ``shortlist`` entries nearest among its ``probe``
        nearest clusters, nearest first (empty where absent); ``hidden`` (:meth:`hidden`) adds the occlusion term,
        to the centroids' distances and to about the best ``pool`` members' of an occluded frame. Each probed cluster
        is one matrix product for all the frames that probe it, written into one (frames, probed members) array."""
        return self.search(z, present, hidden)[0]

    def search(self, z: np.ndarray, present: np.ndarray, hidden: list | None = None,
               exact: tuple | None = None) -> tuple[list, list]:
        """(:meth:`shortlists`, their distances): per frame the shortlist's distances as :meth:`distances` gives
        them without the constant, so that the windowed pre-ranking reuses them instead of gathering the same
        coordinates again (a frame's own survivors are a seventh of its pre-ranking's distances).

        ``exact`` (the database's packed silhouettes as (E, 20) uint64 words, the query's packed silhouettes and
        valid cells (T, 20), :meth:`offset`) re-scores about the ``rescore`` best of an occluded frame's pool by
        their exact count of mismatching valid cells, eq. 1's own numerator; the shortlist is then the best of those
        and its distances that count less the offset. On bench_index's 730 camera-frames (half of them occluded)
        that takes the recall of the exhaustive top-2 from 0.977 to 0.990 (with the pool at 8192 rather than 4096:
        at 4096, 0.985), for 0.2-0.3 ms more per camera-frame (about 0.5 ms per occluded one); clean frames are
        as they were."""
        T = len(z)
        hidden = hidden if hidden is not None else [None] * T
        frames = np.flatnonzero(present)
        out = [np.zeros(0, np.int64) for _ in range(T)]
        out_distances = [np.zeros(0, np.float32) for _ in range(T)]
        if not len(frames):
            return out, out_distances
        zf = z[frames]
        d_centroid = self.centroid_sq[None] - 2.0 * zf @ self.centroids.T
        for n, t in enumerate(frames):
            if hidden[t] is not None:
                d_centroid[n] -= np.einsum("ij,ij->i", *(2 * [self.centroids @ hidden[t]]))
        nearest = np.sort(np.argpartition(d_centroid, self.probe - 1, axis=1)[:, :self.probe], axis=1)
        sizes = self.offsets[nearest + 1] - self.offsets[nearest]  # (F, probe)
        ends = np.cumsum(sizes, axis=1)
        starts = ends - sizes
        width = int(ends[:, -1].max())
        # row n: frame n's probed clusters side by side, +inf after them
        dist = np.full((len(frames), width), np.inf, np.float32)
        minus_2z = -2.0 * zf
        pair_cluster = nearest.ravel()
        pair_frame, pair_start = np.repeat(np.arange(len(frames)), self.probe), starts.ravel()
        by_cluster = np.argsort(pair_cluster, kind="stable")
        bounds = np.flatnonzero(np.diff(pair_cluster[by_cluster])) + 1
        for group in np.split(by_cluster, bounds):
            c = pair_cluster[group[0]]
            lo, hi = self.offsets[c], self.offsets[c + 1]
            if hi == lo:
                continue
            rows = pair_frame[group]
            # (n_c, frames probing it): with the cluster as the long side OpenBLAS streams it, a quarter to a third
            # faster than the (frames, n_c) product, which packs it first
            d = self._coords[lo:hi] @ minus_2z[rows].T
            sq = self._sq[lo:hi]  # added while each frame's column is copied out: one pass over the product less
            for j, (n, a) in enumerate(zip(rows.tolist(), pair_start[group].tolist())):
                np.add(d[:, j], sq, out=dist[n, a:a + hi - lo])
        for n, t in enumerate(frames):
            d = dist[n, :ends[n, -1]]
            entries = None
            if hidden[t] is not None:  # the best pool by the plain distance, re-scored with the occlusion term
                cols = _about(d, self.pool)  # in memory order, so that the gather below streams
                pos = self._positions(nearest[n], starts[n], ends[n], cols)
                h = np.take(self._coords, pos, axis=0) @ hidden[t]
                d = d[cols] - np.einsum("ij,ij->i", h, h)
                if exact is not None and self.rescore:
                    # the best of those by the occlusion term, re-scored by their exact mismatching valid cells
                    bits, grids, valid, offset = exact
                    best = _about(d, self.rescore)
                    entries = np.sort(self.order[pos[best]])  # entry order: the gather of their bits streams
                    x = np.take(bits, entries, axis=0)
                    x ^= grids[t]
                    x &= valid[t]
                    d = popcount_rows(x).astype(np.float32) - offset[t]
            else:
                cols = np.arange(len(d))
            keep = _smallest(d, self.shortlist)
            nearest_first = keep[np.argsort(d[keep], kind="stable")]
            if entries is None:
                out[t] = self.order[self._positions(nearest[n], starts[n], ends[n], cols[nearest_first])]
            else:
                out[t] = entries[nearest_first]
            out_distances[t] = d[nearest_first]
        return out, out_distances

    def _positions(self, clusters, starts, ends, cols):
        """Positions (cluster order) of columns ``cols`` of a frame's row of probed clusters."""
        j = np.searchsorted(ends, cols, side="right")
        return self.offsets[clusters[j]] + (cols - starts[j])

    def distances(self, z: np.ndarray, entries: np.ndarray, hidden: np.ndarray | None = None,
                  offset: float | None = None) -> np.ndarray:
        """Squared PCA distances (...) between one query frame's coordinates ``z`` (k,) and ``entries`` (...), with
        its occlusion term ``hidden`` (:meth:`hidden`); the constant is ``offset`` (:meth:`offset`), else |z|^2."""
        pos = self.position[entries]
        safe = np.maximum(pos, 0)
        d = self._plain_or_hidden(z, safe.ravel(), hidden).reshape(pos.shape)
        d += float(z @ z) if offset is None else offset
        return np.where(pos >= 0, d, np.inf)

    def _plain_or_hidden(self, z: np.ndarray, positions: np.ndarray, hidden: np.ndarray | None) -> np.ndarray:
        """|c|^2 - 2 z.c - |H^T c|^2 of the entries at ``positions`` (cluster order, (n,)): one gather of their
        coordinates and one product with [-2 z | H]."""
        c = np.take(self._coords, positions, axis=0)
        if hidden is None or not hidden.shape[1]:
            return self._sq[positions] + c @ (-2.0 * z)
        p = c @ np.concatenate([-2.0 * z[:, None], hidden], axis=1).astype(np.float32)
        return self._sq[positions] + p[:, 0] - np.einsum("ij,ij->i", p[:, 1:], p[:, 1:])


def _about(d: np.ndarray, k: int) -> np.ndarray:
    """Indices, in order, of about the ``k`` smallest values of ``d``: those up to a strided sample's value at rank
    k / stride (the stride k / 64, at most 32: a few per cent more or fewer than k), or exactly the k smallest
    where ``d`` has fewer than 2 k values or the bound keeps less than half or more than twice k (a sample that
    misleads). A pool needs no exact count; the exact selection of 8192 of an occluded frame's ~30,000 probed
    members took ten times as long (235 against 20 us)."""
    below = _below_sampled_bound(d, k, 1.0)
    if below is not None and k // 2 <= len(below) <= 2 * k:
        return below
    return np.sort(_smallest(d, k))


def _below_sampled_bound(d: np.ndarray, k: int, slack: float) -> np.ndarray | None:
    """Indices, in order, of the values of ``d`` up to its strided sample's value at rank ``slack`` k / stride (the
    stride k / 64, at most 32); None where ``d`` has fewer than 2 k values or k is too small for a sample."""
    stride = min(32, k // 64)
    if stride < 2 or len(d) < 2 * k:
        return None
    sample = d[::stride]
    rank = min(len(sample) - 1, int(slack * k / stride))
    return np.flatnonzero(d <= np.partition(sample, rank)[rank])


def _smallest(d: np.ndarray, k: int, slack: float = 1.5) -> np.ndarray:
    """Indices of the ``k`` smallest values of ``d`` (1D; all of them when it has no more), in no order. A strided
    sample's value at rank ``slack`` k / stride bounds them first, so that the exact selection runs on about
    ``slack`` k values. The stride (k / 64, at most 32) puts 96 sample values below the bound where about 64 fall
    below the k-th smallest, four standard deviations of a random sample's count, so that the bound seldom falls
    short (then all of ``d`` is partitioned). A pool of 4096 of about 27,000 took a quarter of the time this way
    that it took with a bound at 2k values."""
    n = len(d)
    if n <= k:
        return np.arange(n)
    below = _below_sampled_bound(d, k, slack)
    if below is not None and len(below) >= k:
        return below[np.argpartition(d[below], k - 1)[:k]]
    return np.argpartition(d, k - 1)[:k]
