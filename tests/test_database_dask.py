"""A database build on Dask (``build_database(scheduler=...)``, ``database_builder.build --scheduler``): one task
per clip on a LocalCluster of two worker processes, each with its own bpy, returning its chunk to the client.

The database must equal the one built in one process; a build cancelled after its first chunk stops its workers
and the next build continues from that chunk; a bad scheduler spec fails at once with one line.
"""
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT

distributed = pytest.importorskip("distributed")

# a MotionBuilder clip and a Daz one (it takes the MotionBuilder subject's proportions): 27 and 76 frames at 25 fps
CLIPS = [str(ROOT / "data" / "mocap" / "cmu_mb" / "09_03.bvh"), "data/mocap/cmu_daz/10_03.bvh"]


def _config():
    from addon.core.database.build_plan import BuildConfig

    return BuildConfig(clips=list(CLIPS), azimuths=2, elevations=(15.0,), prune_mm=0.0)


def _spawned_workers() -> list:
    """This process's children that multiprocessing spawned (a LocalCluster's workers), still running."""
    import psutil

    alive = []
    for child in psutil.Process().children(recursive=True):
        try:
            if child.status() != psutil.STATUS_ZOMBIE and "spawn_main" in " ".join(child.cmdline()):
                alive.append(child)
        except psutil.Error:  # gone meanwhile
            pass
    return alive


def test_a_build_on_dask_equals_the_one_process_build_and_resumes(tmp_path):
    from addon.blender.database_build import build_database, build_steps

    single = build_database(_config(), tmp_path / "single.stpdb", log=lambda _l: None)

    out = tmp_path / "dask.stpdb"
    seen = []
    steps = build_steps(_config(), out, progress=lambda done, total: seen.append(done), log=lambda _l: None,
                        scheduler="local:2")
    while not seen:  # a clip's chunk is back: the build yields after each, even when both come back at once
        next(steps)
    steps.close()  # what Esc in the operator and Ctrl-C on the command line do
    assert not _spawned_workers(), "the LocalCluster's worker processes outlived the cancelled build"
    assert len(list((tmp_path / "dask.stpdb.work").glob("*.npz"))) == len(seen) and not out.exists()

    resumed = []
    db = build_database(_config(), out, progress=lambda done, total: resumed.append(done), log=lambda _l: None,
                        scheduler="local:2")
    assert resumed[0] == seen[-1]  # the finished chunks count at once, without rendering
    assert not _spawned_workers()
    assert db.n_entries == single.n_entries > 0
    assert {k: v for k, v in db.header.items() if k != "created"} == \
           {k: v for k, v in single.header.items() if k != "created"}
    for name in single.arrays:
        assert np.array_equal(np.asarray(db.arrays[name]), np.asarray(single.arrays[name]), equal_nan=True), name


def test_a_bad_scheduler_fails_with_one_line(tmp_path):
    from addon.blender.database_build import build_database
    from addon.core.errors import DatabaseError

    with pytest.raises(DatabaseError, match=r"^--scheduler takes local:N or tcp://HOST:PORT, not 'local'$"):
        build_database(_config(), tmp_path / "x.stpdb", scheduler="local")
    with pytest.raises(DatabaseError, match="local:N takes 1 to 512 workers"):
        build_database(_config(), tmp_path / "x.stpdb", scheduler="local:0")
    assert not (tmp_path / "x.stpdb.work").exists()  # refused before anything was planned or written

    for args, message in [(["--scheduler", "udp://somewhere"], "error: --scheduler takes local:N or tcp://HOST:PORT, "
                                                                "not 'udp://somewhere'"),
                          (["--scheduler", "local:2", "--jobs", "2"], "error: --scheduler and --jobs 2 are exclusive")]:
        proc = subprocess.run([sys.executable, "-m", "database_builder.build", "--clips", CLIPS[0], "--azimuths", "2",
                               "--out", str(tmp_path / "cli.stpdb"), *args], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)
        assert proc.returncode == 2 and proc.stderr.startswith(message), proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
