"""The optimisation stage: energy terms on hand-built cases, and more accurate poses on a synthetic capture."""
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from conftest import ROOT
from addon.core.capture.camera import look_at
from addon.core.capture.format import Capture
from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
from addon.core.results.metrics import score
from addon.core.estimate.optimise import OptimiseSettings, Problem, View, optimise, prepare_views
from addon.core.estimate.pipeline import estimate
from addon.core.skeleton import FIT_JOINTS, FIT_SKELETON

CAM = look_at("c", (0.0, -40.0, 1.0), (0.0, 0.0, 1.0), 400, 300, 1000.0)


def view_of(mask: np.ndarray, cells: np.ndarray) -> View:
    from addon.core.estimate.optimise import _ray_directions

    dt = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5).astype(np.float32)
    ys, xs = np.nonzero(mask)
    size = float(max(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1))
    return View(CAM, dt, (0, 0), size, cells.astype(float), *_ray_directions(CAM, cells.astype(float)))


def terms(problem: Problem, positions: np.ndarray) -> dict:
    """E_s and E_f (box sides) of one pose (15, 3) on frame 0, no camera shift."""
    pose = FIT_SKELETON.inverse(positions)
    d = problem.distances(0, problem.pack(pose), pose.lengths, np.zeros((1, 2)))
    return {"E_s": float(d["s"][0] @ d["s_w"]), "E_f": float(d["f"][0] @ d["f_w"]) if d["f"].shape[1] else 0.0}


def world_at(u: float, v: float) -> np.ndarray:
    """The point 40 m in front of the camera that projects to pixel (u, v)."""
    origin, direction = CAM.rays(np.array([u, v]))
    return origin + direction * 40.0 / direction[1]


def test_silhouette_term_costs_the_distance_outside_and_nothing_inside():
    mask = np.zeros((300, 400), bool)
    mask[100:200, 180:220] = True  # a 40 x 100 px silhouette
    problem = Problem([[view_of(mask, np.zeros((0, 2)))]], np.zeros((1, 28)), np.zeros(15), OptimiseSettings())
    inside = np.tile(world_at(200, 150), (15, 1))
    assert terms(problem, inside)["E_s"] == pytest.approx(0.0, abs=1e-6)
    outside = np.tile(world_at(250, 150), (15, 1))  # 31 px right of the silhouette's edge (x = 219)
    assert terms(problem, outside)["E_s"] == pytest.approx(31.0 / 100.0, abs=0.01)


@pytest.mark.parametrize("filling", ["bones", "joints+midpoints"])
def test_filling_drops_when_a_limb_joint_moves_into_an_empty_limb(filling):
    mask = np.zeros((300, 400), bool)
    mask[100:200, 180:220] = True  # body
    mask[140:150, 220:280] = True  # an arm stretched out to the right
    ys, xs = np.nonzero(mask)
    cells = np.stack([xs, ys], axis=1)[::7]
    problem = Problem([[view_of(mask, cells)]], np.zeros((1, 28)), np.zeros(15), OptimiseSettings(filling_points=filling))
    body = np.tile(world_at(200, 150), (15, 1))
    body[FIT_JOINTS.index("head")] = world_at(200, 110)  # a body along the silhouette's axis
    body[[FIT_JOINTS.index(j) for j in ("l_knee", "l_ankle", "r_knee", "r_ankle")]] = world_at(200, 195)
    arm_out = body.copy()
    arm_out[FIT_JOINTS.index("l_elbow")] = world_at(245, 145)
    arm_out[FIT_JOINTS.index("l_wrist")] = world_at(275, 145)
    e_in, e_out = terms(problem, body)["E_f"], terms(problem, arm_out)["E_f"]
    assert e_out < 0.9 * e_in, (e_in, e_out)  # the arm's cells are far from every bone until one lies in the arm


def test_the_energy_prefers_the_truth_to_a_distorted_pose_on_exact_cameras(walk, walks_db):
    """Eq. 4 must rank the truth above a clearly wrong pose before any search can find it."""
    from addon.core.estimate.optimise import sequence_energy

    cap, stages, gt = walk
    init = stages["initial"]
    views = prepare_views(cap, 1, init.frames, init.entries >= 0)
    truth = gt.players["1"].positions[np.searchsorted(gt.players["1"].frames, init.frames)]
    wrong = FIT_SKELETON.swap_limbs(truth, legs=True)
    wrong[:, FIT_JOINTS.index("l_wrist")] += [0.0, 0.0, 0.25]  # a wrist 25 cm off
    prior = np.asarray(walks_db.pose_swing)[:, 1:]
    e_truth, _ = sequence_energy(init.frames, truth, np.zeros_like(init.shifts), views, prior)
    e_wrong, _ = sequence_energy(init.frames, wrong, np.zeros_like(init.shifts), views, prior)
    assert e_truth < e_wrong, (e_truth, e_wrong)


@pytest.fixture(scope="module")
def walk(tmp_path_factory, walks_db):
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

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
