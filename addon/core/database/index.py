"""A silhouette index for large pose databases: PCA, clusters, and exact re-ranking of the survivors.

Scanning every entry costs one 1280-long dot product per entry and query frame; at a million entries that is
about 0.1 s per camera-frame. The index keeps, per entry, its silhouette's coordinates in a PCA basis (64
components, float16) and groups the entries into clusters by k-means on those coordinates (inverted lists).

A query frame is projected (occluded cells take the database mean, so they add nothing to the distance), the
``probe`` nearest clusters are opened and their members ranked by PCA distance; the best ``shortlist`` of them
survive. Eq. 1 sums a window of frames, and an entry can rank well over a window while no single frame ranks it
high, so the candidates of frame t are the survivors of every frame t + i of the window moved back by i frames
(entry - i V, same clip and view). Those candidates get the exact windowed error (:mod:`.matching`), so the
ranking among them is exact; what the index can miss is an entry that survives in no frame of the window.
``bench/bench_matching.py`` measures the recall of the exhaustive top-2 and the time per camera-frame.
"""
from __future__ import annotations

import numpy as np

from .silhouette import GRID_CELLS, unpack

COMPONENTS = 64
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
    return {"index_mean": mean.astype(np.float32), "index_basis": basis, "index_coords": coords[members].astype(np.float16),
            "index_centroids": centroids.astype(np.float32), "index_order": members, "index_offsets": offsets,
            "index_position": position}


def _nearest(points: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    d = (centroids ** 2).sum(axis=1)[None] - 2.0 * points @ centroids.T
    return np.argmin(d, axis=1)


class SilhouetteIndex:
    """Shortlists of database entries per query frame (see the module doc)."""

    def __init__(self, arrays: dict, probe: int = 32, shortlist: int = 768):
        self.mean = np.asarray(arrays["index_mean"], np.float32)
        self.basis = np.asarray(arrays["index_basis"], np.float32)
        # (N, k) in cluster order: stored as float16, computed on as float32 (one sequential conversion)
        self.sorted_coords = np.asarray(arrays["index_coords"], np.float32)
        self.sorted_sq = (self.sorted_coords ** 2).sum(axis=1)
        self.centroids = np.asarray(arrays["index_centroids"], np.float32)
        self.order = np.asarray(arrays["index_order"], np.int64)
        self.offsets = np.asarray(arrays["index_offsets"], np.int64)
        self.position = np.asarray(arrays["index_position"], np.int64)
        self.centroid_sq = (self.centroids ** 2).sum(axis=1)
        self.probe = min(probe, len(self.centroids))
        self.shortlist = shortlist

    @classmethod
    def of(cls, db, **kwargs) -> "SilhouetteIndex | None":
        """The database's stored index, or None when it has none (small databases are scanned)."""
        if not all(name in db.arrays for name in INDEX_ARRAYS):
            return None
        return cls(db.arrays, **kwargs)

    def project(self, grids: np.ndarray, valid: np.ndarray) -> np.ndarray:
        """(T, k) PCA coordinates of query silhouettes; occluded cells take the database mean."""
        q = grids.reshape(len(grids), GRID_CELLS).astype(np.float32)
        v = valid.reshape(len(grids), GRID_CELLS)
        q = np.where(v, q, self.mean[None])
        return (q - self.mean) @ self.basis

    def shortlists(self, z: np.ndarray, present: np.ndarray) -> list[np.ndarray]:
        """Per query frame (PCA coordinates ``z`` (T, k)), the ``shortlist`` entries nearest in PCA space among
        its ``probe`` nearest clusters, nearest first (empty where absent). Each probed cluster is one matrix product for all
        the frames that probe it."""
        T = len(z)
        d_centroid = self.centroid_sq[None] - 2.0 * z @ self.centroids.T
        nearest = np.argpartition(d_centroid, self.probe - 1, axis=1)[:, :self.probe]
        frames = np.repeat(np.arange(T), self.probe)
        clusters = nearest.ravel()
        use = present[frames]
        frames, clusters = frames[use], clusters[use]
        by_cluster = np.argsort(clusters, kind="stable")
        frames, clusters = frames[by_cluster], clusters[by_cluster]
        bounds = np.flatnonzero(np.diff(clusters)) + 1
        dists = [[] for _ in range(T)]
        ids = [[] for _ in range(T)]
        for part in np.split(np.arange(len(clusters)), bounds):
            if not len(part):
                continue
            c = clusters[part[0]]
            lo, hi = self.offsets[c], self.offsets[c + 1]
            if hi == lo:
                continue
            ts = frames[part]
            d = self.sorted_sq[lo:hi, None] - 2.0 * self.sorted_coords[lo:hi] @ z[ts].T  # (n_c, len(ts))
            for j, t in enumerate(ts):
                dists[t].append(d[:, j])
                ids[t].append(np.arange(lo, hi))
        out = []
        for t in range(T):
            if not dists[t]:
                out.append(np.zeros(0, np.int64))
                continue
            d, pos = np.concatenate(dists[t]), np.concatenate(ids[t])
            if len(d) > self.shortlist:
                keep = np.argpartition(d, self.shortlist - 1)[:self.shortlist]
                d, pos = d[keep], pos[keep]
            out.append(self.order[pos[np.argsort(d, kind="stable")]])  # best first
        return out

    def distances(self, z: np.ndarray, entries: np.ndarray) -> np.ndarray:
        """Squared PCA distances (..., ) between query coordinates ``z`` (..., k) and ``entries`` (...)."""
        pos = self.position[entries]
        safe = np.maximum(pos, 0)
        d = self.sorted_sq[safe] - 2.0 * np.einsum("...k,...k->...", self.sorted_coords[safe], z) + np.einsum("...k,...k->...", z, z)
        return np.where(pos >= 0, d, np.inf)


