"""Articulated-billboard export: segmentation into parts, camera-facing quads, the file layout."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT
from addon.core.results.billboards import PARTS, read_index


@pytest.fixture(scope="module")
def exported(tmp_path_factory, walks_db):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    tmp = tmp_path_factory.mktemp("billboards")
    capture = generate_capture(CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh")], n_frames=4, n_cameras=2,
                                           seed=6, footage="video"), tmp / "cap")
    out = tmp / "boards"
    done = subprocess.run([sys.executable, "-m", "addon.cli", "billboards", str(capture), str(capture / "gt.json"),
                           "--out", str(out), "--database", str(walks_db.path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr
    return capture, out


def test_layout_and_parts(exported):
    _capture, out = exported
    index = read_index(out)
    assert index["format"] == "spacetime-billboards/2" and len(index["cameras"]) == 2
    frame = index["players"]["1"]["frames"]["2"]
    cam = frame["cameras"]["cam_left"]
    rgba = cv2.imread(str(out / cam["image"]), cv2.IMREAD_UNCHANGED)
    labels = cv2.imread(str(out / cam["parts_image"]), cv2.IMREAD_UNCHANGED)
    assert rgba.shape[2] == 4 and rgba.shape[:2] == labels.shape == (cam["crop"][3], cam["crop"][2])
    # every mask pixel has a part, no pixel outside the mask has one
    assert np.array_equal(labels > 0, rgba[..., 3] > 0)
    present = set(cam["parts"])
    assert {"torso", "head", "l_upper_leg", "r_lower_leg"} <= present
    assert {PARTS[p][0] for p in present} <= set(np.unique(labels))
    # the layers hold every part's own pixels, and behind the parts in front of it more of them, never off the mask
    layers = cv2.imread(str(out / cam["layers_image"]), cv2.IMREAD_UNCHANGED)
    assert layers.dtype == np.uint16 and layers.shape == labels.shape and not layers[labels == 0].any()
    bits = [(layers >> (label - 1)) & 1 > 0 for label, *_rest in PARTS.values()]
    for (label, *_rest), bit in zip(PARTS.values(), bits):
        assert bit[labels == label].all()
    assert (np.sum(bits, axis=0) > 1).sum() > 0.05 * (labels > 0).sum()  # overlaps: the limbs in front of the torso


def test_quads_reproject_onto_their_parts_pixels(exported):
    _capture, out = exported
    index = read_index(out)
    covered, total = 0, 0
    for frame in index["players"]["1"]["frames"].values():
        for cam in frame["cameras"].values():
            labels = cv2.imread(str(out / cam["parts_image"]), cv2.IMREAD_UNCHANGED)
            for part in cam["parts"].values():
                poly = np.zeros_like(labels)
                cv2.fillPoly(poly, [np.round(np.array(part["uv"])).astype(np.int32)], 1)
                mine = labels == part["label"]
                covered += (mine & (poly > 0)).sum()
                total += mine.sum()
    assert covered / total > 0.95  # each quad covers its part's pixels in its source camera


def test_an_existing_export_is_kept_not_half_overwritten(exported, walks_db):
    capture, out = exported
    done = subprocess.run([sys.executable, "-m", "addon.cli", "billboards", str(capture), str(capture / "gt.json"),
                           "--out", str(out), "--database", str(walks_db.path)],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr
    assert list(out.parent.glob("boards.previous-*")) and (out / "index.json").is_file()
    assert not list(out.parent.glob(".boards.partial"))


def test_a_novel_view_through_the_billboards_beats_one_flat_billboard(tmp_path, walks_db):
    """A camera between two capture cameras, not in the capture: its true render against the billboards', on a
    body of varied proportions and build (where the billboards facing their source lost to one flat card)."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture
    from addon.core.results.billboards import export, novel_view
    from addon.core.capture.camera import Camera
    from addon.core.capture.format import Capture, read_label_png
    from addon.core.results.joints import read_joints
    from addon.core.database.template import template_from_database

    full = generate_capture(CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=40.0)], n_frames=3,
                                        n_cameras=3, seed=8, footage="images", vary_bodies=True), tmp_path / "full")
    truth = {c["name"]: c for c in json.loads((full / "truth_cameras.json").read_text())["cameras"]}
    held_out = Camera.from_dict({k: truth["cam_centre"][k] for k in ("name", "width", "height", "K", "dist", "R", "t")})
    # the capture the billboards come from has the two outer cameras only (exact calibration, to test rendering)
    meta = json.loads((full / "capture.json").read_text())
    meta["cameras"] = [{k: truth[n][k] for k in ("name", "width", "height", "K", "dist", "R", "t")} for n in ("cam_left", "cam_right")]
    (full / "capture.json").write_text(json.dumps(meta))
    gt = read_joints(full / "gt.json")
    out = export(Capture.open(full), gt, template_from_database(walks_db), tmp_path / "boards")
    true_mask = read_label_png(full / "masks" / "cam_centre" / "000002.png") == 1
    true_rgb = cv2.cvtColor(cv2.imread(str(full / "footage" / "cam_centre" / "000002.png")), cv2.COLOR_BGR2RGB)
    iou, colour = {}, {}
    for name, options in {"articulated": {}, "flat": {"flat": True}, "flat, 1 camera": {"flat": True, "sources": 1},
                          "facing the source": {"sources": 1, "facing": "source", "hidden": False}}.items():
        seen = novel_view(out, "1", 2, held_out, **options)
        both = seen.mask & true_mask
        iou[name] = both.sum() / (seen.mask | true_mask).sum()
        colour[name] = np.abs(seen.rgb[both].astype(int) - true_rgb[both]).mean()
    print("novel-view IoU", iou, "colour error", colour)
    # measured: articulated 0.84, flat 0.58 (two cameras and one), the billboards before issue 24 0.56
    assert iou["articulated"] > max(iou["flat"], iou["flat, 1 camera"], iou["facing the source"]) + 0.1, iou
    assert iou["articulated"] > 0.7, iou
    # measured: 14.7 against 20.4 and 22.8 (0-255 RGB, over the pixels both cover)
    assert colour["articulated"] < min(colour["flat"], colour["flat, 1 camera"]) - 2, colour


def test_blender_billboard_preview_renders_a_novel_view(blender, tmp_path):
    """Billboards on the armature, textured from the nearest capture camera, rendered from a held-out camera."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture
    from addon.blender import billboard_preview, scene_io
    from addon.blender.estimate_ops import load_result
    from addon.core.capture.camera import Camera
    from addon.core.capture.format import read_label_png

    full = generate_capture(CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=40.0)], n_frames=3,
                                        n_cameras=3, seed=8, footage="video"), tmp_path / "cap")
    truth = {c["name"]: c for c in json.loads((full / "truth_cameras.json").read_text())["cameras"]}
    keys = ("name", "width", "height", "K", "dist", "R", "t")
    meta = json.loads((full / "capture.json").read_text())
    meta["cameras"] = [{k: truth[n][k] for k in keys} for n in ("cam_left", "cam_right")]
    (full / "capture.json").write_text(json.dumps(meta))
    bpy = blender
    assert bpy.ops.spacetime.import_capture(directory=str(full), show_masks=False) == {"FINISHED"}
    scene = bpy.context.scene
    load_result(scene, full / "gt.json")
    novel = scene_io.new_camera_object(scene, Camera.from_dict({k: truth["cam_centre"][k] for k in keys}))
    novel.data.spacetime.capture_name = ""
    novel.name = "novel view"
    scene.camera = novel
    scene.frame_set(2)
    assert bpy.ops.spacetime.billboard_preview() == {"FINISHED"}
    assert billboard_preview.show_nearest(scene, novel) in ("cam_left", "cam_right")
    true_mask = read_label_png(full / "masks" / "cam_centre" / "000002.png") == 1
    ys, xs = np.nonzero(true_mask)
    r = scene.render
    r.engine, r.film_transparent = "CYCLES", True
    scene.cycles.samples, scene.cycles.device = 2, "CPU"
    r.use_border, r.use_crop_to_border = True, False
    r.border_min_x, r.border_max_x = (xs.min() - 60) / 1920, (xs.max() + 60) / 1920
    r.border_min_y, r.border_max_y = 1 - (ys.max() + 60) / 1080, 1 - (ys.min() - 60) / 1080
    r.image_settings.color_mode = "RGBA"
    r.filepath = str(tmp_path / "novel.png")
    bpy.ops.render.render(write_still=True)
    seen = cv2.imread(str(tmp_path / "novel.png"), cv2.IMREAD_UNCHANGED)[..., 3] > 127
    iou = (seen & true_mask).sum() / (seen | true_mask).sum()
    print(f"billboard preview novel-view IoU {iou:.3f}")
    # measured 0.78: the billboards show the player where the held-out camera sees it (0.67 with the planes facing
    # their capture camera instead of turning halfway to the render camera)
    assert iou > 0.72, iou
