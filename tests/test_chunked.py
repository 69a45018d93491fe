"""A match in chunks on Dask (addon/core/estimate/chunked.py): a LocalCluster of two workers against one process.

A generated capture with 4 players over 300 frames. The chunked run must equal the single-process run in the
initial and consistency stages, and be as accurate in the final one (equal to it when a player's track is one
window); a worker killed mid-run changes nothing; a second run does no work; a missing mask fails only its window;
the optimisation makes its views from the silhouettes the initial parts kept, without a mask.
"""
import json
import os
import re
import signal

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

CLIPS = ["data/mocap/cmu_mb/01_01.bvh", "data/mocap/cmu_mb/02_05.bvh", "data/mocap/cmu_mb/03_03.bvh",
         "data/mocap/cmu_mb/02_10.bvh"]  # all 12 s or longer, none in walks_db
FRAMES = 300
CHUNK = 100
OVERLAP = 10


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


SEQUENCE_OVERLAP = 50


def _run(client, match, walks_db, settings, out, progress=None, chunk=CHUNK, lengths_frames=FRAMES,
         sequence_frames=CHUNK):
    """Windows of CHUNK frames; the bone lengths refined on all of a player's three windows (on this small
    database one window's lengths leave the fit up to 9 mm less accurate than one process's, measured), the
    initial stage in windows of CHUNK frames with every player, the sequence stage in blocks of
    ``sequence_frames`` reaching SEQUENCE_OVERLAP frames into their neighbours."""
    from addon.core.estimate.chunked import run_chunked

    return run_chunked(match, out, walks_db.path, client, settings, chunk_frames=chunk, overlap=OVERLAP,
                       progress=progress, lengths_frames=lengths_frames, initial_frames=CHUNK,
                       sequence_frames=sequence_frames, sequence_overlap=SEQUENCE_OVERLAP)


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
    from addon.core.estimate.chunked import load_part

    parts = tmp_path / "result.json.parts"
    joints = summary["joints"]
    assert sorted(joints.players) == ["1", "2", "3", "4"]
    # exactly the single-process stages: the halo, the merge step, and the sequence stage in blocks of 100 frames
    # (a Viterbi's best path forgets its start within a few frames: 50 frames of overlap make the seams exact here)
    assert summary["stages"]["sequence"]["tasks"] == 4 * (FRAMES // CHUNK)
    for stage in ("initial", "consistent"):
        for pid, (frames, d) in _differences(single, joints, stage).items():
            assert len(frames) == len(single.extra["stages"][stage][pid]["frames"]), (stage, pid)
            assert d.max() < 1e-3, (stage, pid, d.max())
    assert summary["stages"]["initial"]["tasks"] == FRAMES // CHUNK  # every player's masks decoded once per window
    assert summary["stages"]["lengths"]["tasks"] == 12 and summary["stages"]["optimise"]["tasks"] == 12
    # The final stage: windows of eq. 4 do not reach the one-process optimum frame for frame (one process takes
    # Levenberg-Marquardt steps over the whole sequence, with one damping and one camera shift per camera for all
    # of it, and refines the lengths on every frame), but they are as accurate: per player, against the truth,
    # no more than 5 mm worse than one process (the windows the lengths pass fitted go on from its fit, so at these
    # 3 iterations they may come out nearer the truth: 6.8 mm for one player, measured); and far nearer one
    # process's final fit than its consistent poses are (an optimisation that did nothing, or another fit, fails
    # that).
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
        s_final = single.extra["stages"]["final"][pid]
        s_cons = single.extra["stages"]["consistent"][pid]
        keep = np.isin(s_cons["frames"], s_final["frames"])
        moved = np.linalg.norm(np.asarray(s_cons["positions"])[keep] - np.asarray(s_final["positions"]), axis=-1)
        moved = moved.mean() * 1000.0  # how far the optimisation moves the poses in one process
        print(f"player {pid}: final vs one process {d[~near].mean():.1f} mm away from seams, {d[near].mean():.1f} mm "
              f"at seams (the optimisation moves them {moved:.1f} mm); pelvis-relative error {errors[0]:.1f} mm in "
              f"one process, {errors[1]:.1f} mm chunked")
        assert errors[1] < errors[0] + 5.0, pid
        assert d.mean() < 0.5 * moved, (pid, d.mean(), moved)
        # one skeleton per player: the same bone lengths in every frame of every window
        from addon.core.skeleton import FIT_SKELETON

        lengths = FIT_SKELETON.segment_lengths(joints.players[pid].positions)
        assert np.ptp(lengths, axis=0).max() < 1e-5, pid
        # one girth per player, as one process measures one: every window fits the lengths pass's mean girth
        widths = {float(load_part(p)[1]["body_width"]) for p in parts.glob(f"optimise-p{pid}-*.npz")}
        assert len(widths) == 1 and joints.players[pid].extra["final"]["body_width"] == round(widths.pop(), 4)
    # a window the lengths pass fitted starts from that fit (every window here: lengths_frames covers the track),
    # so that it does not repeat the descent: eq. 4 at its start is nearer where the lengths pass ended than where
    # it began (a start from the consistent poses again, even with the refined lengths, is near where it began)
    metas = {(m["kind"], m["window"]["player"], m["window"]["start"]): m
             for m in (load_part(p, fields=())[1] for p in parts.glob("*.npz")) if m["kind"] in ("lengths", "optimise")}
    warm = [k for k, m in metas.items() if k[0] == "optimise" and m.get("warm_start")]
    assert len(warm) == 12
    for k in warm:
        first = metas[("lengths",) + k[1:]]
        assert metas[k]["energy_before"] < 0.5 * (first["energy_before"] + first["energy_after"]), k
    # the parts are kept: a second run does no work and writes the same result
    first = out.read_bytes()
    again = _run(cluster, match, walks_db, settings, out)
    assert again["computed"] == 0 and again["skipped"] == again["tasks"]
    for pid, track in joints.players.items():
        assert np.allclose(again["joints"].players[pid].positions, track.positions)
    assert json.loads(out.read_bytes())["stages"] == json.loads(first)["stages"]
    # result.json is streamed from the text the tasks wrote beside their parts; without that text the client
    # writes it from the parts' arrays (json.dumps, as pipeline.run writes it): the same bytes but the timings
    texts = list(parts.glob("*.txt"))
    assert len(texts) == len(list(parts.glob("*.npz")))
    for path in texts:
        path.unlink()
    slow = _run(cluster, match, walks_db, settings, out)
    assert slow["computed"] == 0

    def untimed(data: bytes) -> bytes:
        return re.sub(rb'"timings": \{"total_s": [0-9.]+\}', b"", data)

    assert untimed(out.read_bytes()) == untimed(first)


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


def test_a_track_of_one_window_is_the_one_process_fit(match, walks_db, settings, single, cluster, tmp_path):
    """A player whose track fits in one window is optimised in one pass with the lengths refined, from views made
    of the initial parts' silhouettes: exactly the one-process optimisation."""
    summary = _run(cluster, match, walks_db, settings, tmp_path / "result.json", chunk=FRAMES,
                   sequence_frames=FRAMES)
    assert not summary["failed"] and "lengths" not in summary["stages"]
    joints = summary["joints"]
    for stage in ("initial", "consistent", "final"):
        for pid, (frames, d) in _differences(single, joints, stage).items():
            assert len(frames) == len(single.extra["stages"][stage][pid]["frames"]), (stage, pid)
            # d is in mm: 10 um is float noise between a worker and this process (up to 1.6 um measured with w_DB
            # 0.025, 1 um the bound before), while any real difference in the optimisation is millimetres
            assert d.max() < 1e-2, (stage, pid, d.max())
    for pid, track in single.players.items():
        assert np.allclose(joints.players[pid].extra["final"]["bone_lengths"], track.extra["final"]["bone_lengths"])
        # the measured girth is stored as one process stores it
        assert joints.players[pid].extra["final"]["body_width"] == track.extra["final"]["body_width"]
        # and the consistency stage's per-frame record (its labelling, criterion, chosen combination)
        ours, theirs = joints.players[pid].extra["consistent"], track.extra["consistent"]
        assert list(ours) == list(theirs) and all(ours[k] == theirs[k] for k in theirs if k != "global")


def test_the_optimisation_reads_no_mask(match, walks_db, settings, tmp_path):
    """The initial part keeps each camera-frame's silhouette: with the masks gone, eq. 4 fits the same poses."""
    import shutil
    from pathlib import Path

    from addon.core.estimate.chunked import Window, initial_task, load_part, optimise_task, sequence_task

    capture = tmp_path / "capture"
    shutil.copytree(match, capture)
    window = Window(1, 1, 40)
    init_part, seq_part = str(tmp_path / "initial.npz"), str(tmp_path / "sequence.npz")
    done = initial_task(str(capture), str(walks_db.path), [window], settings, [init_part])
    assert not done.get("errors") and done["frames"] == 40
    assert "error" not in sequence_task(str(capture), str(walks_db.path), 1, [init_part], settings, seq_part)
    arrays, _meta = load_part(Path(init_part))
    assert len(arrays["view0_frames"]) == len(arrays["frames"]) and len(arrays["view1_frames"]) > 0
    with_masks = str(tmp_path / "with.npz")
    assert "error" not in optimise_task(str(capture), str(walks_db.path), window, 0, [init_part], seq_part, settings,
                                        with_masks)
    shutil.rmtree(capture / "masks")
    without = str(tmp_path / "without.npz")
    done = optimise_task(str(capture), str(walks_db.path), window, 0, [init_part], seq_part, settings, without)
    assert "error" not in done, done
    a, b = load_part(Path(with_masks))[0], load_part(Path(without))[0]
    assert len(a["frames"]) == len(arrays["frames"]) and np.array_equal(a["positions"], b["positions"])


def test_views_from_a_part_equal_views_from_the_masks(match):
    from addon.core.capture.format import Capture
    from addon.core.estimate.chunked import pack_views, unpack_views
    from addon.core.estimate.initial import observe
    from addon.core.estimate.optimise import prepare_views

    capture = Capture.open(match)
    frames = np.arange(1, 61)
    observations = observe(capture, [1, 2], range(1, 61))
    parts = [pack_views(observations, 2, capture.cameras, frames[:25]),  # two windows' parts
             pack_views(observations, 2, capture.cameras, frames[25:])]
    seen = np.ones((len(frames), len(capture.cameras)), bool)
    from_masks = prepare_views(capture, 2, frames, seen)
    from_parts = prepare_views(capture, 2, frames, seen, observations=unpack_views(parts, 2, capture.cameras))
    compared = 0
    for row_a, row_b in zip(from_masks, from_parts):
        for a, b in zip(row_a, row_b):
            assert (a is None) == (b is None)
            if a is not None:
                for name in ("dt", "cells", "base_dirs", "shift_dirs"):
                    assert np.array_equal(getattr(a, name), getattr(b, name)), name
                assert (a.origin, a.size, a.scale) == (b.origin, b.size, b.scale)
                compared += 1
    assert compared > 100


def test_lengths_windows_spread_over_the_track():
    from addon.core.estimate.chunked import Window, lengths_windows

    track = [Window(1, 1 + 100 * k, 100 * (k + 1)) for k in range(10)]
    assert lengths_windows(track[:1], 1000) == []  # one window: its own optimisation refines the lengths
    assert lengths_windows(track, 0) == []  # the sequence's robust lengths
    assert lengths_windows(track, 100) == [track[4]] or lengths_windows(track, 100) == [track[5]]
    picked = lengths_windows(track, 300)
    assert len(picked) == 3 and picked[0].start > 1 and picked[-1].end < 1000  # spread, not the first three
    assert lengths_windows(track, 5000) == track


def test_json_items_writes_what_json_dumps_writes(match):
    """The tasks' vectorised JSON text of result.json's lists is byte for byte json.dumps's of the rounded lists:
    on the capture's truth, on numbers of every size (those Python writes in exponent notation), NaN, infinities,
    -0.0, integers and booleans."""
    from addon.core.estimate.chunked import json_items, json_strings
    from addon.core.results.joints import read_joints

    def dumps(values, decimals):
        v = np.asarray(values)
        v = np.round(v, decimals) if decimals is not None else v.astype(np.int64)
        return json.dumps(v.tolist())[1:-1].encode()

    truth = read_joints(match / "gt.json").players["1"]
    rng = np.random.default_rng(3)
    odd = rng.normal(size=(300, 15, 3)) * 10.0 ** rng.integers(-9, 5, size=(300, 15, 3))
    odd.reshape(-1)[:6] = [np.nan, np.inf, -np.inf, -0.0, -1e-9, 12.0]
    for decimals in (2, 3, 4, 5, 6):
        for values in (truth.positions, odd, odd[:, 0], odd[:, :, 1]):
            assert json_items(values, decimals) == dumps(values, decimals), decimals
    assert json_items(truth.frames) == dumps(truth.frames, None)
    flips = rng.random((40, 2)) > 0.5
    assert json_items(flips) == dumps(flips, None)
    assert json_items(np.zeros(0)) == b"" and json_items(-np.arange(12).reshape(3, 4)) == dumps(-np.arange(12).reshape(3, 4), None)
    assert json_strings(["start", "temporal", "temporal"]) == b'"start", "temporal", "temporal"'


def test_sequence_blocks_are_whole_initial_windows():
    from addon.core.estimate.chunked import sequence_blocks

    assert sequence_blocks(1, 300, 5000, 100) == [(1, 300)]  # a short track: chosen whole
    assert sequence_blocks(1, 1000, 250, 100) == [(1, 300), (301, 600), (601, 900), (901, 1000)]
    blocks = sequence_blocks(7, 135006, 5000, 100)
    assert len(blocks) == 27 and blocks[0] == (7, 5006) and blocks[-1][1] == 135006
    assert all(b[0] == a[1] + 1 for a, b in zip(blocks, blocks[1:]))
