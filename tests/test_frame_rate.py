"""Any frame rate on any database: captures at 29.97, 50 and 60 fps fitted with a 25 fps database.

Eq. 1's window compares the capture at the database neighbours' times (the nearest capture frame), the single-frame
match never looks at the rate, and the optimisation's temporal terms are rates in time, so that one second of the
same motion scores the same at every rate.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, limb_end_error_mm, naive_reference
from addon.core.results.joints import read_joints
from addon.core.results.metrics import score
from addon.core.estimate.optimise import temporal_terms, time_scale

RATES = (25.0, 29.97, 50.0, 60.0)
SECONDS = 1.0


@pytest.fixture(scope="module")
def captures(tmp_path_factory):
    """One second of the same walk (02_01, held out of walks_db) on the same body and cameras at each rate."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    root = tmp_path_factory.mktemp("frame-rates")
    out = {}
    for fps in RATES:
        spec = CaptureSpec([PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", heading_deg=25.0)],
                           n_frames=int(round(SECONDS * fps)), n_cameras=3, seed=5, footage=None, fps=fps)
        out[fps] = generate_capture(spec, root / f"walk_{fps:g}")
    return out


def _estimate(capture, db, out, *args):
    run = subprocess.run([sys.executable, "-m", "addon.cli", "estimate", str(capture), "--out", str(out),
                          "--database", str(db), *args], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    return run


@pytest.fixture(scope="module")
def initial_scores(captures, walks_db, tmp_path_factory):
    root = tmp_path_factory.mktemp("frame-rate-results")
    scores = {}
    for fps, capture in captures.items():
        for window in (1, 5):
            out = root / f"{fps:g}_{window}.json"
            _estimate(capture, walks_db.path, out, "--stages", "initial", "--window", str(window))
            result = read_joints(out)
            assert result.extra["fps"] == pytest.approx(fps)
            gt = read_joints(capture / "gt.json")
            scores[fps, window] = {**score(gt, result), "limb_ends_mm": limb_end_error_mm(gt, result)}
    return scores


@pytest.mark.parametrize("fps", [29.97, 50.0, 60.0])
def test_a_capture_at_any_rate_is_fitted_with_a_25_fps_database(initial_scores, captures, fps):
    """As accurate as the same second of motion at the database's own rate (measured: 64-66 mm against 64 mm on
    this walk), every frame fitted, with the window and with the single-frame match. The naive reference (the
    truth's mean pose on its pelvis, 69 mm) is near that over all joints; on the wrists and ankles it is 161 mm
    and the fits 54-61 mm (measured), so that a fit that lost the motion at one rate fails here."""
    base = initial_scores[25.0, 5]["rr_mpjpe_mm"]
    gt = read_joints(captures[fps] / "gt.json")
    naive_ends = limb_end_error_mm(gt, naive_reference(gt))
    for window in (1, 5):
        s = initial_scores[fps, window]
        assert s["coverage"] == 1.0, s
        assert s["rr_mpjpe_mm"] < base + 10.0, (fps, window, s["rr_mpjpe_mm"], base)
        assert s["mpjpe_mm"] < initial_scores[25.0, 5]["mpjpe_mm"] + 15.0, (fps, window, s)
        assert s["limb_ends_mm"] < 0.5 * naive_ends, (fps, window, s["limb_ends_mm"], naive_ends)


def test_the_temporal_terms_are_rates_in_time():
    """One smooth motion sampled at 25 and at 60 fps: per frame the same E_rot and E_p (the weights mean the same),
    where per-frame differences would shrink 2.4x (velocity) or 5.8x (acceleration) at 60 fps."""
    def sampled(fps):
        t = np.arange(0.0, 1.0, 1.0 / fps)
        x = np.zeros((len(t), 34))
        x[:, 0] = 1.5 * t + 0.2 * np.sin(3 * t)  # a run with a sway: metres
        x[:, 1] = 0.3 * t ** 2
        x[:, 5] = 0.8 * np.sin(2 * t)  # heading
        x[:, 6:] = 0.5 * np.sin(4 * t[:, None] + np.arange(28)[None] * 0.1)  # swings
        return t, x

    at = {}
    for fps in (25.0, 60.0):
        t, x = sampled(fps)
        near = np.argmin(np.abs(t - 0.5))  # the same instant
        rot_v, move_v = temporal_terms(x[near - 1:near], x[near:near + 1], scale=time_scale(fps))
        rot_a, move_a = temporal_terms(x[near - 1:near], x[near:near + 1], x[near + 1:near + 2], scale=time_scale(fps))
        at[fps] = np.array([rot_v[0], move_v[0], rot_a[0], move_a[0]])
    assert time_scale(25.0) == 1.0
    assert np.allclose(at[60.0], at[25.0], rtol=0.15), at
    # unscaled, the 60 fps terms would be far smaller: the test can tell
    t, x = sampled(60.0)
    near = np.argmin(np.abs(t - 0.5))
    plain = temporal_terms(x[near - 1:near], x[near:near + 1], x[near + 1:near + 2])[1][0]
    assert plain < 0.3 * at[25.0][3]


def test_all_stages_at_60_fps(captures, walks_db, initial_scores, tmp_path):
    """The whole estimate on the 60 fps capture: the optimisation improves on the initial poses as it does at 25."""
    out = tmp_path / "r.json"
    _estimate(captures[60.0], walks_db.path, out)
    result = read_joints(out)
    final = score(read_joints(captures[60.0] / "gt.json"), result)
    assert result.extra["stage"] == "final" and final["coverage"] == 1.0
    assert final["rr_mpjpe_mm"] < initial_scores[60.0, 5]["rr_mpjpe_mm"], final
    assert final["flip_rate_legs"] <= 0.1 and final["flip_rate_arms"] <= 0.1, final
    doc = json.loads(out.read_text())
    assert doc["fps"] == pytest.approx(60.0)
