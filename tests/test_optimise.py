"""The optimisation stage: energy terms on hand-built cases, and more accurate poses on a synthetic capture."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT
from addon.core.camera import look_at
from addon.core.capture import Capture
from addon.core.joints import JointsFile, PlayerTrack, read_joints
from addon.core.metrics import score
from addon.core.optimise import OptimiseSettings, Problem, View, optimise, prepare_views
from addon.core.pipeline import estimate
from addon.core.skeleton import FIT_JOINTS, FIT_SKELETON

CAM = look_at("c", (0.0, -40.0, 1.0), (0.0, 0.0, 1.0), 400, 300, 1000.0)


def view_of(mask: np.ndarray, cells: np.ndarray) -> View:
    dt = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32)
    ys, xs = np.nonzero(mask)
    size = float(max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1))
    K_inv = np.linalg.inv(CAM.K)
    base = np.c_[cells, np.ones(len(cells))] @ K_inv.T @ CAM.R
    return View(CAM, dt, (0, 0), size, cells.astype(float), base, -(K_inv[:, :2].T @ CAM.R))


def candidate(problem: Problem, positions: np.ndarray):
    """x and per-candidate lengths for joint positions (15, 3)."""
    pose = FIT_SKELETON.inverse(positions)
    return problem.pack(pose, np.zeros((1, 1, 2))), pose.lengths


def world_at(u: float, v: float) -> np.ndarray:
    """The point 40 m in front of the camera that projects to pixel (u, v)."""
    origin, direction = CAM.rays(np.array([u, v]))
    return origin + direction * 40.0 / direction[1]


def test_silhouette_term_costs_the_distance_outside_and_nothing_inside():
    mask = np.zeros((300, 400), bool)
    mask[100:200, 180:220] = True  # a 40 x 100 px silhouette
    problem = Problem([[view_of(mask, np.zeros((0, 2)))]], np.zeros((1, 28)), np.zeros(15), OptimiseSettings())
    inside = np.tile(world_at(200, 150), (15, 1))
    x, lengths = candidate(problem, inside)
    assert problem.terms(0, x, lengths, None, None)["E_s"][0] == pytest.approx(0.0, abs=1e-6)
    outside = np.tile(world_at(250, 150), (15, 1))  # 31 px right of the silhouette's edge (x = 219)
    x, lengths = candidate(problem, outside)
    assert problem.terms(0, x, lengths, None, None)["E_s"][0] == pytest.approx(31.0 / 100.0, abs=0.01)


def test_filling_drops_when_a_limb_joint_moves_into_an_empty_limb():
    mask = np.zeros((300, 400), bool)
    mask[100:200, 180:220] = True  # body
    mask[140:150, 220:280] = True  # an arm stretched out to the right
    ys, xs = np.nonzero(mask)
    cells = np.stack([xs, ys], axis=1)[::7]
    problem = Problem([[view_of(mask, cells)]], np.zeros((1, 28)), np.zeros(15), OptimiseSettings())
    body = np.tile(world_at(200, 150), (15, 1))
    arm_out = body.copy()
    arm_out[FIT_JOINTS.index("l_wrist")] = world_at(275, 145)
    e_in = problem.terms(0, *candidate(problem, body), None, None)["E_f"][0]
    e_out = problem.terms(0, *candidate(problem, arm_out), None, None)["E_f"][0]
    assert e_out < 0.95 * e_in  # the arm holds 13 % of the cells: their distance drops from metres to centimetres


@pytest.fixture(scope="module")
def walk(tmp_path_factory, walks_db):
    from bench.generate import CaptureSpec, PlayerSpec, generate_capture

    spec = CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=-30.0)], n_frames=36, n_cameras=2,
                       seed=11, footage=None, body_scale=1.06)
    path = generate_capture(spec, tmp_path_factory.mktemp("opt") / "walk")
    cap = Capture.open(path)
    return cap, estimate(cap, walks_db, [1], ("initial", "consistency"))["1"], read_joints(path / "gt.json")


def rr(gt, frames, positions):
    return score(gt, JointsFile({"1": PlayerTrack(frames, positions)}))["rr_mpjpe_mm"]


def test_optimisation_is_more_accurate_than_the_consistent_poses(walk, walks_db):
    cap, stages, gt = walk
    init, cons = stages["initial"], stages["consistency"]
    views = prepare_views(cap, 1, init.frames, init.entries >= 0)
    result = optimise(init.frames, cons.positions, init.shifts, views, np.asarray(walks_db.pose_swing)[:, 1:])
    assert result.energy_after < result.energy_before
    before, after = rr(gt, init.frames, cons.positions), rr(gt, init.frames, result.positions)
    assert after < before, (before, after)
    # bone lengths are shared by all frames
    lengths = FIT_SKELETON.segment_lengths(result.positions)
    assert np.abs(lengths - lengths[0]).max() < 1e-6
    again = optimise(init.frames, cons.positions, init.shifts, views, np.asarray(walks_db.pose_swing)[:, 1:])
    assert np.array_equal(again.positions, result.positions)  # seeded: deterministic


def test_estimate_runs_all_stages_by_default(walk, walks_db, tmp_path):
    cap, _stages, _gt = walk
    out = tmp_path / "result.json"
    done = subprocess.run([sys.executable, "-m", "addon.cli", "estimate", str(cap.root), "--out", str(out),
                           "--database", str(walks_db.path), "--iterations", "3"],
                          capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr
    data = json.loads(out.read_text())
    assert data["stage"] == "final" and set(data["stages"]) == {"initial", "consistent", "final"}
    assert data["players"]["1"]["positions"] == data["stages"]["final"]["1"]["positions"]
    assert len(data["players"]["1"]["final"]["bone_lengths"]) == 15
