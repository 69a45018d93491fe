"""A match in chunks on Dask (addon/core/estimate/chunked.py): a LocalCluster of two workers against one process.

A generated capture with 4 players over 300 frames. The chunked run must equal the single-process run in the
initial and consistency stages, and be as accurate in the final one; a worker killed mid-run changes nothing; a
second run does no work; a missing mask fails only its window.
"""
import json
import os
import signal

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

CLIPS = ["data/mocap/cmu_mb/01_01.bvh", "data/mocap/cmu_mb/02_05.bvh", "data/mocap/cmu_mb/03_03.bvh",
         "data/mocap/cmu_mb/02_10.bvh"]  # all 12 s or longer, none in walks_db
FRAMES = 300
CHUNK = 100


@pytest.fixture(scope="module")
def match(tmp_path_factory):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    starts = [(-14.0, -15.0), (-10.0, -19.0), (-17.0, -12.0), (-11.0, -12.0)]  # in view of both cameras
    players = [PlayerSpec(k + 1, clip, start_xy=xy, heading_deg=90.0 * k) for k, (clip, xy) in enumerate(zip(CLIPS, starts))]
    return generate_capture(CaptureSpec(players, n_frames=FRAMES, n_cameras=2, seed=11, footage=None),
                            tmp_path_factory.mktemp("match") / "capture")


@pytest.fixture(scope="module")
def settings():
    from addon.core.estimate.settings import EstimateSettings

    return EstimateSettings(iterations=3)  # fewer iterations: the comparison, not the accuracy


@pytest.fixture(scope="module")
def single(match, walks_db, settings, tmp_path_factory):
    from addon.core.estimate.pipeline import run

    out = tmp_path_factory.mktemp("single") / "result.json"
    return run(match, out, walks_db.path, settings)


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client, LocalCluster

    from addon.core.estimate.chunked import quiet_workers

    quiet_workers()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc, Client(lc) as client:
        yield client


def _run(client, match, walks_db, settings, out, progress=None):
    from addon.core.estimate.chunked import run_chunked

    return run_chunked(match, out, walks_db.path, client, settings, chunk_frames=CHUNK, overlap=20, progress=progress)


def _differences(a, b, stage):
    """Per frame mean joint distance (mm) between two results' stage, over the frames both have."""
    out = {}
    for pid, sa in a.extra["stages"][stage].items():
        sb = b.extra["stages"][stage][pid]
        fa, fb = np.asarray(sa["frames"]), np.asarray(sb["frames"])
        common = np.intersect1d(fa, fb)
        pa = np.asarray(sa["positions"])[np.isin(fa, common)]
        pb = np.asarray(sb["positions"])[np.isin(fb, common)]
        out[pid] = (common, np.linalg.norm(pa - pb, axis=-1).mean(axis=1) * 1000.0)
    return out


def test_chunked_run_matches_one_process_survives_a_killed_worker_and_resumes(match, walks_db, settings, single,
                                                                              cluster, tmp_path):
    out = tmp_path / "result.json"
    pids = list(cluster.run(os.getpid).values())
    killed = []

    def kill_one_worker(done, total):  # after a few tasks, one worker dies with its task
        if done == 3 and not killed:
            os.kill(pids[0], signal.SIGKILL)
            killed.append(pids[0])

    summary = _run(cluster, match, walks_db, settings, out, progress=kill_one_worker)
    assert killed and not summary["failed"]
    joints = summary["joints"]
    assert sorted(joints.players) == ["1", "2", "3", "4"]
    for stage in ("initial", "consistent"):  # exactly the single-process stages: the halo and the merge step
        for pid, (frames, d) in _differences(single, joints, stage).items():
            assert len(frames) == len(single.extra["stages"][stage][pid]["frames"]), (stage, pid)
            assert d.max() < 1e-3, (stage, pid, d.max())
    # The final stage: windows of eq. 4 do not reach the one-process optimum frame for frame (the whole
    # sequence's Levenberg-Marquardt takes other steps: measured 11-27 mm apart per frame, at and away from the
    # seams alike), but they are as accurate: per player, against the truth, within 5 mm of one process.
    from addon.core.results.joints import read_joints

    truth = read_joints(match / "gt.json")
    seams = [CHUNK * k + 1 for k in range(1, FRAMES // CHUNK)]
    for pid, (frames, d) in _differences(single, joints, "final").items():
        near = np.min(np.abs(frames[:, None] - np.array(seams)[None] + 0.5), axis=1) <= 10
        errors = []
        for result in (single, joints):
            track = result.players[pid]
            gt = np.stack([truth.players[pid].at(f) for f in track.frames])
            rel = (track.positions - track.positions[:, :1]) - (gt - gt[:, :1])
            errors.append(np.linalg.norm(rel, axis=-1).mean() * 1000.0)
        print(f"player {pid}: final vs one process {d[~near].mean():.1f} mm away from seams, {d[near].mean():.1f} mm "
              f"at seams; pelvis-relative error {errors[0]:.1f} mm in one process, {errors[1]:.1f} mm chunked")
        assert abs(errors[1] - errors[0]) < 5.0, pid
        assert d.mean() < 40.0, pid
    # the parts are kept: a second run does no work and writes the same result
    first = out.read_bytes()
    again = _run(cluster, match, walks_db, settings, out)
    assert again["computed"] == 0 and again["skipped"] == again["tasks"]
    for pid, track in joints.players.items():
        assert np.allclose(again["joints"].players[pid].positions, track.positions)
    assert json.loads(out.read_bytes())["stages"] == json.loads(first)["stages"]


def test_a_missing_mask_fails_only_its_window(match, walks_db, settings, cluster, tmp_path):
    import shutil

    capture = tmp_path / "capture"
    shutil.copytree(match, capture)
    (capture / "masks" / "cam_left" / f"{150:06d}.png").unlink()  # inside the second window of every player
    summary = _run(cluster, capture, walks_db, settings, tmp_path / "result.json")
    assert summary["failed"] and all("000150.png" in e or "missing" in e for e in summary["failed"])
    joints = summary["joints"]
    assert sorted(joints.players) == ["1", "2", "3", "4"]  # the other windows still finished
    for pid, track in joints.players.items():
        assert track.frames.min() <= 100 and track.frames.max() >= 201 and not np.isin(150, track.frames)
    assert joints.extra["missing"] and all("reason" in m for m in joints.extra["missing"])
