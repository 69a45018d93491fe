"""Overlays to judge a fit at a glance: the skeleton drawn over a camera's footage (the paper's figures 1 and 8)."""
from __future__ import annotations

import numpy as np

from ..capture.camera import Camera
from ..skeleton import FIT_JOINTS, FIT_SKELETON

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


def camera_shift(track, camera_names: list[str], camera: int, index: int) -> np.ndarray:
    """The 2D shift (px) the fit found for one camera and fitted frame, which absorbs calibration error: the final
    stage's, else the initial stage's, else none."""
    final = track.extra.get("final", {}).get("shifts") if isinstance(track.extra.get("final"), dict) else None
    try:
        if final is not None:
            s = np.asarray(final, dtype=np.float64)
            if s.shape == (len(track.frames), len(camera_names), 2):
                return s[index, camera]
        initial = track.extra.get("initial", {}).get("cameras", {}).get(camera_names[camera], {}).get("shifts")
        if initial is not None:
            s = np.asarray(initial, dtype=np.float64)
            if s.shape == (len(track.frames), 2):
                return s[index]
    except (AttributeError, TypeError, ValueError):
        pass
    return np.zeros(2)


def draw_legend(image: np.ndarray, lines: list[tuple[str, tuple]]) -> np.ndarray:
    """Coloured lines of text in the top-left corner, on a dark box."""
    import cv2

    out = image
    scale = max(0.5, image.shape[0] / 1400)
    height = int(22 * scale) + 4
    width = int(max(len(t) for t, _c in lines) * 10 * scale) + 16
    box = out[4:4 + height * len(lines) + 8, 4:4 + width]
    box[:] = (box * 0.35).astype(out.dtype)
    for i, (text, colour) in enumerate(lines):
        cv2.putText(out, text, (12, 4 + height * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, colour, 1, cv2.LINE_AA)
    return out


def mask_as_image(labels: np.ndarray) -> np.ndarray:
    """A label mask drawn as an RGB image: players light grey, unknown foreground dark grey."""
    from ..capture.format import UNKNOWN_LABEL

    out = np.full(labels.shape + (3,), 30, np.uint8)
    top = UNKNOWN_LABEL if labels.dtype == np.uint16 else 255
    out[(labels > 0) & (labels != top)] = 200
    out[labels == top] = 90
    return out


def write_overlays(capture, joints, out, frames=None, crop: bool = False, progress=None) -> list:
    """``out/<camera>/<frame>.png`` for each camera and frame: the fitted skeletons of every player over the
    footage (or the masks where there is none), through the camera shifts of the fit, with a legend. Returns the
    files written."""
    import cv2
    from pathlib import Path

    from .. import atomic
    from ..capture.format import frame_name
    from ..errors import SpacetimeError

    out = Path(out)
    wanted = list(capture.frames) if frames is None else list(frames)
    outside = [f for f in wanted if f not in capture.frames]
    if outside:
        raise SpacetimeError(f"--frames: frame {outside[0]} is outside the capture's {capture.frame_start}-{capture.frame_end}")
    names = capture.camera_names
    written = []
    total = len(wanted) * len(names)
    for c, cam in enumerate(capture.cameras):
        for n, frame in enumerate(wanted):
            image = capture.read_footage(cam.name, frame)
            source = "footage"
            if image is None:
                image = mask_as_image(capture.read_mask(cam.name, frame))
                source = "masks"
            points = []
            for pid, track in sorted(joints.players.items()):
                hit = np.flatnonzero(track.frames == frame)
                if not len(hit):
                    continue
                pose = track.positions[hit[0]]
                shift = camera_shift(track, names, c, int(hit[0]))
                image = draw_skeleton(image, cam, pose, shift)
                uv = cam.project(pose, shift)
                points.append(uv)
                head = uv[2]
                if np.all(np.isfinite(head)):
                    cv2.putText(image, str(pid), (int(head[0]) + 6, int(head[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                                CENTRE, 1, cv2.LINE_AA)
            if crop and points:
                image = crop_around(image, np.concatenate(points))
            draw_legend(image, [(f"{cam.name} frame {frame} ({source})", (255, 255, 255)),
                                ("left", LEFT), ("right", RIGHT)])
            ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            if not ok:
                raise SpacetimeError("could not encode an overlay image")
            path = out / cam.name / f"{frame_name(frame)}"
            atomic.write_bytes(path, data.tobytes())
            written.append(path)
            if progress:
                progress(c * len(wanted) + n + 1, total)
    return written


def skeleton_segments(joints, frame: int) -> dict[tuple, np.ndarray]:
    """The bones of every player fitted at ``frame``, in world coordinates, grouped by colour (left cyan, right
    magenta, centre yellow): {colour: (2N, 3) line endpoints}. What the viewport overlay draws."""
    out: dict[tuple, list] = {}
    for _pid, track in joints.players.items():
        hit = np.flatnonzero(track.frames == frame)
        if not len(hit):
            continue
        pose = track.positions[hit[0]]
        for j in range(1, FIT_SKELETON.n_joints):
            name = FIT_JOINTS[j]
            colour = LEFT if name.startswith("l_") else RIGHT if name.startswith("r_") else CENTRE
            out.setdefault(colour, []).extend([pose[FIT_SKELETON.parents[j]], pose[j]])
    return {c: np.asarray(v, dtype=np.float64) for c, v in out.items()}


def skeleton_segments_2d(joints, frame: int, camera, camera_names: list[str]) -> dict[tuple, np.ndarray]:
    """Like :func:`skeleton_segments`, in ``camera``'s image pixels and through the camera shifts the fit found
    for it (which absorb calibration error): {colour: (2N, 2) line endpoints}."""
    out: dict[tuple, list] = {}
    index = camera_names.index(camera.name) if camera.name in camera_names else None
    for _pid, track in joints.players.items():
        hit = np.flatnonzero(track.frames == frame)
        if not len(hit):
            continue
        shift = camera_shift(track, camera_names, index, int(hit[0])) if index is not None else np.zeros(2)
        uv, depth = camera.project_with_depth(track.positions[hit[0]])
        uv = uv + shift
        for j in range(1, FIT_SKELETON.n_joints):
            p = FIT_SKELETON.parents[j]
            if depth[j] <= 0 or depth[p] <= 0:
                continue
            name = FIT_JOINTS[j]
            colour = LEFT if name.startswith("l_") else RIGHT if name.startswith("r_") else CENTRE
            out.setdefault(colour, []).extend([uv[p], uv[j]])
    return {c: np.asarray(v, dtype=np.float64) for c, v in out.items()}


def image_to_frame(uv: np.ndarray, top_left, top_right, bottom_left, width: int, height: int) -> np.ndarray:
    """Image pixels (pixel (0, 0) is the centre of the top-left pixel) to points of the camera's frame drawn with
    those corners anywhere, e.g. a viewport's camera frame in region pixels."""
    tl, tr, bl = (np.asarray(c, dtype=np.float64) for c in (top_left, top_right, bottom_left))
    uv = np.asarray(uv, dtype=np.float64)
    a = (uv[..., :1] + 0.5) / width
    b = (uv[..., 1:2] + 0.5) / height
    return tl + a * (tr - tl) + b * (bl - tl)
