"""Cameras that disagree with each other are named in a warning, in the result and on stderr (camera_check).

A synthetic three-camera capture, fitted as it is and with one camera's calibration tilted by 5 degrees (its line
of sight moves, its position stays): only the tilted one is named. Two cameras cannot say which of them is wrong,
so both are named. The lab-like capture (portrait, 60 fps, distorted lenses, cameras 2-3 m away) gives no warning.
"""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from addon.core.capture.format import Capture
from addon.core.estimate import camera_check
from addon.core.estimate.initial import estimate_initial


@pytest.fixture(scope="module")
def walk_capture(tmp_path_factory):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    spec = CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=25.0)], n_frames=16, n_cameras=3,
                       seed=5, footage=None, calibration_noise=True, mask_noise=True)
    return generate_capture(spec, tmp_path_factory.mktemp("camera-check") / "walk")


def tilted(capture_path, out, camera: int, degrees: float, keep=None):
    """A copy of the capture with one camera turned about its own x axis (and only the cameras ``keep``)."""
    shutil.copytree(capture_path, out)
    meta = json.loads((out / "capture.json").read_text())
    cam = meta["cameras"][camera]
    R, centre = np.asarray(cam["R"]), Capture.open(capture_path).cameras[camera].centre
    a = np.radians(degrees)
    turned = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]]) @ R
    cam["R"], cam["t"] = turned.tolist(), (-turned @ centre).tolist()
    if keep is not None:
        meta["cameras"] = [meta["cameras"][k] for k in keep]
    (out / "capture.json").write_text(json.dumps(meta))
    return out


def warnings_for(path, db):
    capture = Capture.open(path)
    init = estimate_initial(capture, db, 1)
    return capture, init, camera_check.camera_warnings(capture, init)


def test_an_unperturbed_capture_gives_no_warning(walk_capture, walks_db):
    capture, init, warnings = warnings_for(walk_capture, walks_db)
    assert warnings == []
    residuals = camera_check.camera_residuals(capture, init)
    assert all(np.median(r) < camera_check.MAX_RESIDUAL / 3 for r in residuals.values()), residuals


def test_a_camera_tilted_by_5_degrees_is_named_on_stderr_and_in_the_result(walk_capture, walks_db, tmp_path):
    capture = Capture.open(walk_capture)
    bad = capture.camera_names[2]
    moved = tilted(walk_capture, tmp_path / "tilted", 2, 5.0)
    out = tmp_path / "result.json"
    run = subprocess.run([sys.executable, "-m", "addon.cli", "estimate", moved, "--out", out, "--database",
                          walks_db.path, "--stages", "initial"], capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert run.returncode == 0, run.stderr
    warned = [line for line in run.stderr.splitlines() if line.startswith("warning:")]
    assert len(warned) == 1 and f"camera {bad!r}" in warned[0] and "without it the others agree" in warned[0], warned
    assert not any(f"{name!r}" in warned[0] for name in capture.camera_names if name != bad)
    assert json.loads(out.read_text())["warnings"] == [warned[0][len("warning: "):]]


def test_two_cameras_that_disagree_are_both_named(walk_capture, walks_db, tmp_path):
    names = Capture.open(walk_capture).camera_names
    _capture, _init, warnings = warnings_for(tilted(walk_capture, tmp_path / "two", 0, 5.0, keep=(0, 2)), walks_db)
    assert len(warnings) == 1 and warnings[0].startswith("cameras "), warnings
    assert f"{names[0]!r}" in warnings[0] and f"{names[2]!r}" in warnings[0]
    # the same two cameras untouched agree
    _capture, _init, warnings = warnings_for(tilted(walk_capture, tmp_path / "two_as_given", 0, 0.0, keep=(0, 2)),
                                             walks_db)
    assert warnings == []


def test_the_lab_capture_with_close_distorted_portrait_cameras_gives_no_warning(walks_db, tmp_path):
    from addon.synthesis import generate_capture, lab_spec

    spec = lab_spec(clip="data/mocap/cmu_mb/02_01.bvh", second_clip=None, start_time=0.5, n_frames=12, fps=60.0,
                    footage=None, seed=2)
    _capture, init, warnings = warnings_for(generate_capture(spec, tmp_path / "lab"), walks_db)
    assert len(init.frames) == 12 and warnings == []
