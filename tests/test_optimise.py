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
from addon.core.estimate.settings import EstimateSettings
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
    # the paper's eq. 5 (no depth: test_eq5_with_depth_keeps_the_points_off_the_silhouettes_edge)
    problem = Problem([[view_of(mask, np.zeros((0, 2)))]], np.zeros((1, 28)), np.zeros(15),
                      OptimiseSettings(inner_depth=0.0))
    inside = np.tile(world_at(200, 150), (15, 1))
    assert terms(problem, inside)["E_s"] == pytest.approx(0.0, abs=1e-6)
    outside = np.tile(world_at(250, 150), (15, 1))  # 31 px right of the silhouette's edge (x = 219)
    assert terms(problem, outside)["E_s"] == pytest.approx(31.0 / 100.0, abs=0.01)


def test_eq5_with_depth_keeps_the_points_off_the_silhouettes_edge():
    """With ``inner_depth`` a point inside the silhouette but nearer its edge than that share of its body's radius
    (in pixels at the player's depth) costs what it lacks, a point deep inside nothing, and a point outside its
    distance plus the whole depth (the two meet at the edge); at 0 it is the paper's eq. 5, nothing inside."""
    from addon.core.estimate.optimise import _POINT_RADII, view_of

    cam = look_at("c", (0.0, -7.0, 1.0), (0.0, 0.0, 1.0), 400, 300, 700.0)  # 100 px per metre at the root's 7 m
    mask = np.zeros((300, 400), bool)
    mask[60:240, 180:220] = True  # a bar 40 px wide: 20 px deep at its middle
    view = view_of(cam, mask)
    root = np.array([[0.0, 0.0, 1.0]])
    need_px = 0.8 * _POINT_RADII[0] * 100.0  # the pelvis's depth: 7.2 px
    costs = {}
    for depth in (0.0, 0.8):
        problem = Problem([[view]], np.zeros((1, 28)), np.zeros(FIT_SKELETON.n_joints),
                          OptimiseSettings(inner_depth=depth))
        for name, u in (("middle", 199.5), ("near the edge", 182.0), ("outside", 175.0)):
            uv = np.tile([[u, 150.0]], (1, len(_POINT_RADII), 1))
            costs[depth, name] = float(problem.silhouette_distances(view, uv, root)[0, 0] * view.size)
    assert costs[0.0, "middle"] == costs[0.0, "near the edge"] == 0.0
    assert costs[0.0, "outside"] == pytest.approx(5.0, abs=0.6)
    assert costs[0.8, "middle"] == 0.0
    assert costs[0.8, "near the edge"] == pytest.approx(need_px - 2.5, abs=0.6)  # 2.5 px in from the edge
    assert costs[0.8, "outside"] == pytest.approx(5.0 + need_px, abs=0.6)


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
    fitted = estimate(cap, walks_db, EstimateSettings(players=[1], stages=("initial", "consistency")))["1"]
    return cap, fitted, read_joints(path / "gt.json")


def rr(gt, frames, positions):
    return score(gt, JointsFile({"1": PlayerTrack(frames, positions)}))["rr_mpjpe_mm"]


def test_optimisation_is_more_accurate_than_the_consistent_poses(walk, walks_db):
    cap, stages, gt = walk
    init, cons = stages["initial"], stages["consistency"]
    views = prepare_views(cap, 1, init.frames, init.entries >= 0)
    result = optimise(init.frames, cons.positions, init.shifts, views, np.asarray(walks_db.pose_swing)[:, 1:])
    before, after = rr(gt, init.frames, cons.positions), rr(gt, init.frames, result.positions)
    assert after < before, (before, after)
    # bone lengths are shared by all frames
    lengths = FIT_SKELETON.segment_lengths(result.positions)
    assert np.abs(lengths - lengths[0]).max() < 1e-6
    again = optimise(init.frames, cons.positions, init.shifts, views, np.asarray(walks_db.pose_swing)[:, 1:])
    assert np.array_equal(again.positions, result.positions)  # seeded: deterministic


# A known answer: a walk (02_01) on one set of bone lengths, seen by three exact cameras as the body the filling
# term assumes (a capsule around every bone, the skull above the head), with a database that holds the motion.
# The truth then costs nothing in E_s, E_DB and E_l and almost nothing in E_f: a fit started off it must return.
KNOWN_FRAMES = np.arange(40, 52)
PERTURBED = [("r_elbow", 0, 1.0), ("l_knee", 1, -1.0), ("l_wrist", 0, 1.0), ("r_ankle", 1, -1.0), ("head", 0, 1.0)]


def capsule_silhouette(cam, pose: np.ndarray) -> np.ndarray:
    """The silhouette (bool image) of the capsule body of joints ``pose`` (15, 3) in camera ``cam`` (the bones,
    skull, hands and feet of the filling term): each capsule drawn as a line as wide as its diameter at its
    middle's depth, with round ends."""
    from addon.core.estimate.optimise import _BONE_RADII, _bone_segments

    mask = np.zeros((cam.height, cam.width), np.uint8)
    starts, ends = _bone_segments(pose[None])
    for a, b, radius in zip(starts[0], ends[0], _BONE_RADII):
        radius_px = radius * cam.K[0, 0] / cam.to_camera(0.5 * (a + b))[2]
        tips = [tuple(int(round(16 * c)) for c in uv) for uv in cam.project(np.stack([a, b]))]  # 1/16 px
        cv2.line(mask, tips[0], tips[1], 1, thickness=max(1, round(2 * radius_px)), shift=4)
        for tip in tips:
            cv2.circle(mask, tip, round(16 * radius_px), 1, -1, shift=4)
    return mask.astype(bool)


@pytest.fixture(scope="module")
def known():
    from addon.core.database.bvh import load_clip
    from addon.core.estimate.optimise import robust_lengths, view_of
    from addon.core.skeleton import cmu_to_fit

    joints = cmu_to_fit(load_clip(ROOT / "data" / "mocap" / "cmu_mb" / "02_01.bvh", fps=25.0).positions)
    motion = FIT_SKELETON.forward(FIT_SKELETON.inverse(joints).with_lengths(robust_lengths(joints)))
    motion[..., :2] -= motion[KNOWN_FRAMES, 0, :2].mean(axis=0)
    truth = motion[KNOWN_FRAMES]
    cameras = [look_at(f"c{k}", (7.0 * np.cos(a), 7.0 * np.sin(a), 1.8), (0.0, 0.0, 1.0), 400, 300, 700.0)
               for k, a in enumerate(np.radians([-90.0, 30.0, 150.0]))]
    views = [[view_of(cam, capsule_silhouette(cam, pose)) for cam in cameras] for pose in truth]
    return truth, views, FIT_SKELETON.inverse(motion).swing[:, 1:]


def exact_capsule_silhouette(cam, pose: np.ndarray, girth: float) -> np.ndarray:
    """The pixels whose centre's ray passes through the capsule body of ``pose`` (15, 3) with radii ``girth``
    times the filling term's (as a renderer samples a pixel at its centre; an OpenCV drawing covers about a pixel
    more all round)."""
    from addon.core.estimate.optimise import _BONE_RADII, _ray_to_bones

    v, u = np.mgrid[0:cam.height, 0:cam.width]
    origin, dirs = cam.rays(np.stack([u.ravel(), v.ravel()], axis=-1).astype(float))
    return (_ray_to_bones(origin, dirs[None], pose[None], radii=girth * _BONE_RADII)[0] <= 0).reshape(v.shape)


@pytest.mark.parametrize("girth", [0.6, 1.0, 1.4])
def test_the_measured_body_width_is_the_girth_of_the_silhouettes(known, girth):
    """Silhouettes of the capsule body with radii ``girth`` times the filling term's measure as that girth, at
    about 170 px tall (measured: within 0.011; a constant answer fails two of the three)."""
    from addon.core.estimate.optimise import measure_body_width, view_of

    truth, views, _prior = known
    cameras = [v.camera for v in views[0]]
    drawn = [[view_of(cam, exact_capsule_silhouette(cam, pose, girth)) for cam in cameras] for pose in truth[::3]]
    assert measure_body_width(drawn, truth[::3], np.zeros((3, 2))) == pytest.approx(girth, abs=0.03)


def test_a_wider_silhouette_measures_wider_on_rendered_masks(walk):
    """On the synthesiser's rendered masks, at the truth's poses: dilating every mask by two pixels widens the
    measured body and eroding it narrows it; the fit reports the girth it used (the measured one by default)."""
    from addon.core.estimate.optimise import measure_body_width, view_of

    cap, stages, gt = walk
    init = stages["initial"]
    frames = init.frames[::3]
    truth = gt.players["1"].positions[np.searchsorted(gt.players["1"].frames, frames)]
    kernel = np.ones((5, 5), np.uint8)

    def width(change):
        views = [[view_of(cam, change(cap.read_mask(cam.name, int(f)) == 1)) for cam in cap.cameras] for f in frames]
        return measure_body_width(views, truth, np.zeros((len(cap.cameras), 2)))

    plain = width(lambda m: m)
    wider = width(lambda m: cv2.dilate(m.astype(np.uint8), kernel).astype(bool))
    narrower = width(lambda m: cv2.erode(m.astype(np.uint8), kernel).astype(bool))
    assert narrower + 0.05 < plain < wider - 0.05, (narrower, plain, wider)
    views = prepare_views(cap, 1, init.frames, init.entries >= 0)
    fit = optimise(init.frames, stages["consistency"].positions, init.shifts, views, np.zeros((1, 28)),
                   OptimiseSettings(iterations=0))
    assert fit.extra()["body_width"] == pytest.approx(fit.body_width, abs=1e-4) and 0.6 <= fit.body_width <= 2.2
    fixed = optimise(init.frames, stages["consistency"].positions, init.shifts, views, np.zeros((1, 28)),
                     OptimiseSettings(iterations=0, body_width=1.3))
    assert fixed.body_width == 1.3 and fixed.energy_before != fit.energy_before


def mpjpe_mm(a: np.ndarray, b: np.ndarray) -> float:
    return 1000.0 * float(np.linalg.norm(a - b, axis=-1).mean())


def test_the_optimisation_returns_to_the_known_pose_from_a_perturbed_start(known):
    """Five bones of every frame turned 15 degrees off the truth (about 40 mm MPJPE) come back to within 15 mm
    (measured: 8 mm at six iterations) in the default iterations, with the cameras' shifts left near zero."""
    truth, views, prior = known
    angles = FIT_SKELETON.inverse(truth)
    for joint, axis, sign in PERTURBED:
        angles.swing[:, FIT_JOINTS.index(joint), axis] += sign * np.radians(15.0)
    start = FIT_SKELETON.forward(angles)
    result = optimise(KNOWN_FRAMES, start, np.zeros((len(KNOWN_FRAMES), 3, 2)), views, prior)
    before, after = mpjpe_mm(start, truth), mpjpe_mm(result.positions, truth)
    assert before > 30.0, before
    assert after < 15.0 and after < 0.5 * before, (before, after)
    moved = [FIT_JOINTS.index(joint) for joint, _axis, _sign in PERTURBED]  # each perturbed bone's end came back
    assert np.linalg.norm(result.positions[:, moved] - truth[:, moved], axis=-1).mean(axis=0).max() < 0.025
    assert np.abs(result.shifts).max() < 1.0  # px: exact cameras need no shift
    assert np.allclose(result.lengths, FIT_SKELETON.segment_lengths(truth)[0], atol=0.01)


def test_the_iterations_stop_once_eq4_stops_falling(known):
    """energy_history is eq. 4 per frame before the first iteration and after each kept one (falling, ending at
    energy_after); stop_gain ends the run at the first iteration that gains less than that share."""
    truth, views, prior = known
    angles = FIT_SKELETON.inverse(truth)
    for joint, axis, sign in PERTURBED:
        angles.swing[:, FIT_JOINTS.index(joint), axis] += sign * np.radians(15.0)
    start, shifts = FIT_SKELETON.forward(angles), np.zeros((len(KNOWN_FRAMES), 3, 2))
    full = optimise(KNOWN_FRAMES, start, shifts, views, prior, OptimiseSettings(iterations=8))
    history = np.array(full.extra()["energy_history"])
    assert len(history) == full.iterations + 1 and full.iterations >= 4
    assert np.all(np.diff(history) < 0) and history[-1] == pytest.approx(full.energy_after, rel=1e-4)
    gains = -np.diff(history) / history[:-1]
    threshold = float(np.sort(gains)[len(gains) // 2]) * 1.0001  # about half the iterations gain less than this
    expected = int(np.argmax(gains < threshold)) + 1  # the first that does is the last run
    stopped = optimise(KNOWN_FRAMES, start, shifts, views, prior, OptimiseSettings(iterations=8, stop_gain=threshold))
    assert stopped.iterations == expected < full.iterations
    assert np.allclose(stopped.energies, full.energies[:expected + 1])


def test_the_temporal_residuals_square_to_the_temporal_energy(known):
    """The step's model of E_rot and E_p is the energy's own: one scaling to rates in time for both (E_rot at any
    frame rate; E_p reweighted, |m| ~ |m|^2 / max(|m0|, floor), at 25 fps, where a rate is a change per frame)."""
    from addon.core.estimate.optimise import MOVE_IRLS_FLOOR_M, temporal_differences, temporal_terms, _Sequence

    truth, views, prior = known
    for temporal in ("acceleration", "velocity"):
        problem = Problem(views, prior, FIT_SKELETON.segment_lengths(truth)[0], OptimiseSettings(temporal=temporal))
        s = problem.settings
        for fps in (25.0, 60.0):
            seq = _Sequence(problem, KNOWN_FRAMES, problem.pack(FIT_SKELETON.inverse(truth)), problem.lengths0,
                            np.zeros((3, 2)), fps)
            states = [seq.states[frames] for frames in seq.tuples.T]
            r = seq._temporal_residuals(states)(states)
            n_rot = temporal_differences(states)[0].shape[1] + 1  # the swings' residuals, then the root's turn
            rot, move = temporal_terms(*states, scale=seq.time_scale)
            assert np.allclose((r[:, :n_rot] ** 2).sum(axis=1), seq.tuple_weight * s.w_rot * rot, rtol=1e-12)
            if fps == 25.0:
                reweighted = seq.tuple_weight * s.w_p * move ** 2 / np.maximum(move, MOVE_IRLS_FLOOR_M)
                assert np.allclose((r[:, n_rot:] ** 2).sum(axis=1), reweighted, rtol=1e-12)
                assert temporal == "acceleration" or (move > MOVE_IRLS_FLOOR_M).all()  # a walk's steps pass the floor


def test_the_named_state_views_are_the_layouts_slices():
    """Root position, root rotation and swings read and write the state rows' columns 0-2, 3-5 and 6-33."""
    from addon.core.estimate.optimise import LOCAL, FrameStates

    x = np.arange(2 * 5 * LOCAL, dtype=np.float64).reshape(2, 5, LOCAL)
    states = FrameStates(x)
    for view, old in ((states.root_position, x[..., :3]), (states.root_rotation, x[..., 3:6]),
                      (states.swings, x[..., 6:34])):
        assert np.array_equal(view, old) and np.shares_memory(view, x)
    assert LOCAL == 34
    assert np.array_equal(states.segment_swings, x[..., 6:34].reshape(2, 5, 14, 2))
    states.root_position = [1.0, 2.0, 3.0]
    states.swings += 0.5
    assert np.array_equal(x[..., :3], np.broadcast_to([1.0, 2.0, 3.0], (2, 5, 3)))
    assert np.array_equal(x[..., 6:], np.arange(2 * 5 * LOCAL).reshape(2, 5, LOCAL)[..., 6:] + 0.5)
    assert np.array_equal(x[..., 3:6], np.arange(2 * 5 * LOCAL).reshape(2, 5, LOCAL)[..., 3:6])  # untouched
    # a pose packed into states and back
    pose = FIT_SKELETON.inverse(np.random.default_rng(3).normal(size=(4, 15, 3)))
    packed = Problem.pack(pose)
    assert np.array_equal(packed[:, :3], pose.root_position) and np.array_equal(packed[:, 3:6], pose.root_rotation)
    assert np.array_equal(packed[:, 6:], pose.swing[:, 1:].reshape(4, 28))
    back = Problem.unpack(packed, pose.lengths)
    assert np.allclose(FIT_SKELETON.forward(back), FIT_SKELETON.forward(pose), atol=1e-12)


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
