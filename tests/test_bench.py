"""The benchmark's smoke test: one tiny capture through generator, every stage, scorer and report."""
import json
import subprocess
import sys

from conftest import ROOT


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
    assert scores["final"]["coverage"] == 1.0 and scores["final"]["rr_mpjpe_mm"] < 120
    assert (out / "error_per_frame.png").stat().st_size > 1000 and (out / "error_per_joint.png").is_file()
    truth = json.loads((out / "captures" / "smoke_walk_2cam" / "truth_cameras.json").read_text())
    noise = truth["cameras"][0]["calibration_noise"]
    assert noise["model"].startswith("image-consistent") and noise["pitch_reproj_rms_px"] < 40
