"""Benchmark: how far a one-pixel change of the masks moves the fit (issue 22: at most 10 mm).

    .venv/bin/python -m bench.bench_stability --database DB [CAPTURE ...]

Every capture (default: the development set beside a checkout) is fitted on its own masks and on copies whose
player silhouettes are eroded by one pixel, dilated by one pixel, or either in a random fifth of the camera-frames
(about the generator's own mask noise). Reported per capture, stage and perturbation: the mean distance between the
two fits' joints, pelvis-relative and in the world, and each fit's pelvis-relative error against the truth. The
database must hold out the captures' motion (the development set's: ``02_*`` and ``09_*``, e.g.
``database_builder.build --from .cache/databases/default.stpdb --exclude '02_*' '09_*' --out DB``). Writes
bench/out/stability.md and .json.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

PERTURBATIONS = [("erode", "erode", 1.0), ("dilate", "dilate", 1.0), ("either, 1 in 5", "either", 0.2)]
STAGES = ("initial", "consistency", "optimise")


def main(argv=None) -> int:
    from addon.core.capture.format import Capture
    from addon.core.database.format import PoseDatabase
    from addon.core.estimate.matching import Matcher
    from addon.core.estimate.pipeline import estimate
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score
    from bench import devset
    from bench.bench_prepare import fit_distance, perturbed_copy

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("captures", nargs="*", type=Path)
    parser.add_argument("--database", type=Path, required=True)
    parser.add_argument("--work", type=Path, default=REPO / "bench" / "out" / "stability")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "stability.md")
    args = parser.parse_args(argv)
    captures = args.captures or devset.available()
    if not captures:
        print("error: no captures (the development set is not beside this checkout): name some", file=sys.stderr)
        return 2
    db = PoseDatabase.load(args.database)
    matcher = Matcher(db)
    rows = []
    started = time.perf_counter()
    for path in captures:
        truth = Capture.open(path)
        gt = read_joints(path / "gt.json")
        ids = [int(p) for p in gt.players]
        settings = EstimateSettings(players=ids)
        fits = {"original": estimate(truth, db, settings, matcher=matcher)}
        for name, how, share in PERTURBATIONS:
            target = args.work / f"{path.name}-{how}-{share:g}"
            if target.exists():
                shutil.rmtree(target)
            perturbed_copy(truth, target, how, share, seed=len(rows))
            fits[name] = estimate(Capture.open(target), db, settings, matcher=matcher)
            shutil.rmtree(target)
        for stage in STAGES:
            errors = {k: score(gt, JointsFile({str(p): PlayerTrack(r[stage].frames, r[stage].positions)
                                                for p, r in fit.items()}))["rr_mpjpe_mm"] for k, fit in fits.items()}
            for name, _how, _share in PERTURBATIONS:
                moved = [fit_distance(fits["original"][str(p)][stage], fits[name][str(p)][stage]) for p in ids]
                rows.append({"capture": path.name, "stage": stage, "perturbation": name,
                             "moved_rr_mm": float(np.mean([m[0] for m in moved])),
                             "moved_world_mm": float(np.mean([m[1] for m in moved])),
                             "rr_original_mm": errors["original"], "rr_perturbed_mm": errors[name]})
        final = [r for r in rows if r["capture"] == path.name and r["stage"] == "optimise"]
        print(f"{path.name}: final moved " + ", ".join(f"{r['perturbation']} {r['moved_rr_mm']:.1f}" for r in final)
              + " mm", file=sys.stderr)
    seconds = time.perf_counter() - started
    lines = ["# Mask-noise stability", "",
             f"Database `{args.database}` ({db.n_entries} entries); command `python -m bench.bench_stability "
             f"--database {args.database} {' '.join(str(c) for c in args.captures)}`; {seconds:.0f} s.", "",
             "Mean joint distance between the fit on the capture's masks and on perturbed copies (1 px), mm; the "
             "target is at most 10 mm. RR: pelvis-relative MPJPE of each fit against the truth.", "",
             "| capture | stage | perturbation | moved pelvis-relative | moved world | RR original | RR perturbed |",
             "|---|---|---|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['capture']} | {r['stage']} | {r['perturbation']} | {r['moved_rr_mm']:.1f} | "
                     f"{r['moved_world_mm']:.1f} | {r['rr_original_mm']:.1f} | {r['rr_perturbed_mm']:.1f} |")
    final = [r["moved_rr_mm"] for r in rows if r["stage"] == "optimise"]
    lines += ["", f"Final fit moved {min(final):.1f}-{max(final):.1f} mm (mean {np.mean(final):.1f}); "
              f"{sum(m <= 10.0 for m in final)} of {len(final)} cases within 10 mm."]
    from addon.core import atomic

    atomic.write_text(args.out, "\n".join(lines) + "\n")
    atomic.write_text(args.out.with_suffix(".json"), json.dumps(rows, indent=1))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
