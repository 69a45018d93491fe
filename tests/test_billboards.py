"""Articulated-billboard export: segmentation into parts, camera-facing quads, the file layout."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT
from addon.core.billboards import PARTS, read_index


@pytest.fixture(scope="module")
def exported(tmp_path_factory, walks_db):
    from bench.generate import CaptureSpec, PlayerSpec, generate_capture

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
    assert index["format"] == "spacetime-billboards/1" and len(index["cameras"]) == 2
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
