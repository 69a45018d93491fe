"""Real footage as a user has it: tests/data/real_lab_4cam, Pose2Sim's single-person demo recording (four calibrated
portrait 60 fps lab videos, a Qualisys file, one person 700-1500 px tall in a cluttered room with other people;
BSD-3-Clause, tests/data/real_lab_4cam/LICENSE). No truth: the checks are what a user sees (one player, no unknown
pixels on him, the fitted joints on his silhouette in every camera)."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import DATA, ROOT

LAB = DATA / "real_lab_4cam"
FRAMES = 12


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "addon.cli", *map(str, args)], cwd=ROOT, capture_output=True,
                          text=True, timeout=900)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    pytest.importorskip("mediapipe.python.solutions.pose")
    out = tmp_path_factory.mktemp("real") / "lab"
    videos = [a for v in sorted((LAB / "videos").glob("*.mp4")) for a in ("--video", f"{v.stem}={v}")]
    run = _cli("prepare", *videos, "--calibration", LAB / "calibration" / "Calib.qca.txt", "--out", out,
               "--segmenter", "person", "--fit-footage", "pad", "--frames", FRAMES)
    assert run.returncode == 0, run.stderr
    return out


def test_one_player_and_no_unknown_pixels(prepared):
    from addon.core.capture.format import Capture

    doc = json.loads((prepared / "capture.json").read_text())
    assert [p["id"] for p in doc["players"]] == [1], doc["players"]
    cap = Capture.open(prepared)
    seen = unknown = 0
    for name in cap.camera_names:
        for frame in cap.frames:
            labels = cap.read_mask(name, frame)
            rows = np.flatnonzero((labels == 1).any(axis=1))
            assert len(rows) and rows[-1] - rows[0] > 600, (name, frame)  # the whole person: 700-1500 px tall
            seen += 1
            unknown += bool((labels == 255).any())
    assert seen == FRAMES * 4 and unknown <= 0.05 * seen


def test_the_60_fps_capture_is_fitted_on_a_25_fps_database_with_the_joints_on_the_person(prepared, walks_db,
                                                                                        tmp_path):
    from bench.bench_real import on_the_person

    result = tmp_path / "result.json"
    run = _cli("estimate", prepared, "--out", result, "--database", walks_db.path)
    assert run.returncode == 0, run.stderr
    assert "player 1" in run.stderr  # progress names the player, terminal or not
    shares = on_the_person(prepared, result)
    assert len(shares) == 4
    for camera, share in shares.items():  # measured with the default database: 0.95-0.97 of the joints
        assert share["joints"] > 0.85 and share["bones"] > 0.9, (camera, share)
