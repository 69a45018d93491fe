"""Articulated billboards (Germann et al., Eurographics 2010) from fitted players: segmentation, quads, export.

Per player, camera and frame:

* Segmentation: the per-part label image of the fitted pose (the template
  skinned and splatted, :mod:`.consistency`) intersected with the real mask;
  mask pixels the render missed take the nearest part. Parts: torso, head,
  upper and lower arms and legs, hands and feet.
* Quads: per part, a plane through its bone, turned about the bone axis to face
  the camera, sized to cover the part's pixels: every pixel of the part is cast
  onto the plane and the quad spans them along and across the bone.

Export layout (``export``)::

    <out>/index.json                       format "spacetime-billboards/1", cameras, players, frames
    <out>/<player>/<frame>/<camera>.png    RGBA crop: the footage, alpha = the player's mask
    <out>/<player>/<frame>/<camera>_parts.png   uint8 part labels of the crop (0 = not the player)

index.json gives, per player, frame and camera, the crop's placement (x0, y0, width, height in the full image),
the camera shift used, and per part its label value, its bone (two joints) and its quad: four 3D corners in world
metres (Z up), in the order bone start - left, bone start - right, bone end - right, bone end - left, plus texture
coordinates of those corners in the crop (pixels). An outside renderer draws each quad textured from the crop,
alpha = crop alpha where the part label matches.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from .. import atomic, body_parts
from ..capture.camera import Camera
from ..capture.format import Capture, player_silhouette
from ..estimate.consistency import posed_vertices, splat_labels
from ..errors import SpacetimeError
from ..skeleton import FIT_JOINTS
from ..database.template import Template

BILLBOARD_FORMAT = "spacetime-billboards/1"
# part: (label, bone start joint, bone end joint, extension beyond the bone's end in metres, coarse part)
PARTS = body_parts.PARTS


def detailed_vertex_parts(template: Template) -> np.ndarray:
    """(V,) detailed part label of each vertex (the PARTS labels, torso for the rest), by its dominant bone."""
    return body_parts.vertex_parts(template.weights, detailed=True)


def segment(mask: np.ndarray, rendered: np.ndarray) -> np.ndarray:
    """Part labels over the mask: the render where both agree, the nearest rendered part elsewhere in the mask."""
    from scipy.ndimage import distance_transform_edt

    labels = np.where(mask, rendered, 0).astype(np.uint8)
    if not (labels > 0).any():
        return labels
    missing = mask & (labels == 0)
    if missing.any():
        _dist, (iy, ix) = distance_transform_edt(labels == 0, return_indices=True)
        labels[missing] = labels[iy[missing], ix[missing]]
    return labels


def bone_end(joints: np.ndarray, part: str) -> tuple[np.ndarray, np.ndarray]:
    _label, a, b, extension, _coarse = PARTS[part]
    start, end = joints[FIT_JOINTS.index(a)], joints[FIT_JOINTS.index(b)]
    if extension > 0:  # hands, feet, the top of the head: beyond the last joint, along the bone
        axis = (end - start) / max(np.linalg.norm(end - start), 1e-9)
        if part in ("l_foot", "r_foot"):
            axis = np.array([0.0, 0.0, -1.0])  # feet: from the ankle to the ground
        start, end = end, end + extension * axis
    return start, end


def part_quad(camera: Camera, shift, start: np.ndarray, end: np.ndarray, pixels: np.ndarray):
    """The quad (4, 3) through a bone, facing the camera, covering ``pixels`` (N, 2) of the part; or None."""
    axis = end - start
    length = np.linalg.norm(axis)
    if length < 1e-6 or len(pixels) == 0:
        return None
    axis /= length
    mid = 0.5 * (start + end)
    to_cam = camera.centre - mid
    normal = to_cam - (to_cam @ axis) * axis
    if np.linalg.norm(normal) < 1e-9:
        return None
    normal /= np.linalg.norm(normal)
    across = np.cross(axis, normal)
    origin, dirs = camera.rays(pixels.astype(np.float64), shift)
    denom = dirs @ normal
    ok = np.abs(denom) > 1e-9
    t = ((mid - origin) @ normal) / np.where(ok, denom, 1.0)
    hits = origin + dirs * t[:, None]
    u = (hits - start) @ axis
    v = (hits - mid) @ across
    u0, u1 = min(u[ok].min(), 0.0), max(u[ok].max(), length)
    v0, v1 = v[ok].min(), v[ok].max()
    corners = [start + u0 * axis + v0 * across, start + u0 * axis + v1 * across,
               start + u1 * axis + v1 * across, start + u1 * axis + v0 * across]
    return np.array(corners)


def billboards_for(camera: Camera, mask: np.ndarray, joints: np.ndarray, vertices: np.ndarray, parts: np.ndarray,
                   shift=(0.0, 0.0), margin: int = 4):
    """Segmentation and quads of one player in one camera and frame: (box, labels crop, {part: quad})."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x0, y0 = max(0, xs.min() - margin), max(0, ys.min() - margin)
    x1, y1 = min(camera.width, xs.max() + margin + 1), min(camera.height, ys.max() + margin + 1)
    box = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
    rendered = splat_labels(vertices, parts, camera, shift, box)
    labels = segment(mask[y0:y1, x0:x1], rendered)
    quads = {}
    for part, (label, *_rest) in PARTS.items():
        py, px = np.nonzero(labels == label)
        if len(px) == 0:
            continue
        start, end = bone_end(joints, part)
        quad = part_quad(camera, shift, start, end, np.c_[px + x0, py + y0])
        if quad is not None:
            quads[part] = quad
    return box, labels, quads


def export(capture: Capture, result, template: Template, out: str | os.PathLike, players=None, frames=None,
           progress=None) -> Path:
    """Write the billboard export of a result (see the module doc). The folder appears whole or not at all."""
    import cv2

    out = Path(out)
    staging = out.with_name(f".{out.name}.partial")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    parts = detailed_vertex_parts(template)
    index = {"format": BILLBOARD_FORMAT, "capture": str(capture.root), "fps": capture.fps,
             "parts": {p: {"label": v[0], "bone": [v[1], v[2]]} for p, v in PARTS.items()},
             "cameras": [c.to_dict() for c in capture.cameras], "players": {}}
    chosen = [str(p) for p in (players or result.players)]
    total = sum(len(result.players[p].frames) for p in chosen if p in result.players)
    done = 0
    try:
        for pid in chosen:
            track = result.players.get(pid)
            if track is None:
                raise SpacetimeError(f"the result has no player {pid}")
            shifts = track.extra.get("final", {}).get("shifts")
            entry = index["players"][pid] = {"frames": {}}
            for i, frame in enumerate(track.frames):
                if frames is not None and int(frame) not in frames:
                    continue
                joints = track.positions[i]
                vertices = posed_vertices(template, joints[None])[0]
                per_cam = {}
                for c, cam in enumerate(capture.cameras):
                    mine, _others = player_silhouette(capture.read_mask(cam.name, int(frame)), int(pid))
                    shift = np.asarray(shifts[i][c]) if shifts else np.zeros(2)
                    made = billboards_for(cam, mine, joints, vertices, parts, shift)
                    if made is None:
                        continue
                    box, labels, quads = made
                    x0, y0, w, h = box
                    folder = staging / pid / f"{int(frame):06d}"
                    footage = capture.read_footage(cam.name, int(frame))
                    rgb = footage[y0:y0 + h, x0:x0 + w] if footage is not None else np.full((h, w, 3), 200, np.uint8)
                    rgba = np.dstack([rgb, (mine[y0:y0 + h, x0:x0 + w] * 255).astype(np.uint8)])
                    folder.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(folder / f"{cam.name}.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
                    cv2.imwrite(str(folder / f"{cam.name}_parts.png"), labels)
                    per_cam[cam.name] = {
                        "crop": [x0, y0, w, h], "shift": np.round(shift, 3).tolist(), "image": f"{pid}/{int(frame):06d}/{cam.name}.png",
                        "parts_image": f"{pid}/{int(frame):06d}/{cam.name}_parts.png", "has_footage": footage is not None,
                        "parts": {part: {"label": PARTS[part][0], "quad": np.round(q, 5).tolist(),
                                         "uv": np.round(cam.project(q, shift) - [x0, y0], 2).tolist()}
                                  for part, q in quads.items()}}
                entry["frames"][str(int(frame))] = {"joints": np.round(joints, 5).tolist(), "cameras": per_cam}
                done += 1
                if progress:
                    progress(done, total)
        (staging / "index.json").write_text(json.dumps(index, indent=1))
        if out.exists():  # never half-overwritten: the old export is kept beside the new one
            import time

            os.replace(out, out.with_name(f"{out.name}.previous-{time.strftime('%Y%m%d-%H%M%S')}"))
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def read_index(path: str | os.PathLike) -> dict:
    return atomic.read_json(Path(path) / "index.json", SpacetimeError)


def _nearest_source(index: dict, frame_entry: dict, novel: Camera, joints: np.ndarray) -> str:
    centre = joints[FIT_JOINTS.index("pelvis")]
    want = (novel.centre - centre) / np.linalg.norm(novel.centre - centre)
    best, name = -2.0, None
    for cam in index["cameras"]:
        if cam["name"] not in frame_entry["cameras"]:
            continue
        source = Camera.from_dict(cam)
        d = (source.centre - centre) / np.linalg.norm(source.centre - centre)
        if d @ want > best:
            best, name = d @ want, cam["name"]
    return name


def _warp_planes(novel: Camera, source: Camera, shift, quads: list, crop) -> np.ndarray:
    """Novel-view coverage of textured quads: each novel pixel's ray meets a quad; the source camera's alpha there."""
    x0, y0, w, h = crop
    out = np.zeros((novel.height, novel.width), bool)
    for quad, part_alpha in quads:
        uv = novel.project(quad)
        bx0, by0 = np.floor(uv.min(axis=0)).astype(int)
        bx1, by1 = np.ceil(uv.max(axis=0)).astype(int)
        bx0, by0 = max(bx0, 0), max(by0, 0)
        bx1, by1 = min(bx1, novel.width - 1), min(by1, novel.height - 1)
        if bx1 < bx0 or by1 < by0:
            continue
        ys, xs = np.mgrid[by0:by1 + 1, bx0:bx1 + 1]
        pix = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
        origin, dirs = novel.rays(pix)
        a, b, d = quad[0], quad[1] - quad[0], quad[3] - quad[0]
        normal = np.cross(b, d)
        t = ((a - origin) @ normal) / (dirs @ normal)
        hits = origin + dirs * t[:, None]
        rel = hits - a
        s1, s2 = rel @ b / (b @ b), rel @ d / (d @ d)
        inside = (s1 >= 0) & (s1 <= 1) & (s2 >= 0) & (s2 <= 1) & (t > 0)
        src = np.rint(source.project(hits[inside], shift) - [x0, y0]).astype(int)
        ok = (src[:, 0] >= 0) & (src[:, 0] < w) & (src[:, 1] >= 0) & (src[:, 1] < h)
        lit = np.zeros(inside.sum(), bool)
        lit[ok] = part_alpha[src[ok, 1], src[ok, 0]]
        flat = np.zeros(len(pix), bool)
        flat[np.flatnonzero(inside)] = lit
        out[by0:by1 + 1, bx0:bx1 + 1] |= flat.reshape(ys.shape)
    return out


def render_novel_view(export_dir: str | os.PathLike, player: str, frame: int, novel: Camera,
                      flat: bool = False) -> np.ndarray:
    """The player's silhouette seen by ``novel`` through the exported billboards of the nearest source camera.

    ``flat`` uses one billboard for the whole player instead (through the pelvis, upright, facing the source
    camera, covering the whole mask): the baseline the articulated billboards must beat.
    """
    import cv2

    export_dir = Path(export_dir)
    index = read_index(export_dir)
    entry = index["players"][str(player)]["frames"][str(int(frame))]
    joints = np.asarray(entry["joints"])
    name = _nearest_source(index, entry, novel, joints)
    source = Camera.from_dict(next(c for c in index["cameras"] if c["name"] == name))
    cam = entry["cameras"][name]
    labels = cv2.imread(str(export_dir / cam["parts_image"]), cv2.IMREAD_UNCHANGED)
    shift = np.asarray(cam["shift"])
    if flat:
        ys, xs = np.nonzero(labels)
        pixels = np.c_[xs + cam["crop"][0], ys + cam["crop"][1]]
        pelvis = joints[FIT_JOINTS.index("pelvis")]
        quad = part_quad(source, shift, pelvis - [0, 0, 1.2], pelvis + [0, 0, 1.2], pixels)
        quads = [(quad, labels > 0)]
    else:
        quads = [(np.asarray(p["quad"]), labels == p["label"]) for p in cam["parts"].values()]
    return _warp_planes(novel, source, shift, quads, cam["crop"])
