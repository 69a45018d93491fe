"""Silhouettes on the paper's raster: a 40 (high) x 32 (wide) grid fitted to the bounding box, bit-packed.

The database and the queries go through the same :func:`fit_to_grid`, so a
silhouette and its 2D joints map between image and grid the same way. The
bounding box is scaled uniformly (the aspect of the silhouette is kept) to fit
the grid, centred; each cell is the area-average of the pixels it covers,
thresholded at one half. A cell is "possibly occluded" if any occluder pixel
falls in it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRID_H, GRID_W = 40, 32
GRID_CELLS = GRID_H * GRID_W
PACKED_BYTES = GRID_CELLS // 8
_M1, _M2, _M4, _M8, _H0001 = (np.uint64(m) for m in (0x5555555555555555, 0x3333333333333333,
                                                     0x0F0F0F0F0F0F0F0F, 0x00FF00FF00FF00FF, 0x0001000100010001))


@dataclass
class GridFit:
    """Image pixel (centre convention) = origin + grid * scale - 0.5, per axis; grid cell (r, c) centre = (c + .5, r + .5)."""

    origin: np.ndarray  # (2,) image x, y (pixel-edge coordinates) of the grid's top-left corner
    scale: np.ndarray  # (2,) pixels per grid unit in x, y

    def grid_to_image(self, g: np.ndarray) -> np.ndarray:
        return self.origin + np.asarray(g) * self.scale - 0.5

    def image_to_grid(self, uv: np.ndarray) -> np.ndarray:
        return (np.asarray(uv) + 0.5 - self.origin) / self.scale


def bounding_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) inclusive pixel bounds of a boolean mask, or None if empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def grid_boxes(x0, y0, x1, y1) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ox, oy, crop_w, crop_h) integer arrays: the crop each inclusive bounding box (any shape) is fitted into, its
    aspect kept and centred, that the grid divides into 40 x 32 cells."""
    x0, y0, x1, y1 = (np.asarray(v, np.int64) for v in (x0, y0, x1, y1))
    s = np.maximum((y1 - y0 + 1) / GRID_H, (x1 - x0 + 1) / GRID_W)
    crop_w = np.maximum(1, np.ceil(GRID_W * s).astype(np.int64))
    crop_h = np.maximum(1, np.ceil(GRID_H * s).astype(np.int64))
    ox = np.floor((x0 + x1 + 1) / 2.0 - crop_w / 2.0).astype(np.int64)
    oy = np.floor((y0 + y1 + 1) / 2.0 - crop_h / 2.0).astype(np.int64)
    return ox, oy, crop_w, crop_h


def _cells(image: np.ndarray, ox: int, oy: int, crop_w: int, crop_h: int, threshold: float) -> np.ndarray:
    """(40, 32) bool: the crop's area-averaged cells above ``threshold``."""
    import cv2

    crop = _crop(image, ox, oy, crop_w, crop_h).astype(np.float32)
    return cv2.resize(crop, (GRID_W, GRID_H), interpolation=cv2.INTER_AREA) > threshold


def fit_to_grid(mask: np.ndarray, occluders: np.ndarray | None = None, bbox=None):
    """(silhouette grid (40, 32) bool, occluded grid (40, 32) bool, GridFit), or None for an empty mask."""
    bbox = bbox or bounding_box(mask)
    if bbox is None:
        return None
    ox, oy, crop_w, crop_h = (int(v) for v in grid_boxes(*bbox))
    fit = GridFit(np.array([ox, oy], dtype=np.float64), np.array([crop_w / GRID_W, crop_h / GRID_H]))
    grid = _cells(mask, ox, oy, crop_w, crop_h, 0.5)
    occluded = _cells(occluders, ox, oy, crop_w, crop_h, 1e-6) if occluders is not None else np.zeros_like(grid)
    return grid, occluded, fit


def fit_many_to_grid(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`fit_to_grid` of many masks (N, H, W) at once, the same cells: (grids (N, 40, 32) bool, origins (N, 2),
    scales (N, 2) as :class:`GridFit` holds them, present (N,) bool; an empty mask gets an empty grid)."""
    masks = np.asarray(masks, bool)
    N, H, W = masks.shape
    rows, cols = masks.any(axis=2), masks.any(axis=1)
    present = rows.any(axis=1)
    y0, y1 = rows.argmax(axis=1), H - 1 - rows[:, ::-1].argmax(axis=1)
    x0, x1 = cols.argmax(axis=1), W - 1 - cols[:, ::-1].argmax(axis=1)
    ox, oy, crop_w, crop_h = grid_boxes(x0, y0, x1, y1)
    grids = np.zeros((N, GRID_H, GRID_W), bool)
    for n in np.flatnonzero(present):
        grids[n] = _cells(masks[n], int(ox[n]), int(oy[n]), int(crop_w[n]), int(crop_h[n]), 0.5)
    origins = np.stack([ox, oy], axis=1).astype(np.float64)
    scales = np.stack([crop_w / GRID_W, crop_h / GRID_H], axis=1)
    return grids, origins, scales, present


def _crop(image: np.ndarray, x: int, y: int, w: int, h: int) -> np.ndarray:
    """image[y:y+h, x:x+w] with zero padding outside."""
    out = np.zeros((h, w), dtype=image.dtype)
    H, W = image.shape
    sx0, sy0 = max(0, x), max(0, y)
    sx1, sy1 = min(W, x + w), min(H, y + h)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y:sy1 - y, sx0 - x:sx1 - x] = image[sy0:sy1, sx0:sx1]
    return out


def pack(grids: np.ndarray) -> np.ndarray:
    """(..., 40, 32) bool -> (..., 160) uint8."""
    grids = np.asarray(grids, dtype=bool)
    return np.packbits(grids.reshape(grids.shape[:-2] + (GRID_CELLS,)), axis=-1)


def unpack(bits: np.ndarray) -> np.ndarray:
    """(..., 160) uint8 -> (..., 40, 32) bool."""
    bits = np.asarray(bits, dtype=np.uint8)
    return np.unpackbits(bits, axis=-1).reshape(bits.shape[:-1] + (GRID_H, GRID_W)).astype(bool)


def popcount_rows(x: np.ndarray) -> np.ndarray:
    """Set bits of each row of a uint64 array (rows of at most 31 words), overwriting it (numpy 1.x has no
    bitwise_count). The SWAR steps run in place, to each word's byte counts (at most 8 each); those are summed over
    the row first (at most 8 x 31 < 256 per byte lane), so that the steps that add a word's bytes up run once a row
    instead of once a word."""
    t = np.empty_like(x)
    np.right_shift(x, np.uint64(1), out=t)
    t &= _M1
    x -= t
    np.right_shift(x, np.uint64(2), out=t)
    t &= _M2
    x &= _M2
    x += t
    np.right_shift(x, np.uint64(4), out=t)
    x += t
    x &= _M4
    b = x.sum(axis=-1, dtype=np.uint64)  # per byte lane the row's count there, < 256
    b = (b & _M8) + ((b >> np.uint64(8)) & _M8)  # four 16-bit lanes, each < 512
    return (b * _H0001) >> np.uint64(48)
