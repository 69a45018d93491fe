"""The benchmark's smoke test: one tiny capture through generator, every stage, scorer and report."""
import json
import subprocess
import sys

from conftest import LIMB_ENDS, ROOT, limb_end_error_mm, naive_reference
from addon.core.results.joints import read_joints
from addon.core.skeleton import FIT_JOINTS


def test_benchmark_smoke_suite(tmp_path):
    out = tmp_path / "bench"
    done = subprocess.run([sys.executable, "-m", "bench.run", "--suite", "smoke", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    report = (out / "report.md").read_text()
    for label in ("single-frame lookup", "space-time initial", "+ consistency", "+ optimisation", "Overall"):
        assert label in report
    results = json.loads((out / "results.json").read_text())
    scores = results["own"]["smoke_walk_2cam"]["scores"]
    # measured 52.6 mm; the naive reference (the truth's mean pose on its pelvis, 53.1 mm over 12 frames of a walk)
    # is beaten on the wrists and ankles, where the motion is: measured 57.9 mm against its 119
    assert scores["final"]["coverage"] == 1.0 and scores["final"]["rr_mpjpe_mm"] < 65, scores["final"]
    gt = read_joints(out / "captures" / "smoke_walk_2cam" / "gt.json")
    per_joint = results["own"]["smoke_walk_2cam"]["per_joint"]["final"]  # world mm, each joint's mean over the frames
    ends = sum(per_joint[FIT_JOINTS.index(j)] for j in LIMB_ENDS) / len(LIMB_ENDS)
    assert ends < 0.7 * limb_end_error_mm(gt, naive_reference(gt)), ends
    assert (out / "error_per_frame.png").stat().st_size > 1000 and (out / "error_per_joint.png").is_file()
    truth = json.loads((out / "captures" / "smoke_walk_2cam" / "truth_cameras.json").read_text())
    noise = truth["cameras"][0]["calibration_noise"]
    assert noise["model"].startswith("image-consistent") and noise["pitch_reproj_rms_px"] < 40
