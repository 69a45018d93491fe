"""Articulated billboards (Germann et al., Eurographics 2010) from fitted players: segmentation, quads, export.

Per player, camera and frame:

* Segmentation: the per-part label image of the fitted pose (the template
  skinned and splatted, :mod:`.consistency`) intersected with the real mask;
  mask pixels the render missed take the nearest part. Parts: torso, head,
  upper and lower arms and legs, hands and feet.
* Layers: per part, the mask pixels its own triangles cover, whether another
  part hides them from this camera or not (a bit per part). A part's alpha is
  its layer, so that the torso behind an arm in the source camera is not a
  hole in a view where the arm has moved aside.
* Quads: per part, a plane through its bone, turned about the bone axis to face
  the camera, sized to cover the part's pixels: every pixel of the part is cast
  onto the plane and the quad spans them along and across the bone.

A novel view (:func:`novel_view`) is drawn from the two capture cameras nearest
to it. Each part's plane is turned about its bone to face halfway between the
source camera and the novel camera and sized again to its layer's pixels: a
limb about as round as it is wide then keeps its width (a plane facing the
source shrinks it by the cosine of the angle between the cameras, one facing
the novel camera stretches it by its inverse; 47 degrees apart, x0.68 and
x1.47). The two sources are blended with angular weights: the silhouette is
where the blended coverage reaches one half (the nearer camera's), the colour
blends each camera's nearest plane where that camera sees the part.

Export layout (``export``)::

    <out>/index.json                       format "spacetime-billboards/2", cameras, players, frames
    <out>/<player>/<frame>/<camera>.png    RGBA crop: the footage, alpha = the player's mask
    <out>/<player>/<frame>/<camera>_parts.png   uint8 part labels of the crop (0 = not the player)
    <out>/<player>/<frame>/<camera>_layers.png  uint16 part layers: bit label-1 set where that part covers the pixel

index.json gives, per player, frame and camera, the crop's placement (x0, y0, width, height in the full image),
the camera shift used, and per part its label value, its bone (two joints) and its quad: four 3D corners in world
metres (Z up), in the order bone start - left, bone start - right, bone end - right, bone end - left, plus texture
coordinates of those corners in the crop (pixels), and the bone's two end points (``axis``) for turning the quad.
An outside renderer draws each quad textured from the crop, alpha = crop alpha where the part label matches (or
where the part's layer bit is set, to see behind the parts that hide it).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import atomic, body_parts
from ..capture.camera import Camera
from ..capture.format import Capture, player_silhouette
from ..estimate.consistency import posed_vertices, splat_labels
from ..errors import SpacetimeError
from ..skeleton import FIT_JOINTS
from ..database.template import Template

BILLBOARD_FORMAT = "spacetime-billboards/2"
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


# How far a part's quad may reach beyond its bone's ends and to either side of it. A bone pointing nearly at the
# camera has a plane seen edge-on, where the part's pixels land metres away: a lifted shin, seen from behind, once
# drew a streak across the pitch in the novel view (seed 9 of bench.bench_billboards).
PART_REACH_M = 0.15
PART_HALF_WIDTH_M = 0.35


def part_quad(camera: Camera, shift, start: np.ndarray, end: np.ndarray, pixels: np.ndarray, facing=None,
              reach: float | None = PART_REACH_M, half_width: float | None = PART_HALF_WIDTH_M):
    """The quad (4, 3) through a bone covering ``pixels`` (N, 2) of the part in ``camera``; or None.

    The plane holds the bone and turns about it to face ``facing`` (a world direction; default: the camera).
    It spans the pixels cast onto it, at most ``reach`` beyond the bone's ends and ``half_width`` to its sides
    (None: no bound).
    """
    axis = end - start
    length = np.linalg.norm(axis)
    if length < 1e-6 or len(pixels) == 0:
        return None
    axis /= length
    mid = 0.5 * (start + end)
    to_cam = camera.centre - mid if facing is None else np.asarray(facing, dtype=np.float64)
    normal = to_cam - (to_cam @ axis) * axis
    if np.linalg.norm(normal) < 1e-9:
        return None
    normal /= np.linalg.norm(normal)
    across = np.cross(axis, normal)
    origin, dirs = camera.rays(pixels.astype(np.float64), shift)
    denom = dirs @ normal
    ok = np.abs(denom) > 1e-9
    t = ((mid - origin) @ normal) / np.where(ok, denom, 1.0)
    ok &= t > 0
    hits = origin + dirs * t[:, None]
    u = (hits - start) @ axis
    v = (hits - mid) @ across
    if not ok.any():
        return None
    u0, u1 = min(u[ok].min(), 0.0), max(u[ok].max(), length)
    v0, v1 = v[ok].min(), v[ok].max()
    if reach is not None:
        u0, u1 = max(u0, -reach), min(u1, length + reach)
    if half_width is not None:
        v0, v1 = max(v0, -half_width), min(v1, half_width)
    corners = [start + u0 * axis + v0 * across, start + u0 * axis + v1 * across,
               start + u1 * axis + v1 * across, start + u1 * axis + v0 * across]
    return np.array(corners)


def part_layers(vertices: np.ndarray, triangles: np.ndarray, parts: np.ndarray, camera: Camera, shift, box,
                mask: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(h, w) uint16 layers of a crop: bit ``label - 1`` set where that part's triangles cover a mask pixel, seen
    or hidden behind another part, or where the segmentation gave the pixel to it."""
    import cv2

    x0, y0, w, h = box
    uv, depth = camera.project_with_depth(vertices)
    # 4 bits of sub-pixel precision: the triangles are about a pixel wide at broadcast distances
    corners = np.rint((uv + np.asarray(shift, dtype=np.float64) - [x0, y0]) * 16).astype(np.int32)
    in_front = (depth[triangles] > 0).all(axis=1)
    tri_part = parts[triangles[:, 0]]  # a triangle belongs to its first corner's part (seams: one pixel either way)
    layers = np.zeros((h, w), np.uint16)
    cover = np.zeros((h, w), np.uint8)
    for label, *_rest in PARTS.values():
        cover[:] = 0
        for tri in corners[triangles[in_front & (tri_part == label)]]:
            cv2.fillConvexPoly(cover, tri, 1, shift=4)
        layers |= (((cover > 0) & mask) | (labels == label)).astype(np.uint16) << (label - 1)
    return layers


def layer_of(layers: np.ndarray, label: int) -> np.ndarray:
    return (layers >> (label - 1)) & 1 > 0


def billboards_for(camera: Camera, mask: np.ndarray, joints: np.ndarray, vertices: np.ndarray, parts: np.ndarray,
                   triangles: np.ndarray, shift=(0.0, 0.0), margin: int = 4):
    """Segmentation, layers and quads of one player in one camera and frame:
    (box, labels crop, layers crop, {part: quad})."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    x0, y0 = max(0, xs.min() - margin), max(0, ys.min() - margin)
    x1, y1 = min(camera.width, xs.max() + margin + 1), min(camera.height, ys.max() + margin + 1)
    box = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
    rendered = splat_labels(vertices, parts, camera, shift, box)
    labels = segment(mask[y0:y1, x0:x1], rendered)
    layers = part_layers(vertices, triangles, parts, camera, shift, box, mask[y0:y1, x0:x1], labels)
    quads = {}
    for part, (label, *_rest) in PARTS.items():
        py, px = np.nonzero(labels == label)
        if len(px) == 0:
            continue
        start, end = bone_end(joints, part)
        quad = part_quad(camera, shift, start, end, np.c_[px + x0, py + y0])
        if quad is not None:
            quads[part] = quad
    return box, labels, layers, quads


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
                    made = billboards_for(cam, mine, joints, vertices, parts, template.triangles, shift)
                    if made is None:
                        continue
                    box, labels, layers, quads = made
                    x0, y0, w, h = box
                    folder = staging / pid / f"{int(frame):06d}"
                    footage = capture.read_footage(cam.name, int(frame))
                    rgb = footage[y0:y0 + h, x0:x0 + w] if footage is not None else np.full((h, w, 3), 200, np.uint8)
                    rgba = np.dstack([rgb, (mine[y0:y0 + h, x0:x0 + w] * 255).astype(np.uint8)])
                    folder.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(folder / f"{cam.name}.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
                    cv2.imwrite(str(folder / f"{cam.name}_parts.png"), labels)
                    cv2.imwrite(str(folder / f"{cam.name}_layers.png"), layers)
                    stem = f"{pid}/{int(frame):06d}/{cam.name}"
                    per_cam[cam.name] = {
                        "crop": [x0, y0, w, h], "shift": np.round(shift, 3).tolist(), "image": f"{stem}.png",
                        "parts_image": f"{stem}_parts.png", "layers_image": f"{stem}_layers.png",
                        "has_footage": footage is not None,
                        "parts": {part: {"label": PARTS[part][0], "quad": np.round(q, 5).tolist(),
                                         "uv": np.round(cam.project(q, shift) - [x0, y0], 2).tolist(),
                                         "axis": np.round(bone_end(joints, part), 5).tolist()}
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




class NovelView(NamedTuple):
    mask: np.ndarray  # (H, W) bool: the player as the novel camera sees it through the billboards
    rgb: np.ndarray  # (H, W, 3) uint8: its colour (0 outside the mask)
    sources: list  # [(capture camera, blending weight)], nearest first


# The silhouette is where the sources' blended coverage reaches this: with two sources, the nearer one's (the
# union of both only where they are exactly as near). The union measured worse: the second camera's errors add
# (bench.bench_billboards, truth joints, seeds 8-9: IoU 0.80 against 0.83), while its colour helps (16.6 against 18.6).
COVER_WEIGHT = 0.5


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def nearest_sources(index: dict, frame_entry: dict, novel: Camera, joints: np.ndarray, count: int = 2) -> list:
    """The ``count`` capture cameras nearest to the novel camera's direction from the pelvis, with the angular
    blending weights of Germann et al. (inverse angle, summing to 1; a source on the novel ray takes all)."""
    centre = joints[FIT_JOINTS.index("pelvis")]
    want = _unit(novel.centre - centre)
    angles = sorted((float(np.arccos(np.clip(_unit(Camera.from_dict(cam).centre - centre) @ want, -1.0, 1.0))),
                     cam["name"]) for cam in index["cameras"] if cam["name"] in frame_entry["cameras"])
    chosen = angles[:max(count, 1)]
    if not chosen:
        raise SpacetimeError("no capture camera sees the player in this frame")
    if chosen[0][0] < 1e-6:
        return [(chosen[0][1], 1.0)]
    inverse = np.array([1.0 / a for a, _name in chosen])
    return [(name, float(w)) for (_a, name), w in zip(chosen, inverse / inverse.sum())]


def _window(novel: Camera, quads: list):
    """The novel image's box (x0, y0, x1, y1), inclusive, that holds the projections of ``quads``; or None."""
    if not quads:
        return None
    uv = novel.project(np.concatenate(quads))
    x0, y0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int), [novel.width - 1, novel.height - 1])
    return (x0, y0, x1, y1) if x1 >= x0 and y1 >= y0 else None


def _draw_planes(novel: Camera, source: Camera, shift, planes: list, crop, rgb: np.ndarray, window):
    """One source camera's textured planes in the novel camera's ``window``, nearest plane in front.

    ``planes``: (quad, lit, seen) with ``lit`` the crop pixels the plane shows and ``seen`` those of them this
    camera sees unhidden. Returns, over the window: whether a plane shows, the colour of the nearest plane where
    its part is seen, and the nearest plane's colour (NaN where there is none).
    """
    x0, y0, w, h = crop
    wx0, wy0, wx1, wy1 = window
    shape = (wy1 - wy0 + 1, wx1 - wx0 + 1)
    covered = np.zeros(shape, bool)
    depth = np.full((2,) + shape, np.inf)
    colour = np.full((2,) + shape + (3,), np.nan, np.float32)
    for quad, lit_image, seen_image in planes:
        uv = novel.project(quad)
        bx0, by0 = np.maximum(np.floor(uv.min(axis=0)).astype(int), [wx0, wy0])
        bx1, by1 = np.minimum(np.ceil(uv.max(axis=0)).astype(int), [wx1, wy1])
        if bx1 < bx0 or by1 < by0:
            continue
        ys, xs = np.mgrid[by0:by1 + 1, bx0:bx1 + 1]
        origin, dirs = novel.rays(np.c_[xs.ravel(), ys.ravel()].astype(np.float64))
        a, b, d = quad[0], quad[1] - quad[0], quad[3] - quad[0]
        normal = np.cross(b, d)
        facing = dirs @ normal
        t = ((a - origin) @ normal) / np.where(np.abs(facing) > 1e-12, facing, 1e-12)
        hits = origin + dirs * t[:, None]
        rel = hits - a
        s1, s2 = rel @ b / (b @ b), rel @ d / (d @ d)
        inside = np.flatnonzero((s1 >= 0) & (s1 <= 1) & (s2 >= 0) & (s2 <= 1) & (t > 0))
        src = np.rint(source.project(hits[inside], shift) - [x0, y0]).astype(int)
        ok = (src[:, 0] >= 0) & (src[:, 0] < w) & (src[:, 1] >= 0) & (src[:, 1] < h)
        inside, src = inside[ok], src[ok]
        lit = lit_image[src[:, 1], src[:, 0]]
        inside, src = inside[lit], src[lit]
        seen = seen_image[src[:, 1], src[:, 0]]
        py, px = ys.ravel()[inside] - wy0, xs.ravel()[inside] - wx0
        covered[py, px] = True
        for layer, keep in enumerate((seen, np.ones(len(inside), bool))):  # 0: seen samples only, 1: any
            nearer = keep & (t[inside] < depth[layer, py, px])
            depth[layer, py[nearer], px[nearer]] = t[inside][nearer]
            colour[layer, py[nearer], px[nearer]] = rgb[src[nearer, 1], src[nearer, 0]]
    return covered, colour[0], colour[1]


def novel_view(export_dir: str | os.PathLike, player: str, frame: int, novel: Camera, flat: bool = False,
               sources: int = 2, facing: str | None = None, hidden: bool = True) -> NovelView:
    """The player seen by ``novel`` through the exported billboards of the ``sources`` nearest capture cameras.

    ``facing``: how a plane turns about its bone, ``"between"`` the source and the novel camera (the default of
    the articulated billboards) or ``"source"`` (the export's quads; the default of the flat card, where it
    measured best). ``hidden``: a part shows its whole layer, also where another part hides it from the source
    (colour from such pixels only where no source sees the part). ``flat`` uses one billboard for the whole
    player instead (through the pelvis, upright, covering the whole mask): the baseline the articulated
    billboards must beat, drawn from the same cameras with the same blending.
    """
    import cv2

    facing = facing or ("source" if flat else "between")
    if facing not in ("between", "source"):
        raise SpacetimeError(f"facing must be 'between' or 'source', not {facing!r}")
    export_dir = Path(export_dir)
    index = read_index(export_dir)
    try:
        entry = index["players"][str(player)]["frames"][str(int(frame))]
    except KeyError:
        raise SpacetimeError(f"the billboard export has no player {player} in frame {frame}") from None
    joints = np.asarray(entry["joints"])
    chosen = nearest_sources(index, entry, novel, joints, sources)
    drawn = []  # per source: (weight, camera, shift, planes, crop, rgb)
    for name, w in chosen:
        source = Camera.from_dict(next(c for c in index["cameras"] if c["name"] == name))
        cam = entry["cameras"][name]
        labels = cv2.imread(str(export_dir / cam["parts_image"]), cv2.IMREAD_UNCHANGED)
        rgba = cv2.imread(str(export_dir / cam["image"]), cv2.IMREAD_UNCHANGED)
        if labels is None or rgba is None:
            raise SpacetimeError(f"the billboard export misses {cam['parts_image']} or {cam['image']}")
        shift = np.asarray(cam["shift"])
        x0, y0 = cam["crop"][:2]

        def turned(start, end):
            mid = 0.5 * (start + end)
            toward = _unit(source.centre - mid)
            return toward if facing == "source" else toward + _unit(novel.centre - mid)

        if flat:
            pelvis = joints[FIT_JOINTS.index("pelvis")]
            start, end = pelvis - [0, 0, 1.2], pelvis + [0, 0, 1.2]
            ys, xs = np.nonzero(labels)
            quad = part_quad(source, shift, start, end, np.c_[xs + x0, ys + y0], turned(start, end), None, None)
            planes = [(quad, labels > 0, labels > 0)] if quad is not None else []
        else:
            layers = None
            if hidden:
                layers = cv2.imread(str(export_dir / cam["layers_image"]), cv2.IMREAD_UNCHANGED) \
                    if cam.get("layers_image") else None
                if layers is None:
                    raise SpacetimeError(f"the billboard export {export_dir} has no part layers: export it again")
            planes = []
            for part, (label, *_rest) in PARTS.items():
                seen = labels == label
                lit = layer_of(layers, label) if hidden else seen
                ys, xs = np.nonzero(lit)
                start, end = bone_end(joints, part)
                quad = part_quad(source, shift, start, end, np.c_[xs + x0, ys + y0], turned(start, end))
                if quad is not None:
                    planes.append((quad, lit, seen))
        drawn.append((w, source, shift, planes, cam["crop"], cv2.cvtColor(rgba, cv2.COLOR_BGRA2RGB)))
    mask = np.zeros((novel.height, novel.width), bool)
    rgb_out = np.zeros((novel.height, novel.width, 3), np.uint8)
    window = _window(novel, [quad for *_w, planes, _c, _rgb in drawn for quad, _lit, _seen in planes])
    if window is None:
        return NovelView(mask, rgb_out, chosen)
    alpha = 0.0
    blend = [0.0, 0.0]  # weighted colour sums: seen samples, any samples
    weight = [0.0, 0.0]
    for w, source, shift, planes, crop, rgb in drawn:
        covered, *samples = _draw_planes(novel, source, shift, planes, crop, rgb, window)
        alpha = alpha + w * covered
        for layer, sample in enumerate(samples):
            has = ~np.isnan(sample[..., 0])
            blend[layer] = blend[layer] + w * np.where(has[..., None], sample, 0.0)
            weight[layer] = weight[layer] + w * has
    shown = alpha >= COVER_WEIGHT - 1e-9
    mixed = np.where((weight[0] > 0)[..., None], blend[0] / np.maximum(weight[0], 1e-12)[..., None],
                     blend[1] / np.maximum(weight[1], 1e-12)[..., None])
    wx0, wy0, wx1, wy1 = window
    mask[wy0:wy1 + 1, wx0:wx1 + 1] = shown
    rgb_out[wy0:wy1 + 1, wx0:wx1 + 1] = np.where(shown[..., None], np.clip(np.rint(mixed), 0, 255), 0)
    return NovelView(mask, rgb_out, chosen)


def render_novel_view(export_dir: str | os.PathLike, player: str, frame: int, novel: Camera,
                      flat: bool = False, **options) -> np.ndarray:
    """The player's silhouette in ``novel`` through the billboards (:func:`novel_view`'s mask)."""
    return novel_view(export_dir, player, frame, novel, flat=flat, **options).mask
