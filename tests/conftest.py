"""Shared fixtures. Tests use the real bpy module, real files and the sample capture shipped in tests/data."""
import os
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"  # what the tests read ships with the repository (tests/data/README.md)
SAMPLE = DATA / "s02_walk_3cam"

sys.path.insert(0, str(ROOT))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before any test imports bpy


def planning_capture(tmp_path: Path, frames: int, players: int) -> tuple[Path, Path]:
    """(capture folder, database folder) to plan a chunked run on, nothing to fit: a capture.json of ``players`` over
    ``frames`` with the sample's cameras (no masks) and a database of a bare header."""
    import json

    data = json.loads((SAMPLE / "capture.json").read_text())
    data.update(frame_start=1, frame_end=frames, players=[{"id": k, "name": f"p{k}"} for k in range(1, players + 1)])
    root = tmp_path / "capture"
    root.mkdir()
    (root / "capture.json").write_text(json.dumps(data))
    db = tmp_path / "db"
    db.mkdir()
    (db / "header.json").write_text(json.dumps({"arrays": {}}))
    return root, db


@pytest.fixture(scope="session")
def sample_path() -> Path:
    if not (SAMPLE / "capture.json").is_file():
        pytest.fail(f"the sample capture is missing at {SAMPLE} (it ships in the repository: a damaged checkout?)")
    return SAMPLE


@pytest.fixture
def sample_copy(tmp_path, sample_path) -> Path:
    """A writable copy of the sample capture (masks and capture.json; footage linked)."""
    dst = tmp_path / "capture"
    shutil.copytree(sample_path, dst, ignore=shutil.ignore_patterns("footage"))
    (dst / "footage").mkdir()
    for f in (sample_path / "footage").iterdir():
        os.symlink(f, dst / "footage" / f.name)
    return dst


@pytest.fixture
def blender():
    """A fresh empty Blender session with the add-on registered."""
    import bpy

    from addon import blender as layer

    bpy.ops.wm.read_factory_settings(use_empty=True)
    layer.register()
    try:
        yield bpy
    finally:
        layer.unregister()


# Walks and a run of other subjects than the test captures' (those use subject 2 and 09_01): motion and proportions
# the database has not seen, as a user's players.
WALKS_DB_CLIPS = ["data/mocap/cmu_mb/07_01.bvh", "data/mocap/cmu_mb/08_01.bvh", "data/mocap/cmu_mb/07_04.bvh",
                  "data/mocap/cmu_mb/09_05.bvh"]


@pytest.fixture(scope="session")
def walks_db(tmp_path_factory):
    """A small pose database (about 5,000 entries) built by the real builder, shared by the estimation tests."""
    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import BuildConfig

    out = tmp_path_factory.mktemp("walks-db") / "walks.stpdb"
    return build_database(BuildConfig(clips=WALKS_DB_CLIPS, azimuths=12, elevations=(12.0, 28.0)), out, log=lambda _l: None)


# The joints a pose gets wrong when it misses the motion; a body's trunk is near its mean pose in any frame.
LIMB_ENDS = ("l_wrist", "r_wrist", "l_ankle", "r_ankle")


def naive_reference(gt):
    """The naive answer an accuracy bound must be below: each player's mean pelvis-relative pose of the truth,
    placed at his true pelvis in every frame. It knows where he is, which way he faces and his build, only not
    how he moves (its pelvis-relative and world MPJPE are equal)."""
    from addon.core.results.joints import JointsFile, PlayerTrack

    return JointsFile({pid: PlayerTrack(t.frames, (t.positions - t.positions[:, :1]).mean(axis=0) + t.positions[:, :1])
                       for pid, t in gt.players.items()})


def limb_end_error_mm(gt, result, pid="1"):
    """Mean world distance (mm) of the wrists and ankles from the truth over the frames the result fitted."""
    import numpy as np

    from addon.core.skeleton import FIT_JOINTS

    truth, track = gt.players[pid], result.players[pid]
    at = np.searchsorted(truth.frames, track.frames)
    ends = [FIT_JOINTS.index(j) for j in LIMB_ENDS]
    return float(np.linalg.norm(track.positions[:, ends] - truth.positions[at][:, ends], axis=-1).mean() * 1000.0)


# Measured in a full run (CI at this commit's parent): after the last test, the interpreter's exit hung in bpy's C++
# static destructors: sound.cc's GlobalState destroys a condition variable its delayed audio-device-close thread
# still waits on (gdb: pthread_cond_destroy in GlobalState::~GlobalState, called from exit()). Single test files
# exit cleanly. Once pytest has reported, the session leaves without running those destructors.
_exit_status = {"code": None}


def pytest_sessionfinish(session, exitstatus):
    _exit_status["code"] = int(exitstatus)


def pytest_unconfigure(config):
    if "bpy" not in sys.modules or _exit_status["code"] is None:
        return
    try:
        from addon import blender as layer

        layer.unregister()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_exit_status["code"])
