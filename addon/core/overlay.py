"""Overlays to judge a fit at a glance: the skeleton drawn over a camera's footage (the paper's figures 1 and 8)."""
from __future__ import annotations

import numpy as np

from .camera import Camera
from .skeleton import FIT_JOINTS, FIT_SKELETON

LEFT, RIGHT, CENTRE = (0, 220, 255), (255, 60, 200), (255, 255, 0)  # RGB


def draw_skeleton(image: np.ndarray, camera: Camera, joints: np.ndarray, shift=(0.0, 0.0), thickness: int = 2) -> np.ndarray:
    """A copy of ``image`` (RGB) with the 15-joint skeleton projected through ``camera`` (left cyan, right magenta)."""
    import cv2

    out = image.copy()
    uv = camera.project(joints, np.asarray(shift, dtype=np.float64))
    for j in range(1, FIT_SKELETON.n_joints):
        name = FIT_JOINTS[j]
        colour = LEFT if name.startswith("l_") else RIGHT if name.startswith("r_") else CENTRE
        a, b = uv[FIT_SKELETON.parents[j]], uv[j]
        if np.all(np.isfinite([a, b])):
            cv2.line(out, tuple(int(round(v)) for v in a), tuple(int(round(v)) for v in b), colour, thickness, cv2.LINE_AA)
    for j, p in enumerate(uv):
        cv2.circle(out, tuple(int(round(v)) for v in p), thickness, CENTRE, -1, cv2.LINE_AA)
    return out


def crop_around(image: np.ndarray, points: np.ndarray, margin: float = 0.6, scale: int = 3) -> np.ndarray:
    """The region around some pixels, enlarged (players are small in broadcast images)."""
    import cv2

    x0, y0 = points.min(axis=0)
    x1, y1 = points.max(axis=0)
    pad = margin * max(x1 - x0, y1 - y0, 10)
    h, w = image.shape[:2]
    xa, ya = int(max(0, x0 - pad)), int(max(0, y0 - pad))
    xb, yb = int(min(w, x1 + pad)), int(min(h, y1 + pad))
    crop = image[ya:yb, xa:xb]
    return cv2.resize(crop, (crop.shape[1] * scale, crop.shape[0] * scale), interpolation=cv2.INTER_NEAREST)
