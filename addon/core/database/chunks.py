"""A build's work folder: one chunk per clip, the clip's kept poses as database entries, and the build's lock.

A chunk holds, for the kept frames of a clip and of its mirror, every view's bit-packed silhouette and 2D joints
(grid coordinates), the capture-format joints and the frame numbers. Chunks are written atomically, so an
interrupted build keeps the finished ones and a damaged one is rendered again.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..errors import DatabaseError
from ..skeleton import FIT_JOINTS, FIT_SKELETON
from .silhouette import PACKED_BYTES, fit_many_to_grid, pack

CHUNK_KEYS = ("bits", "joints2d", "mirror_bits", "mirror_joints2d", "fit", "mirror_fit", "frames", "mirror_frames")


def pose_entries(masks: np.ndarray, uv: np.ndarray, width: int, flip: bool) -> tuple[np.ndarray, np.ndarray]:
    """(bits (V, PACKED_BYTES), joints2d (V, 15, 2)) of one pose: ``masks`` (V, H, W) its rendered views, ``uv``
    (V, 15, 2) its joints' pixels in them (:meth:`~.build_plan.ViewRig.project`); flipped left to right for a
    mirrored pose. A view the body left is an empty entry, never matched."""
    if flip:
        masks = masks[:, :, ::-1]
        uv = uv[:, FIT_SKELETON.mirror].copy()
        uv[..., 0] = width - 1 - uv[..., 0]
    grids, origins, scales, present = fit_many_to_grid(masks)
    joints2d = ((uv + 0.5 - origins[:, None]) / scales[:, None]).astype(np.float32)  # GridFit.image_to_grid
    joints2d[~present] = np.nan
    return pack(grids), joints2d


def empty_chunk(n_views: int) -> dict:
    """The chunk of a clip of which nothing is kept."""
    V = n_views
    return {"bits": np.zeros((0, V, PACKED_BYTES), np.uint8), "mirror_bits": np.zeros((0, V, PACKED_BYTES), np.uint8),
            "joints2d": np.zeros((0, V, len(FIT_JOINTS), 2), np.float32),
            "mirror_joints2d": np.zeros((0, V, len(FIT_JOINTS), 2), np.float32),
            "fit": np.zeros((0, len(FIT_JOINTS), 3), np.float32), "mirror_fit": np.zeros((0, len(FIT_JOINTS), 3), np.float32),
            "frames": np.zeros(0, np.int64), "mirror_frames": np.zeros(0, np.int64)}


def make_chunk(rows: dict[str, list], n_views: int, fit: np.ndarray, mirror_fit: np.ndarray, keep: np.ndarray,
               keep_mirror: np.ndarray) -> dict:
    """A clip's chunk: ``rows`` holds per kept frame (in order) the :func:`pose_entries` of the pose ("bits",
    "joints2d") and of its mirror ("mirror_bits", "mirror_joints2d"); ``fit`` and ``mirror_fit`` (F, 15, 3) are
    every frame's joints, ``keep`` and ``keep_mirror`` (F,) which frames are kept."""
    chunk = empty_chunk(n_views)
    for key in ("bits", "joints2d", "mirror_bits", "mirror_joints2d"):
        if rows[key]:
            chunk[key] = np.stack(rows[key])
    chunk["fit"] = fit[keep].astype(np.float32)
    chunk["mirror_fit"] = mirror_fit[keep_mirror].astype(np.float32)
    chunk["frames"] = np.flatnonzero(keep)
    chunk["mirror_frames"] = np.flatnonzero(keep_mirror)
    return chunk


def read_chunk(path: Path) -> dict | None:
    """A finished chunk, or None when it is missing or damaged (then it is rendered again)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            chunk = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError):  # a truncated or zero-byte file
        return None
    return chunk if all(k in chunk for k in CHUNK_KEYS) else None


def write_chunk(path: Path, chunk: dict) -> None:
    tmp = path.with_suffix(".partial.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **chunk)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def lock_work_folder(work: Path, out: Path):
    """Hold an exclusive lock on the work folder: two builds of one database would overwrite each other's chunks.
    Returns the open lock file; closing it releases the lock."""
    handle = open(work / ".lock", "w")
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks here; builds there are rarely concurrent
        return handle
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise DatabaseError(f"another build of {out} is running (lock {work / '.lock'}); wait for it or stop it") from None
    return handle
