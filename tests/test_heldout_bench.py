"""The leave-one-subject-out benchmark (bench.heldout): its suite holds what issue 22 asks, and its held-out
databases (when they have been made) drop exactly the subject's clips and the Daz clips given its proportions."""
import fnmatch
import json

import numpy as np
import pytest

from bench import heldout
from addon.core.database.bvh import resampled_frame_count


def _all_entries():
    return [(subject, entry, seed) for subject, (_p, entries) in heldout.suite(heldout.DEFAULT_SUBJECTS).items()
            for entry, seed in entries]


def test_suite_covers_the_issue():
    rows = _all_entries()
    assert len(heldout.DEFAULT_SUBJECTS) >= 6 and len(rows) >= 20
    assert {e[4] for _s, e, _seed in rows} == {2, 3}
    assert {e[5] for _s, e, _seed in rows} == {True, False}
    assert sum(e[6] for _s, e, _seed in rows) > len(rows) / 2  # mask noise on in most
    assert len({seed for *_x, seed in rows}) == len(rows)  # a body and kit of its own per capture
    motions = " ".join(e[7] for _s, e, _seed in rows)
    for word in ("hop", "kick", "crouch", "turn", "jump", "stop"):
        assert word in motions, word


def test_every_capture_is_its_subjects_and_fits_its_clip():
    for subject, entry, _seed in _all_entries():
        assert subject not in heldout.NEVER
        patterns = heldout.SUBJECTS[subject][0]
        assert any(fnmatch.fnmatch(entry[1], p) for p in patterns), entry
        assert 40 <= entry[3] <= 75
        n = resampled_frame_count(heldout.REPO / heldout.clip_path(entry[1]), 25.0)
        assert round(entry[2] * 25) + entry[3] <= n, entry


def test_bodies_are_unlike_the_template():
    specs = [heldout.capture_spec(e, s) for _sub, e, s in _all_entries()]
    widths = [sp.players[0].width for sp in specs]
    inflations = [sp.players[0].inflate_m for sp in specs]
    assert min(widths) < 0.94 and max(widths) > 1.07  # beyond the database's slim and heavy builds
    assert min(inflations) < 0.006 and max(inflations) > 0.026
    assert max(abs(v - 1) for sp in specs for v in sp.players[0].proportions.values()) > 0.08
    assert heldout.capture_spec(*_all_entries()[0][1:]) == specs[0]  # fixed seeds


@pytest.mark.parametrize("subject", heldout.DEFAULT_SUBJECTS)
def test_cached_held_out_database_drops_exactly_the_subject(subject):
    path = heldout.OUT / f"without_{subject}.stpdb"
    source = heldout.SOURCE_DB
    if not (path / "header.json").is_file() or not (source / "header.json").is_file():
        pytest.skip("held-out database not made (python -m bench.heldout --stage databases)")
    src = json.loads((source / "header.json").read_text())
    held = json.loads((path / "header.json").read_text())
    patterns = heldout.SUBJECTS[subject][0]
    own = {c for c in src["clips"] if any(fnmatch.fnmatch(c, p) for p in patterns)}
    real = {c.split("_")[0] for c in own if c not in src.get("donors", {})}
    donors = {c for c, d in src.get("donors", {}).items() if d in real}
    assert set(held["held_out"]["clips"]) == own | donors
    # every kept pose is one of the source's, and none of a dropped clip's
    a = np.load(path / "fit_positions.npy", mmap_mode="r")
    b = np.load(source / "fit_positions.npy", mmap_mode="r")
    assert 0 < len(a) < len(b)
    key = lambda x: np.ascontiguousarray(np.asarray(x, np.float32).reshape(len(x), -1)).view(  # noqa: E731
        np.dtype((np.void, 45 * 4))).ravel()
    assert np.isin(key(a), key(b)).all()
    src_clip = np.asarray(src["clips"])[np.load(source / "segment_source.npy")][np.load(source / "clip_of_pose.npy")]
    dropped = np.isin(src_clip, sorted(own | donors))
    assert dropped.any()
    assert len(a) == int((~dropped).sum())


def test_a_setting_is_chosen_on_the_other_subjects_and_scored_on_the_held_out_one():
    """bench.heldout_choice: each fold picks the candidate best on the other subjects, so a candidate that is best
    in-sample only because of one subject is not chosen for that subject, and the held-out score says so."""
    from bench.heldout_choice import cross_validate, parse_option
    from addon.core.estimate.settings import EstimateSettings

    def row(subject, rr):
        return {"subject": subject, "cameras": 3, "rr_mm": rr, "world_mm": rr, "flips_arms": 0.0, "flips_legs": 0.0}

    # "a" is better on subjects 01 and 03 by 1 mm; "b" is much better on 05 alone, enough to win the in-sample mean
    results = {"a": {"c01": row("01", 50.0), "c03": row("03", 60.0), "c05": row("05", 100.0)},
               "b": {"c01": row("01", 51.0), "c03": row("03", 61.0), "c05": row("05", 80.0)}}
    assert np.mean([r["rr_mm"] for r in results["b"].values()]) < np.mean([r["rr_mm"] for r in results["a"].values()])
    cv = cross_validate(results)
    assert {s: f["chosen"] for s, f in cv["folds"].items()} == {"01": "b", "03": "b", "05": "a"}
    assert cv["held_out_rr_mm"] == pytest.approx((51.0 + 61.0 + 100.0) / 3)  # worse than either candidate's mean
    assert parse_option("body_width=0,1.5", EstimateSettings) == ("body_width", [0.0, 1.5])
    with pytest.raises(SystemExit):
        parse_option("no_such_field=1", EstimateSettings)


def test_frame_errors_follow_the_truths_frames_and_leave_unfitted_ones_out():
    """bench.devset.frame_errors_mm: per truth frame the fit's pelvis-relative error in the metric's units (mm, the
    15 joints' mean with the pelvis at 0), NaN where the fit has no frame; a translated copy of the truth scores 0."""
    from addon.core.results.joints import JointsFile, PlayerTrack
    from bench.devset import frame_errors_mm

    rng = np.random.default_rng(3)
    truth = rng.normal(size=(6, 15, 3))
    gt = JointsFile({"1": PlayerTrack(np.arange(10, 16), truth)})
    moved = truth[[0, 2, 3, 5]] + np.array([1.0, 2.0, 0.5])  # the whole pose moved: no pelvis-relative error
    moved[1, 4] += np.array([0.0, 0.0, 0.15])  # frame 12: one joint 150 mm off, 10 mm over the 15 joints
    fit = PlayerTrack(np.array([10, 12, 13, 15]), moved)
    errors = frame_errors_mm(gt, {"1": fit}, [1])
    assert errors.shape == (6,) and np.isnan(errors[[1, 4]]).all()
    assert np.allclose(errors[[0, 3, 5]], 0.0, atol=1e-9) and errors[2] == pytest.approx(10.0)
    assert np.isnan(frame_errors_mm(gt, {}, [1])).all()  # a player the fit lost: every frame unfitted
