"""Shared fixtures. Tests use the real bpy module, real files and the sample capture shipped in tests/data."""
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"  # what the tests read ships with the repository (tests/data/README.md)
SAMPLE = DATA / "s02_walk_3cam"

# bpy must not write into ~/.config/blender; set before any test imports it.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="spacetime-test-blender-"))
sys.path.insert(0, str(ROOT))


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
    from addon.blender.database_build import BuildConfig, build_database

    out = tmp_path_factory.mktemp("walks-db") / "walks.stpdb"
    return build_database(BuildConfig(clips=WALKS_DB_CLIPS, azimuths=12, elevations=(12.0, 28.0)), out, log=lambda _l: None)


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
