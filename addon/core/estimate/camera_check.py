"""Cameras that disagree with each other, found from what the initial stage triangulated.

Each camera's 2D joints (the matched silhouette's) should land, after its camera shift, near where the player's
triangulated joints project. Silhouette matching on the 40x32 grid and a loose calibration leave them a few percent
of the player's size apart; a camera whose pose or lens is wrong leaves them far apart in every frame, or sees the
triangulated player beside its image although its masks show the player in it.

The camera to blame is the one without which the others agree (three or more cameras). Two cameras, or three whose
error lies along their epipolar lines (then any two of them agree), cannot say which one is wrong: the warning names
every camera that disagrees, the largest disagreement first. The check warns and does not stop the fit, and the
warning says which calibration to fix. A camera that has the player behind it is beyond warning: the capture is
refused (:func:`check_in_front`).
"""
from __future__ import annotations

import numpy as np

from ..capture.format import Capture
from ..errors import SpacetimeError
from .initial import InitialResult, InitialSettings, lift

# Residuals are in units of the player's size in that camera (its 2D joints' extent), as a median over the frames
# that camera sees the player in: what the silhouettes allow is a share of the player, whatever the camera. Measured
# per camera: 0.005-0.022 on the shipped and development captures with their loose calibrations, 0.011-0.03 on
# synthetic lab captures, 0.032-0.038 on the real lab's. One broadcast camera turned (about its x axis) by 1 degree
# more than its loose calibration: 0.09-0.12 (the format tolerates about 1 degree), 2 degrees 0.44-0.53, 5 degrees
# 1.7-1.8. A camera 3 m away turned by 5 degrees moves the player by less of its size (0.075): not warned.
MAX_RESIDUAL = 0.2
AGREE = 0.5 * MAX_RESIDUAL  # the other cameras agree without the one to blame
MIN_FRAMES = 3  # fewer frames seen by a camera say too little about it
# The triangulated pelvis, projected with the camera's shift, beside the image by more than this share of the
# player's size, in most of the camera's frames: the camera cannot be seeing the player where its masks say.
BESIDE_MARGIN = 0.5


def camera_warnings(capture: Capture, init: InitialResult) -> list[str]:
    """Warnings (one line each) naming the cameras that disagree with the others about ``init``'s player."""
    residual = {name: float(np.median(r)) for name, r in camera_residuals(capture, init).items() if len(r) >= MIN_FRAMES}
    beside = beside_the_image(capture, init)
    bad = sorted((n for n in residual if residual[n] > MAX_RESIDUAL or n in beside), key=residual.get, reverse=True)
    if not bad:
        return []
    allowed = f"the silhouettes allow about {MAX_RESIDUAL:.0%}"
    blamed = to_blame(capture, init) if len(residual) >= 3 else None
    if blamed is not None:
        reason = (f"it sees player {init.player} triangulated beside its image in {beside[blamed]:.0%} of the frames "
                  f"its masks show the player in" if blamed in beside else
                  f"player {init.player}'s joints in it lie {residual[blamed]:.0%} of the player's size from where "
                  f"the triangulation puts them (median over its frames; {allowed})")
        return [f"camera {blamed!r} of {capture.root} disagrees with the other cameras: {reason}, and without it the "
                f"others agree: check its calibration (R, t, K)"]
    listed = ", ".join(f"{n!r} ({residual[n]:.0%}{', beside its image' if n in beside else ''})" for n in bad)
    return [f"cameras {listed} of {capture.root} disagree with each other about player {init.player}: its joints lie "
            f"that share of the player's size from where the triangulation puts them (median over the frames; "
            f"{allowed}) and no one camera explains it: check their calibrations (R, t, K), the largest first"]


def _size(uv: np.ndarray) -> np.ndarray:
    """(...) the player's size in the image: the larger side of its 2D joints' box (pixels)."""
    return np.maximum(np.ptp(uv, axis=-2).max(axis=-1), 1.0)


def _residual(camera, points: np.ndarray, shift: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N,) mean distance of 2D joints uv (N, 15, 2) from points (N, 15, 3) projected with shifts (N, 2), over the
    player's size."""
    return np.linalg.norm(camera.project(points, shift[:, None, :]) - uv, axis=-1).mean(axis=-1) / _size(uv)


def camera_residuals(capture: Capture, init: InitialResult) -> dict[str, np.ndarray]:
    """{camera: (frames it sees the player in,) its residual against the triangulated joints}."""
    out = {}
    for c, name in enumerate(init.cameras):
        seen = init.entries[:, c] >= 0
        out[name] = _residual(capture.camera(name), init.positions[seen], init.shifts[seen, c], init.joints2d[seen, c])
    return out


def beside_the_image(capture: Capture, init: InitialResult) -> dict[str, float]:
    """{camera: share of its frames} for cameras that see the triangulated pelvis beside their image in most of the
    frames their masks show the player in."""
    out = {}
    for c, name in enumerate(init.cameras):
        seen = init.entries[:, c] >= 0
        if seen.sum() < MIN_FRAMES:
            continue
        cam = capture.camera(name)
        uv = cam.project(init.positions[seen, 0], init.shifts[seen, c])
        margin = BESIDE_MARGIN * _size(init.joints2d[seen, c])
        outside = (uv[:, 0] < -margin) | (uv[:, 0] > cam.width + margin) \
            | (uv[:, 1] < -margin) | (uv[:, 1] > cam.height + margin)
        if outside.mean() > 0.5:
            out[name] = float(outside.mean())
    return out


def agreement_without(capture: Capture, init: InitialResult, drop: int) -> float | None:
    """The median residual of the other cameras, triangulated again without camera ``drop``, over the frames that
    camera and two others see the player in (None: fewer than MIN_FRAMES such frames)."""
    cams = [capture.camera(n) for n in init.cameras]
    rest = [c for c in range(len(cams)) if c != drop]
    seen = init.entries >= 0
    frames = np.flatnonzero(seen[:, drop] & (seen[:, rest].sum(axis=1) >= 2))
    if len(frames) < MIN_FRAMES:
        return None
    residuals = []
    for subset in sorted({tuple(c for c in rest if seen[f, c]) for f in frames}):
        rows = frames[np.all(seen[frames][:, rest] == np.isin(rest, subset), axis=1)]
        uv = init.joints2d[rows][:, list(subset)]
        try:
            X, shifts, _error = lift([cams[c] for c in subset], uv, _size(uv).mean(axis=0), InitialSettings())
        except np.linalg.LinAlgError:  # cameras on one line of sight cannot agree on a point
            residuals.append(np.full(len(rows), np.inf))
            continue
        residuals += [_residual(cams[c], X, shifts[:, k], uv[:, k]) for k, c in enumerate(subset)]
    return float(np.median(np.concatenate(residuals)))


def to_blame(capture: Capture, init: InitialResult) -> str | None:
    """The one camera without which the other cameras agree, else None."""
    agree = [name for c, name in enumerate(init.cameras)
             if (r := agreement_without(capture, init, c)) is not None and r <= AGREE]
    return agree[0] if len(agree) == 1 else None


def check_in_front(capture: Capture, init: InitialResult) -> None:
    """A calibration that puts the fitted player behind a camera that sees it is wrong (a flipped R, a sign of t)."""
    pelvis = init.positions[:, 0]
    for c, name in enumerate(init.cameras):
        seen = init.entries[:, c] >= 0
        if not seen.any():
            continue
        _uv, depth = capture.camera(name).project_with_depth(pelvis[seen])
        if np.median(depth) <= 0:
            raise SpacetimeError(f"camera {name!r} of {capture.root}: player {init.player} lies behind it, so its "
                                 f"R and t cannot be right (R maps world to camera, x right, y down, z forward)")
