"""The consistency stage: left/right flips injected at known frames are removed, locally and globally."""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT
from addon.core.capture.camera import Camera
from addon.core.capture.format import Capture
from addon.core.estimate.consistency import (PosePrior, flip_from, make_consistent, posed_vertices, splat_labels,
                                    vertex_parts)
from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
from addon.core.results.metrics import score
from addon.core.skeleton import FIT_SKELETON
from addon.core.database.template import template_from_database


@pytest.fixture(scope="module")
def run_capture(tmp_path_factory):
    """A held-out run (09_01) with colour footage, so that optical flow has something to track."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    spec = CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/09_01.bvh", heading_deg=25.0)], n_frames=28, n_cameras=2,
                       seed=7, footage="video")
    return generate_capture(spec, tmp_path_factory.mktemp("run") / "run")


@pytest.fixture(scope="module")
def setup(run_capture, walks_db):
    cap = Capture.open(run_capture)
    doc = json.loads((run_capture / "truth_cameras.json").read_text())
    cams = [Camera.from_dict({k: c[k] for k in ("name", "width", "height", "K", "dist", "R", "t")}) for c in doc["cameras"]]
    gt = read_joints(run_capture / "gt.json").players["1"]
    return cap, cams, gt, template_from_database(walks_db), PosePrior.from_database(walks_db)


def consistent(setup, positions, frames=None, evidence="temporal"):
    cap, cams, gt, template, prior = setup
    frames = gt.frames if frames is None else frames
    F, C = len(frames), len(cams)
    footage = lambda c, f: cap.read_footage(cams[c].name, f)
    return make_consistent(frames, positions, np.zeros(F), cams, np.zeros((F, C, 2)), np.ones((F, C), bool),
                           template, prior, footage, evidence=evidence)


def flip_rates(gt, frames, positions):
    s = score(JointsFile({"1": gt}), JointsFile({"1": PlayerTrack(frames, positions)}))
    return s["flip_rate_arms"], s["flip_rate_legs"]


def injected(gt):
    poses = gt.positions.copy()
    poses[8:13] = FIT_SKELETON.swap_limbs(poses[8:13], legs=True)
    poses[17:20] = FIT_SKELETON.swap_limbs(poses[17:20], arms=True)
    return poses


@pytest.mark.parametrize("evidence", ["temporal", "flow"])
def test_local_flips_are_removed(setup, evidence):
    _cap, _cams, gt, _t, _p = setup
    poses = injected(gt)
    assert flip_rates(gt, gt.frames, poses) != (0.0, 0.0)
    result = consistent(setup, poses, evidence=evidence)
    assert flip_rates(gt, gt.frames, result.positions) == (0.0, 0.0)
    assert result.flips[8:13, 1].all() and not result.flips[:8, 1].any()
    if evidence == "flow":
        assert "flow" in result.criterion  # the optical-flow votes linked the frames
    else:
        assert set(result.criterion) == {"start", "temporal"}


@pytest.mark.parametrize("limb", ["arms", "legs"])
def test_a_globally_flipped_sequence_is_corrected_by_the_prior(setup, limb):
    _cap, _cams, gt, _t, _p = setup
    poses = FIT_SKELETON.swap_limbs(gt.positions, arms=limb == "arms", legs=limb == "legs")
    result = consistent(setup, poses)
    assert flip_rates(gt, gt.frames, result.positions) == (0.0, 0.0)


def test_gaps_split_the_sequence_into_segments(setup):
    _cap, _cams, gt, _t, _p = setup
    keep = np.r_[0:12, 15:len(gt.frames)]  # the player absent for 3 frames
    frames, poses = gt.frames[keep], injected(gt)[keep]
    result = consistent(setup, poses, frames)
    assert len([k for k in result.energies if "-" in k]) == 2
    truth = PlayerTrack(gt.frames[keep], gt.positions[keep])
    assert flip_rates(truth, frames, result.positions) == (0.0, 0.0)


def test_the_one_click_fix_flips_to_the_end_of_the_segment():
    frames = np.r_[1:11, 14:20]
    poses = np.random.default_rng(0).normal(size=(len(frames), 15, 3))
    fixed = flip_from(frames, poses, 6, legs=True)
    assert np.array_equal(fixed[:5], poses[:5]) and np.array_equal(fixed[10:], poses[10:])
    assert np.array_equal(fixed[5:10], FIT_SKELETON.swap_limbs(poses[5:10], legs=True))
    with pytest.raises(ValueError):
        flip_from(frames, poses, 12, arms=True)


def test_label_images_cover_the_silhouette(setup):
    cap, cams, gt, template, _p = setup
    parts = vertex_parts(template)
    vertices = posed_vertices(template, gt.positions[10:11])[0]
    mask = cap.read_mask(cams[0].name, int(gt.frames[10])) == 1
    ys, xs = np.nonzero(mask)
    box = (int(xs.min()) - 5, int(ys.min()) - 5, int(xs.max() - xs.min()) + 11, int(ys.max() - ys.min()) + 11)
    labels = splat_labels(vertices, parts, cams[0], (0.0, 0.0), box)
    region = mask[box[1]:box[1] + box[3], box[0]:box[0] + box[2]]
    iou = ((labels > 0) & region).sum() / ((labels > 0) | region).sum()
    assert iou > 0.65  # 0.70 measured: the template is not the rendered body (4 % larger, inflated 17 mm)
    assert {3, 5, 7, 9} <= set(np.unique(labels))  # both arms and both legs are told apart


def test_estimate_and_flip_commands(run_capture, walks_db, tmp_path):
    out = tmp_path / "result.json"
    cli = lambda *a: subprocess.run([sys.executable, "-m", "addon.cli", *map(str, a)], capture_output=True, text=True,
                                    cwd=ROOT, timeout=600)
    done = cli("estimate", run_capture, "--out", out, "--database", walks_db.path, "--stages", "initial,consistency")
    assert done.returncode == 0, done.stderr
    data = json.loads(out.read_text())
    assert data["stage"] == "consistent" and set(data["stages"]) == {"initial", "consistent"}
    # the lengths the hypotheses implied are kept, so that a rerun from this result starts eq. 4 where this run would
    from addon.core.capture.format import Capture
    from addon.core.results.edits import initial_from_result

    names = Capture.open(run_capture).camera_names
    init = initial_from_result(read_joints(out), "1", names)
    used = init.entries >= 0
    assert init.hypothesis_lengths.shape == init.entries.shape + (15,) and used.any()
    assert np.isnan(init.hypothesis_lengths[~used]).all()
    assert ((init.hypothesis_lengths[used][:, 1:] > 0.05) & (init.hypothesis_lengths[used][:, 1:] < 0.8)).all()
    damaged = json.loads(out.read_text())
    damaged["players"]["1"]["initial"]["cameras"][names[0]]["hypothesis_lengths"][0][3] = -5.0
    bad_copy = tmp_path / "damaged.json"
    bad_copy.write_text(json.dumps(damaged))
    assert initial_from_result(read_joints(bad_copy), "1", names).hypothesis_lengths is None
    before = read_joints(out).players["1"]
    done = cli("flip", out, "--player", "1", "--frame", "10", "--legs")
    assert done.returncode == 0, done.stderr
    after = read_joints(out).players["1"]
    i = list(before.frames).index(10)
    assert np.allclose(after.positions[i:], FIT_SKELETON.swap_limbs(before.positions[i:], legs=True), atol=1e-6)
    assert np.allclose(after.positions[:i], before.positions[:i])
    assert (tmp_path / "result.before-flip-1.json").is_file()
    bad = cli("flip", out, "--player", "1", "--frame", "10")
    assert bad.returncode == 2 and "choose the arms, the legs or both" in bad.stderr


def test_flip_operator_in_blender(blender, tmp_path, sample_path):
    import shutil

    result = tmp_path / "result.json"
    shutil.copy2(sample_path / "gt.json", result)
    blender.context.scene.frame_set(30)
    assert blender.ops.spacetime.flip_limbs(filepath=str(result), player="1", limbs="ARMS") == {"FINISHED"}
    before, after = read_joints(sample_path / "gt.json").players["1"], read_joints(result).players["1"]
    assert np.allclose(after.positions[29:], FIT_SKELETON.swap_limbs(before.positions[29:], arms=True), atol=1e-6)
    assert np.allclose(after.positions[:29], before.positions[:29], atol=1e-6)
    with pytest.raises(RuntimeError, match="has no player 5"):
        blender.ops.spacetime.flip_limbs(filepath=str(result), player="5")


def test_flip_operator_without_arguments_fixes_the_scenes_result_for_the_active_armature(blender, tmp_path, sample_path):
    import shutil

    from addon.blender.estimate_ops import load_result

    result = tmp_path / "result.json"
    shutil.copy2(sample_path / "gt.json", result)
    with pytest.raises(RuntimeError, match="Estimate panel"):
        blender.ops.spacetime.flip_limbs()  # nothing loaded yet: the message names the panel
    obj = load_result(blender.context.scene, result)[0]
    blender.context.view_layer.objects.active = obj
    blender.context.scene.frame_set(20)
    assert blender.ops.spacetime.flip_limbs(limbs="LEGS") == {"FINISHED"}
    before, after = read_joints(sample_path / "gt.json").players["1"], read_joints(result).players["1"]
    assert np.allclose(after.positions[19:], FIT_SKELETON.swap_limbs(before.positions[19:], legs=True), atol=1e-6)
    assert (tmp_path / "result.before-flip-1.json").is_file()


def test_overlay_operator_draws_the_skeleton_over_footage(blender, run_capture, tmp_path):
    import shutil

    assert blender.ops.spacetime.import_capture(directory=str(run_capture)) == {"FINISHED"}
    scene = blender.context.scene
    shutil.copy2(run_capture / "gt.json", tmp_path / "result.json")
    scene.spacetime.result_path = str(tmp_path / "result.json")
    scene.frame_set(10)
    assert blender.ops.spacetime.overlays() == {"FINISHED"}
    written = sorted((tmp_path / "overlays").glob("*_000010.png"))
    assert len(written) == 2
    import cv2

    drawn = cv2.imread(str(written[0]))[..., ::-1]
    plain = Capture.open(run_capture).read_footage(Capture.open(run_capture).camera_names[0], 10)
    assert (np.abs(drawn.astype(int) - plain.astype(int)).sum(axis=2) > 60).sum() > 100  # the skeleton is there
