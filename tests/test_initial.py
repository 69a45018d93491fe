"""Initial pose estimation on small synthetic captures rendered by the project's own generator.

The test database holds other clips than the capture's (02_01 is left out), and the capture's body differs
from the database's template (scaled, inflated), as real players do.
"""
import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import LIMB_ENDS, ROOT, limb_end_error_mm, naive_reference
from addon.core.capture.camera import Camera
from addon.core.capture.format import UNKNOWN_LABEL, Capture
from addon.core.database.format import PoseDatabase
from addon.core.estimate.initial import InitialSettings, _translation_jacobian, estimate_initial, observe
from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
from addon.core.estimate.matching import Matcher
from addon.core.results.metrics import score
from addon.core.skeleton import FIT_JOINTS, FIT_SKELETON

@pytest.fixture(scope="module")
def test_db(walks_db):
    return walks_db


@pytest.fixture(scope="module")
def walk_capture(tmp_path_factory):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    out = tmp_path_factory.mktemp("initial-cap") / "walk"
    spec = CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=25.0)], n_frames=50, n_cameras=3,
                       seed=5, footage=None)
    return generate_capture(spec, out)


def truth_cameras(path):
    doc = json.loads((path / "truth_cameras.json").read_text())
    return {c["name"]: Camera.from_dict({k: c[k] for k in ("name", "width", "height", "K", "dist", "R", "t")}) for c in doc["cameras"]}


def run(capture_path, db, window=5, **settings):
    cap = Capture.open(capture_path)
    return cap, estimate_initial(cap, db, 1, InitialSettings(window=window, **settings))


def test_2d_joints_land_within_a_few_grid_cells_of_the_truth(walk_capture, test_db):
    """The chosen hypotheses' joints in the images, against the truth and against the naive reference projected."""
    cap, res = run(walk_capture, test_db)
    truth = truth_cameras(walk_capture)
    gt = read_joints(walk_capture / "gt.json")
    naive = naive_reference(gt).players["1"]
    errors, naive_errors = [], []  # per camera-frame: each joint's distance in grid cells
    for i, frame in enumerate(res.frames):
        for c, name in enumerate(res.cameras):
            if res.entries[i, c] < 0:
                continue
            true_uv = truth[name].project(gt.players["1"].at(frame))
            height = (cap.read_mask(name, int(frame)) == 1).any(axis=1).sum()
            cell = height / 40.0  # the grid spans the silhouette's height in 40 cells
            for uv, out in ((res.joints2d[i, c], errors), (truth[name].project(naive.at(frame)), naive_errors)):
                # a silhouette cannot tell left from right: compare with the better labelling
                variants = [FIT_SKELETON.swap_limbs(uv, arms=a, legs=l) for a in (0, 1) for l in (0, 1)]
                out.append(min((np.linalg.norm(v - true_uv, axis=-1) for v in variants), key=np.mean) / cell)
    errors, naive_errors = np.array(errors), np.array(naive_errors)
    assert np.median(errors.mean(axis=1)) < 1.5, np.median(errors.mean(axis=1))  # measured 1.06 cells
    # The naive pose stands on the true pelvis, so its trunk is exact (0.97 cells over all joints): the wrists and
    # ankles tell whether the motion was seen (measured 1.11 cells, the naive pose 2.46).
    ends = [FIT_JOINTS.index(j) for j in LIMB_ENDS]
    end_error, naive_end_error = np.median(errors[:, ends].mean(axis=1)), np.median(naive_errors[:, ends].mean(axis=1))
    assert end_error < 0.65 * naive_end_error, (end_error, naive_end_error)


def test_3d_error_is_bounded_and_every_frame_is_fitted(walk_capture, test_db):
    _cap, res = run(walk_capture, test_db)
    gt = read_joints(walk_capture / "gt.json")
    fit, naive_fit = JointsFile({"1": PlayerTrack(res.frames, res.positions)}), naive_reference(gt)
    s, naive = score(gt, fit), score(gt, naive_fit)
    assert s["coverage"] == 1.0
    # measured 51.4 and 64.6 mm against the naive pose's 74.5 (it stands on the true pelvis: world = relative)
    assert s["mpjpe_mm"] < naive["mpjpe_mm"] - 15.0 and s["rr_mpjpe_mm"] < naive["rr_mpjpe_mm"] - 5.0, (s, naive)
    # the wrists and ankles: measured 52 mm against the naive pose's 173
    assert limb_end_error_mm(gt, fit) < 0.5 * limb_end_error_mm(gt, naive_fit), limb_end_error_mm(gt, fit)
    assert res.angles.swing.shape == (50, 15, 2)  # ready for the later stages
    assert np.abs(FIT_SKELETON.forward(res.angles) - res.positions).max() < 1e-6


def test_space_time_window_beats_the_single_frame_match(walk_capture, test_db):
    gt = read_joints(walk_capture / "gt.json")
    rr, ends = {}, {}
    for window in (1, 5):  # each frame's pose by triangulation alone, so that the window's matching decides
        _cap, res = run(walk_capture, test_db, window, prior_weight=0.0)
        fit = JointsFile({"1": PlayerTrack(res.frames, res.positions)})
        rr[window], ends[window] = score(gt, fit)["rr_mpjpe_mm"], limb_end_error_mm(gt, fit)
    # measured 64.7 against 66.2 mm, the wrists and ankles 52.5 against 56.0 mm; the naive pose 74.5 and 173 mm
    assert rr[5] < rr[1] - 1.0 and ends[5] < ends[1] - 2.0, (rr, ends)
    assert rr[5] < score(gt, naive_reference(gt))["rr_mpjpe_mm"] - 5.0, rr


def test_camera_shift_recovers_an_injected_calibration_offset(walk_capture, test_db, tmp_path):
    shifted = tmp_path / "shifted"
    shutil.copytree(walk_capture, shifted)
    meta = json.loads((shifted / "capture.json").read_text())
    meta["cameras"][0]["K"][0][2] += 8.0  # the calibration says the principal point is 8 px right of the truth
    (shifted / "capture.json").write_text(json.dumps(meta))
    cap0, base = run(walk_capture, test_db)
    cap1, moved = run(shifted, test_db)
    assert np.array_equal(base.frames, moved.frames)
    same = (base.entries == moved.entries).all(axis=1)  # frames that chose the same hypotheses
    assert same.mean() > 0.6
    # observed = model - 8 px in x in camera 0; only the part no 3D translation explains is recoverable
    expected = []
    for i in np.flatnonzero(same):
        J = np.concatenate([_translation_jacobian(cap1.camera(n), moved.positions[i, 0]) for n in moved.cameras])
        s_true = np.zeros(2 * len(moved.cameras))
        s_true[0] = -8.0
        expected.append(s_true - J @ np.linalg.lstsq(J, s_true, rcond=None)[0])
    recovered = (moved.shifts[same] - base.shifts[same]).reshape(same.sum(), -1)
    assert np.abs(recovered.mean(axis=0) - np.mean(expected, axis=0)).max() < 1.5
    assert np.linalg.norm(np.mean(expected, axis=0)) > 3.0  # the test is not trivially satisfied


def test_occluded_and_absent_cameras(walk_capture, test_db, tmp_path):
    occluded = tmp_path / "occluded"
    shutil.copytree(walk_capture, occluded)
    cap = Capture.open(occluded)
    names = cap.camera_names
    # frame 10: the player is hidden behind unknown foreground in one camera
    labels = cap.read_mask(names[0], 10)
    labels[labels == 1] = UNKNOWN_LABEL
    cap.write_mask(names[0], 10, labels)
    # frame 12: the player is missing from two of the three cameras
    for name in names[:2]:
        cap.write_mask(name, 12, np.zeros((cap.camera(name).height, cap.camera(name).width), np.uint16))
    cap, res = run(occluded, test_db)
    i10 = list(res.frames).index(10)
    assert res.entries[i10, 0] == -1 and (res.entries[i10, 1:] >= 0).all()
    assert 12 not in res.frames and 11 in res.frames  # one camera alone gives no pose: not fitted, never made up


def test_estimate_command_writes_a_result(walk_capture, test_db, tmp_path):
    out = tmp_path / "result.json"
    run_cli = lambda *a: subprocess.run([sys.executable, "-m", "addon.cli", *map(str, a)], capture_output=True,
                                        text=True, cwd=ROOT, timeout=600)
    done = run_cli("estimate", walk_capture, "--out", out, "--database", test_db.path, "--stages", "initial")
    assert done.returncode == 0, done.stderr
    result = read_joints(out)
    data = json.loads(out.read_text())
    assert data["stage"] == "initial" and set(data["stages"]) == {"initial"}
    assert len(result.players["1"].frames) == 50
    assert set(data["players"]["1"]["initial"]["cameras"]) == {"cam_left", "cam_centre", "cam_right"}
    scored = run_cli("score", walk_capture / "gt.json", out)
    assert scored.returncode == 0 and "MPJPE" in scored.stdout
    refused = run_cli("estimate", walk_capture, "--out", tmp_path / "x.json", "--database", test_db.path,
                      "--stages", "initial,polish")
    assert refused.returncode == 2 and "polish" in refused.stderr and "Traceback" not in refused.stderr
    assert not (tmp_path / "x.json").exists()


@pytest.mark.parametrize("factor", [1.0, 1.2])
def test_each_hypothesis_implies_the_players_bone_lengths(tmp_path, test_db, factor):
    """The lengths each camera's hypothesis implies on its own (its entry's segments at the player's scale) follow
    the player's size: a body with limbs and torso 1.2 times as long gets lengths 1.2 times as long, where
    answering the database's own lengths would be 20 % off on one of the two."""
    from addon.synthesis import PROPORTIONS, CaptureSpec, PlayerSpec, generate_capture
    from addon.core.estimate.optimise import _LENGTH_GROUPS, start_lengths

    body = {"proportions": {k: factor for k in PROPORTIONS}, "width": 1.0, "inflate_m": 0.01}
    spec = CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=25.0, **body)], n_frames=30,
                       n_cameras=3, seed=5, footage=None)
    path = generate_capture(spec, tmp_path / "walk")
    _cap, res = run(path, test_db)
    implied = res.hypothesis_lengths
    assert implied.shape == res.entries.shape + (15,)
    assert np.isnan(implied[res.entries < 0]).all() and np.isfinite(implied[res.entries >= 0]).all()
    truth = FIT_SKELETON.segment_lengths(read_joints(path / "gt.json").players["1"].positions).mean(axis=0)
    scaled = sorted({j for k in PROPORTIONS for j in (FIT_JOINTS.index(n) for n in PROPORTIONS[k])})
    ratio = start_lengths(res.positions, res.error, implied, "hypotheses")[scaled].sum() / truth[scaled].sum()
    # measured 0.991 and 0.948 (the triangulated 0.990 and 0.950: the database's bodies have no limbs that long
    # for their hips and head); the database's own lengths would give 0.83 for the longer body
    assert abs(ratio - 1.0) < 0.07, ratio
    # the median per length group, left and right together; "blend" is the geometric mean with the triangulated
    rows = implied[res.entries >= 0]
    group = _LENGTH_GROUPS[2]
    assert np.allclose(start_lengths(res.positions, res.error, implied, "hypotheses")[group],
                       np.median(rows[:, group]))
    triangulated = start_lengths(res.positions, res.error, implied, "median")
    assert np.allclose(start_lengths(res.positions, res.error, implied, "blend"),
                       np.sqrt(triangulated * start_lengths(res.positions, res.error, implied, "hypotheses")))
    scaled = start_lengths(res.positions, res.error, implied, "scaled")
    assert np.allclose(scaled[1:] / triangulated[1:], scaled[5] / triangulated[5])  # the triangulated proportions
    assert np.isclose(scaled[1:].sum(), start_lengths(res.positions, res.error, implied, "hypotheses")[1:].sum())
    # without them (a result read back) every rule starts from the triangulated lengths
    assert np.array_equal(start_lengths(res.positions, res.error, None, "blend"), triangulated)
