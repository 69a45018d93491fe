import json

import numpy as np
import pytest

from addon.core.errors import CaptureError
from addon.core.results.joints import JointsFile, PlayerTrack, read_joints, write_joints
from addon.core.results.metrics import score
from addon.core.skeleton import FIT_JOINTS


def test_scores_agree_with_the_reference_scorer(sample_path):
    refs = [json.loads(line) for line in (sample_path.parent / "reference_results" / "s02_walk_3cam.scores.jsonl").read_text().splitlines()]
    gt = read_joints(sample_path / "gt.json")
    for ref in refs:
        result = read_joints(sample_path.parent / ref["result"])
        ours = score(gt, result)
        for key in ("mpjpe_mm", "rr_mpjpe_mm", "pck150", "flip_rate_arms", "flip_rate_legs", "coverage"):
            assert ours[key] == pytest.approx(ref[key], abs=1e-3), key
        assert ours["ok"] == ref["ok"] and ours["fitted_frames"] == ref["fitted_frames"]


def test_missing_frames_hold_the_nearest_fit_and_missing_players_fail(sample_path):
    gt = read_joints(sample_path / "gt.json")
    track = gt.players["1"]
    keep = np.arange(0, len(track.frames), 2)  # every other frame
    partial = JointsFile({"1": PlayerTrack(track.frames[keep], track.positions[keep])})
    s = score(gt, partial)
    assert s["coverage"] == pytest.approx(0.5) and s["ok"]
    assert 0 < s["mpjpe_mm"] < 40  # a held neighbouring pose of a walk is close but not exact
    gt2 = JointsFile({"1": track, "2": track})
    s = score(gt2, gt)
    assert not s["ok"] and s["failures"] == ["player 2 missing from the result"]


def test_flip_rate_counts_swapped_limbs(sample_path):
    gt = read_joints(sample_path / "gt.json")
    track = gt.players["1"]
    flipped = track.positions.copy()
    l, r = FIT_JOINTS.index("l_knee"), FIT_JOINTS.index("r_knee")
    la, ra = FIT_JOINTS.index("l_ankle"), FIT_JOINTS.index("r_ankle")
    flipped[:15, [l, r, la, ra]] = flipped[:15, [r, l, ra, la]]
    s = score(gt, JointsFile({"1": PlayerTrack(track.frames, flipped)}))
    # frames where the feet cross have nothing to swap; the rest of the first 15 count
    assert 0.15 <= s["flip_rate_legs"] <= 0.25 and s["flip_rate_arms"] == 0.0


def test_joints_round_trip_keeps_unknown_keys(tmp_path, sample_path):
    gt = read_joints(sample_path / "gt.json")
    gt.extra["stages"] = {"initial": {}}
    gt.players["1"].extra["bone_lengths"] = [0.3] * 14
    write_joints(tmp_path / "r.json", gt)
    back = read_joints(tmp_path / "r.json")
    assert back.extra["stages"] == {"initial": {}} and back.players["1"].extra["bone_lengths"] == [0.3] * 14
    assert np.abs(back.players["1"].positions - gt.players["1"].positions).max() < 1e-6


@pytest.mark.parametrize("change, message", [
    (lambda d: d.update(format="x"), "format"),
    (lambda d: d.update(joints=d["joints"][:-1]), "15 joints"),
    (lambda d: d["players"]["1"].update(frames=d["players"]["1"]["frames"][:-1]), "positions must be"),
    (lambda d: d["players"]["1"]["positions"][0][0].__setitem__(0, None), "positions"),
])
def test_malformed_joints_files_are_refused(tmp_path, sample_path, change, message):
    data = json.loads((sample_path / "gt.json").read_text())
    change(data)
    (tmp_path / "bad.json").write_text(json.dumps(data))
    with pytest.raises(CaptureError, match=message):
        read_joints(tmp_path / "bad.json")


def test_joints_in_another_order_are_reordered(tmp_path, sample_path):
    data = json.loads((sample_path / "gt.json").read_text())
    order = list(reversed(range(15)))
    data["joints"] = [data["joints"][i] for i in order]
    data["players"]["1"]["positions"] = [[p[i] for i in order] for p in data["players"]["1"]["positions"]]
    (tmp_path / "rev.json").write_text(json.dumps(data))
    assert np.array_equal(read_joints(tmp_path / "rev.json").players["1"].positions, read_joints(sample_path / "gt.json").players["1"].positions)
