"""The pieces that carry accuracy to players and motion the database has not seen: bodies on a motion's own
skeleton, re-proportioned clips, mirrored poses and pruning, frame rates, per-camera relabelling before lifting,
the front/back labelling, weight sets and their tuning."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from addon.core.database.bvh import load_clip, reproportioned, segment_lengths
from addon.core.errors import SpacetimeError
from addon.core.skeleton import CMU_SKELETON, FIT_JOINTS, FIT_SKELETON, cmu_to_fit
from addon.core.database.template import bind_to_fit, bind_to_skeleton, load_template, skin_bound

WALK = ROOT / "data" / "mocap" / "cmu_mb" / "07_01.bvh"
DAZ = ROOT / "data" / "mocap" / "cmu_daz" / "13_11.bvh"


def test_the_body_follows_the_motions_own_skeleton():
    """Every limb bone starts on the source's joint; the stretched mesh keeps the knee inside the leg."""
    template = load_template()
    clip = load_clip(WALK, 25.0)
    rot, scales, heads = bind_to_skeleton(template, clip.positions[:5], clip.global_rotations[:5], clip.rest_offsets)
    for name in ("LeftUpLeg", "LeftLeg", "LeftFoot", "RightArm", "RightForeArm", "RightHand", "Head"):
        j = CMU_SKELETON.index(name)
        assert np.abs(heads[:, j] - clip.positions[:5, j]).max() < 1e-9
    # the thigh is stretched to the subject's femur: the template's knee lands on the subject's knee
    j, knee = CMU_SKELETON.index("LeftUpLeg"), CMU_SKELETON.index("LeftLeg")
    tip = heads[:, j] + scales[:, j, None] * np.einsum("fab,b->fa", rot[:, j], template.heads[knee] - template.heads[j])
    assert np.abs(tip - clip.positions[:5, knee]).max() < 1e-6
    vertices = skin_bound(template, rot[:1], scales[:1], heads[:1])[0]
    nearest = np.linalg.norm(vertices - clip.positions[0, knee], axis=1).min()
    assert nearest < 0.08  # a knee joint sits a few centimetres inside the skin


def test_a_clip_takes_other_proportions_and_keeps_its_rotations():
    clip = load_clip(DAZ, 25.0)
    donor = segment_lengths(load_clip(WALK, 25.0).rest_offsets)
    moved = reproportioned(clip, donor)
    assert np.abs(segment_lengths(moved.rest_offsets) - donor)[1:].max() < 1e-4
    assert np.array_equal(moved.global_rotations, clip.global_rotations)
    fit = cmu_to_fit(moved.positions)
    assert np.abs(FIT_SKELETON.segment_lengths(fit) - donor).max() < 0.02  # the thorax bends a little


def test_a_fit_poses_the_template_in_its_own_proportions():
    template = load_template()
    clip = load_clip(WALK, 25.0)
    fit = cmu_to_fit(clip.positions[:3])
    fit[:, FIT_JOINTS.index("l_ankle")] += 0.05 * (fit[:, FIT_JOINTS.index("l_ankle")] - fit[:, FIT_JOINTS.index("l_knee")])
    rot, scales, heads = bind_to_fit(template, fit)
    for fit_joint, bone in (("l_knee", "LeftLeg"), ("l_ankle", "LeftFoot"), ("r_elbow", "RightForeArm")):
        assert np.abs(heads[:, CMU_SKELETON.index(bone)] - fit[:, FIT_JOINTS.index(fit_joint)]).max() < 1e-9
    assert scales[:, CMU_SKELETON.index("LeftLeg")].min() > 1.0  # the longer shin stretched the template's


def test_mirrored_views_and_pruning():
    from addon.core.database.build_plan import BuildConfig, canonical_poses, mirrored_fit, prune

    config = BuildConfig(clips=[], azimuths=16, elevations=(12.0, 28.0))
    mirror = config.mirror_views()
    views = config.views()
    for v, m in enumerate(mirror):  # azimuth a <-> -a, same elevation; an involution
        assert views[m][1] == views[v][1] and (views[m][0] + views[v][0]) % 360.0 == 0.0 and mirror[m] == v
    fit = cmu_to_fit(load_clip(WALK, 25.0).positions)
    twin = mirrored_fit(fit)
    assert np.allclose(twin[:, FIT_JOINTS.index("l_knee"), 2], fit[:, FIT_JOINTS.index("r_knee"), 2])
    assert np.allclose(FIT_SKELETON.segment_lengths(twin), FIT_SKELETON.segment_lengths(fit)[:, FIT_SKELETON.mirror])
    # a walk repeats its cycle: the second cycle is pruned, nearby frames of one motion never prune each other
    poses = canonical_poses(fit)
    keep = prune(poses, np.zeros(len(fit), int), np.arange(len(fit)), threshold_m=0.04)
    assert 0.2 < keep.mean() < 0.9 and keep[:13].all()
    assert prune(poses, np.zeros(len(fit), int), np.arange(len(fit)), threshold_m=0.0).all()


def test_a_capture_at_another_frame_rate_matches_in_time():
    """Eq. 1's window term i compares the database neighbour i frames on with the capture frame nearest its time."""
    from addon.core.estimate.matching import frame_ratio, window_offsets

    assert window_offsets(5, 1.0).tolist() == [-2, -1, 0, 1, 2]
    assert window_offsets(5, 50 / 25).tolist() == [-4, -2, 0, 2, 4]
    assert window_offsets(5, 60 / 25).tolist() == [-5, -2, 0, 2, 5]  # 2.4 and 4.8 frames on: the nearest frames
    assert window_offsets(5, 29.97 / 25).tolist() == [-2, -1, 0, 1, 2]
    assert window_offsets(5, 23.976 / 25).tolist() == [-2, -1, 0, 1, 2]
    assert window_offsets(7, 120 / 25).tolist() == [-14, -10, -5, 0, 5, 10, 14]
    assert window_offsets(5, 12.5 / 25).tolist() == [-1, -1, 0, 1, 1]  # slower than the database: still symmetric
    assert frame_ratio(60.0, 25.0, 1) == 1.0 and window_offsets(1, 7.3).tolist() == [0]  # one frame: no time at all
    assert frame_ratio(59.94, 25.0, 5) == pytest.approx(2.3976)


def test_an_empty_database_neighbour_is_a_missing_term(walks_db):
    """Eq. 1's window: a neighbour whose silhouette is empty must not count as a perfect match."""
    from addon.core.estimate.matching import Matcher, Query

    matcher = Matcher(walks_db, exhaustive=True)
    V = walks_db.n_views
    e = int(walks_db.clip_first_pose[0]) * V + 3 * V  # frame 3 of the first segment, view 0
    grids = np.stack([np.unpackbits(np.asarray(walks_db.bits[e + i * V])).reshape(40, 32).astype(bool) for i in range(-2, 3)])
    query = Query(grids, np.ones_like(grids), np.ones(5, bool))
    rows = matcher.frame_errors(query, e - 2 * V - 5, e + 2 * V + 6)  # entry e and its window, with a margin
    rows[:, 5 + 4 * V] = np.inf  # as an empty entry: the neighbour 2 frames on
    window = matcher.window_errors(rows, query.present, 5, start=e, halo=2 * V + 5)
    assert window[2, 0] == pytest.approx(0.0, abs=1e-6)  # the four real terms still match exactly
    rows[:, 5:5 + 5 * V:V] = np.inf  # every term missing: no cost at all, not zero
    window = matcher.window_errors(rows, query.present, 5, start=e, halo=2 * V + 5)
    assert np.isinf(window[2, 0])


def test_front_and_back_are_told_apart_by_the_database_prior(walks_db):
    """The whole-body mirror of a pose (shoulders, hips and limbs relabelled) is the same points facing back; with
    knees bent, only the labelling that bends them forward is a database pose."""
    from addon.core.estimate.consistency import ConsistencyWeights, PosePrior, choose_sequence, relabel

    prior = PosePrior.from_database(walks_db)
    fit = cmu_to_fit(load_clip(ROOT / "data" / "mocap" / "cmu_mb" / "09_02.bvh", 25.0).positions)[:20]
    backwards = relabel(fit, True, True, True)
    assert (prior.distance(backwards) > prior.distance(fit)).mean() > 0.8
    candidates = backwards[:, None]
    chosen, states, _ = choose_sequence(np.arange(20), candidates, np.full((20, 1), 0.01), prior, ConsistencyWeights())
    assert states.all(axis=1).mean() > 0.9  # relabelled back: facing forward again


def test_weight_sets_round_trip_and_refuse_bad_values(tmp_path):
    from addon.core.estimate.tuning import default_weights, load_weights, paper_weights, save_weights

    w = default_weights()
    w.optimise["w_rot"] = 3.5
    save_weights(tmp_path / "w.json", w)
    again = load_weights(tmp_path / "w.json")
    assert again.optimise == w.optimise and again.consistency == w.consistency
    assert again.settings().w_rot == 3.5 and again.settings().consistency_weights().db == w.consistency["db"]
    assert paper_weights().optimise["w_rot"] == 0.1 and load_weights("paper").optimise["w_l"] == 1.0
    for bad, message in (({"format": "x"}, "is not a weight set"),
                         ({"format": "spacetime-weights/1", "optimise": {"w_q": 1.0}}, "unknown optimise weight"),
                         ({"format": "spacetime-weights/1", "optimise": {"w_s": -1}}, "from 0 to 1e6"),
                         ({"format": "spacetime-weights/1", "optimise": {"w_s": "9"}}, "from 0 to 1e6")):
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        with pytest.raises(SpacetimeError, match=message):
            load_weights(tmp_path / "bad.json")


def test_annotated_2d_joints_are_read_and_checked(tmp_path):
    from addon.core.estimate.tuning import read_annotations

    points = [[[float(10 + j), 20.0] for j in range(15)], [None] * 15]
    doc = {"format": "spacetime-joints2d/1", "joints": list(FIT_JOINTS),
           "players": {"1": {"cam_a": {"frames": [3, 4], "points": points}}}}
    (tmp_path / "j.json").write_text(json.dumps(doc))
    ann = read_annotations(tmp_path / "j.json", ["cam_a", "cam_b"])
    frames, pts = ann["1"]["cam_a"]
    assert frames.tolist() == [3, 4] and pts.shape == (2, 15, 2) and np.isnan(pts[1]).all() and pts[0, 2, 0] == 12.0
    with pytest.raises(SpacetimeError, match="no camera 'cam_a'"):
        read_annotations(tmp_path / "j.json", ["cam_b"])
    doc["players"]["1"]["cam_a"]["points"] = points[:1]
    (tmp_path / "j.json").write_text(json.dumps(doc))
    with pytest.raises(SpacetimeError, match="2 frames need 2 x 15 points"):
        read_annotations(tmp_path / "j.json", ["cam_a"])


def test_tune_folds_find_a_mis_set_weight_and_improve_the_held_out_capture(walks_db, tmp_path):
    """`tune --folds 2` on two short generated captures (their truth projected is the annotation), started from the
    shipped weights with eq. 4's filling weight w_f x100, which measurably worsens both fits (2D error 1.99 -> 2.38 %
    and 3.06 -> 4.05 % of the height, with the filling term's hands and feet and 15 iterations). Each capture is held
    out once and scored before and after tuning on the other; every search must lower its own objective, and the
    final one bring w_f back against the rest (eq. 4's minimum depends on its weights' ratios only, so the search
    may as well raise the others). Whether weights tuned on one 12-frame capture help the other is not asserted: it
    went either way between runs of the same code (held out -0.18 and -1.08 % in one, +0.42 on b in another, the
    inputs differing by float noise); the held-out effect of a setting is measured on 24 captures by
    bench.heldout_choice instead."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture
    from addon.core.estimate.tuning import default_weights, save_weights

    captures = [generate_capture(CaptureSpec([PlayerSpec(1, clip, heading_deg=heading)], n_frames=12, n_cameras=2,
                                             seed=seed, footage=None), tmp_path / name)
                for name, clip, heading, seed in (("a", "data/mocap/cmu_mb/02_01.bvh", 10.0, 21),
                                                  ("b", "data/mocap/cmu_mb/02_02.bvh", 60.0, 22))]
    start = default_weights()
    start.optimise["w_f"] *= 100.0
    save_weights(tmp_path / "start.json", start)
    out = tmp_path / "weights.json"
    # 25 evaluations are two rounds: the start, then each of t, db, motion, heading, w_s and w_f doubled and
    # halved in turn, twice (one halving of w_f was not enough to help the held-out capture by more than noise)
    done = subprocess.run([sys.executable, "-m", "addon.cli", "tune", *map(str, captures), "--out", str(out),
                           "--database", str(walks_db.path), "--folds", "2", "--budget", "25",
                           "--start", str(tmp_path / "start.json")], capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert done.returncode == 0, done.stderr
    doc = json.loads(out.read_text())
    assert doc["format"] == "spacetime-weights/1"
    tuned, folds = doc["tuned"], doc["tuned"]["cross_validation"]
    # the fold structure: each capture held out exactly once, scored before and after tuning on the other
    assert tuned["captures"] == ["a", "b"] and len(folds) == 2
    assert sorted(name for fold in folds for name in fold["held_out"]) == ["a", "b"]
    at_start = {}
    for fold in folds:
        assert len(fold["held_out"]) == 1 and set(fold["held_out_before"]) == set(fold["held_out_after"]) == set(fold["held_out"])
        at_start.update(fold["held_out_before"])
    assert tuned["start_objective"] == pytest.approx(np.mean(list(at_start.values())), abs=1e-3)
    for fold in folds:
        (held,) = fold["held_out"]
        (trained,) = {"a", "b"} - {held}
        before, after = fold["held_out_before"][held], fold["held_out_after"][held]
        assert fold["train_objective"] < at_start[trained], (fold, at_start)  # in-sample: measured -1.12, -0.17, -0.06
        assert np.isfinite(after), fold
        assert f"held out {held}: {before:.3f} % -> {after:.3f} %" in done.stdout
    assert tuned["objective_percent_of_height"] < tuned["start_objective"], tuned  # measured 4.228 -> 3.807 (6 iterations, no hands or feet)

    def w_f_excess(optimise):  # log of w_f over the geometric mean of eq. 4's weights, against the shipped set's
        def relative(w):
            return np.log(w["w_f"]) - np.mean(np.log(list(w.values())))
        return relative(optimise) - relative(default_weights().optimise)

    # w_f halved alone would take ln 2 * 5/6 = 0.58 off; measured 3.84 -> 3.14 (w_s doubled as well; 6 iterations, no hands or feet)
    assert w_f_excess(doc["optimise"]) < w_f_excess(start.optimise), doc["optimise"]
    done = subprocess.run([sys.executable, "-m", "addon.cli", "estimate", str(captures[0]), "--out", str(tmp_path / "r.json"),
                           "--database", str(walks_db.path), "--weights", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert done.returncode == 0, done.stderr
    bad = subprocess.run([sys.executable, "-m", "addon.cli", "estimate", str(captures[0]), "--out", str(tmp_path / "r.json"),
                          "--database", str(walks_db.path), "--weights", str(tmp_path / "none.json")],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr


def test_weights_load_and_save_in_blender(blender, tmp_path):
    from addon.core.estimate.tuning import default_weights, save_weights

    props = blender.context.scene.spacetime
    assert props.w_rot == default_weights().optimise["w_rot"]  # the panel shows the shipped weights
    w = default_weights()
    w.optimise["w_f"] = 7.0
    w.consistency["heading"] = 2.0
    save_weights(tmp_path / "w.json", w)
    assert blender.ops.spacetime.load_weights(filepath=str(tmp_path / "w.json")) == {"FINISHED"}
    assert props.w_f == 7.0 and props.c_heading == 2.0
    assert blender.ops.spacetime.load_weights(preset="paper") == {"FINISHED"}
    assert props.w_rot == pytest.approx(0.1)
    assert blender.ops.spacetime.save_weights(filepath=str(tmp_path / "out.json")) == {"FINISHED"}
    assert json.loads((tmp_path / "out.json").read_text())["optimise"]["w_rot"] == pytest.approx(0.1)
