"""Benchmark: is the energy or the search at fault? The optimisation started from the truth (issue 22, items 4-5).

    .venv/bin/python -m bench.energy_bias [--subjects 01,03] [--set FIELD=VALUE ...]

For every capture of the leave-one-subject-out suite (``bench.heldout``: its held-out databases and captures,
made there and reused), the estimate runs as shipped (``--set`` changes an ``EstimateSettings`` field), and then
the optimisation runs again from the truth itself: the truth's poses and bone lengths, the fit's camera shifts,
the same views and settings. Where that run ends is the minimum of eq. 4 nearest the truth, so

- its distance from the truth (pelvis-relative, mm) is what the energy alone costs: no search, however good,
  ends nearer than that minimum unless eq. 4 changes ("energy bias");
- the final fit's distance from the truth less that is what the search loses ("search loss").

Per capture the report gives both, eq. 4 per frame of the fit, of the truth and of the run from the truth, and which
weighted terms of eq. 4 the run from the truth lowered most on its way from the truth (what pulls the minimum away).
Writes bench/out/energy_bias.md and .json.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from bench import heldout  # noqa: E402  (sets Blender's private config before anything imports bpy)
from bench.heldout_choice import parse_option  # noqa: E402

REPORT = REPO / "bench" / "out" / "energy_bias.md"


def weighted_terms(terms: dict, settings) -> dict:
    """Eq. 4's terms per frame (as ``sequence_energy`` and ``OptimiseResult`` give them) times their weights."""
    weights = {"E_s": settings.w_s, "E_f": settings.w_f, "E_DB": settings.w_db, "E_rot": settings.w_rot,
               "E_p": settings.w_p, "E_l": settings.w_l}
    return {k: float(v) * weights[k] for k, v in terms.items() if k in weights}


def player_bias(capture, player: str, result: dict, truth_file, db, settings) -> dict:
    """The fit, the truth and the optimisation from the truth of one player, on the fit's views and shifts."""
    from addon.core.estimate.optimise import optimise, prepare_views, sequence_energy
    from bench.bench_prepare import fit_distance

    init, final = result["initial"], result["optimise"]
    track = truth_file.players[player]
    keep = np.isin(init.frames, track.frames)
    frames = init.frames[keep]
    truth = np.asarray(track.positions)[np.searchsorted(track.frames, frames)]
    views = prepare_views(capture, int(player), frames, (init.entries >= 0)[keep])
    shifts = final.shifts[keep]
    prior = np.asarray(db.pose_swing)[:, 1:]
    opt = settings.optimise_settings()
    fit_e, _ = sequence_energy(frames, final.positions[keep], shifts, views, prior, opt, lengths=final.lengths,
                               fps=capture.fps, body_width=final.body_width)
    truth_e, truth_terms = sequence_energy(frames, truth, shifts, views, prior, opt, fps=capture.fps)
    started = time.perf_counter()
    from_truth = optimise(frames, truth, shifts, views, prior, opt, fps=capture.fps)
    before, after = weighted_terms(truth_terms, opt), weighted_terms(from_truth.terms_after, opt)
    # pelvis-relative, over the frames both hold (the fit's frames of the truth)
    return {"frames": int(len(frames)), "final_rr_mm": fit_distance(final, track)[0],
            "from_truth_rr_mm": fit_distance(from_truth, track)[0],
            "energy_fit": fit_e, "energy_truth": truth_e, "energy_from_truth": from_truth.energy_after,
            "truth_terms": before, "from_truth_terms": after,
            "iterations_from_truth": from_truth.iterations, "seconds_from_truth": time.perf_counter() - started}


def report(rows: list, command: str, seconds: float) -> str:
    lines = ["# Energy or search: the optimisation started from the truth", "",
             f"Command `{command}`; {seconds:.0f} s. Every capture of the leave-one-subject-out suite on its "
             "held-out database. *From truth*: the optimisation run from the truth's poses and lengths with the "
             "fit's camera shifts; its distance from the truth is the energy's own bias, and the final fit's "
             "distance less it is what the search loses. Eq. 4 per frame. *Pulls*: the weighted terms the run from "
             "the truth lowered most (truth's value -> the run's).", "",
             "| capture | cams | final mm | from truth mm | search loses mm | eq. 4 fit / truth / from truth | pulls |",
             "|---|---|---:|---:|---:|---|---|"]
    for r in rows:
        drops = sorted(r["truth_terms"], key=lambda k: r["from_truth_terms"][k] - r["truth_terms"][k])[:2]
        pulls = ", ".join(f"{k} {r['truth_terms'][k]:.4f} -> {r['from_truth_terms'][k]:.4f}" for k in drops)
        lines.append(f"| {r['capture']} | {r['cameras']} | {r['final_rr_mm']:.1f} | {r['from_truth_rr_mm']:.1f} | "
                     f"{r['final_rr_mm'] - r['from_truth_rr_mm']:.1f} | {r['energy_fit']:.4f} / "
                     f"{r['energy_truth']:.4f} / {r['energy_from_truth']:.4f} | {pulls} |")
    if rows:
        final = np.array([r["final_rr_mm"] for r in rows])
        bias = np.array([r["from_truth_rr_mm"] for r in rows])
        lines += ["", f"Mean over {len(rows)} player-captures: final {final.mean():.1f} mm, from the truth "
                  f"{bias.mean():.1f} mm (the energy's bias), so the search loses {(final - bias).mean():.1f} mm; "
                  f"the search loses more than the energy costs on {int(((final - bias) > bias).sum())}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from addon.core.capture.format import Capture
    from addon.core.estimate.matching import Matcher
    from addon.core.estimate.pipeline import estimate
    from addon.core.estimate.settings import EstimateSettings
    from addon.core import atomic
    from addon.core.results.joints import read_joints

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", default=",".join(heldout.DEFAULT_SUBJECTS))
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="an EstimateSettings field for the whole run (default: the shipped settings)")
    parser.add_argument("--out", type=Path, default=REPORT)
    args = parser.parse_args(argv)
    changes = {}
    for text in args.set:
        name, values = parse_option(text, EstimateSettings)
        changes[name] = values[0]
    settings = replace(EstimateSettings(), **changes).validate()
    started = time.perf_counter()
    rows = []
    for subject, (patterns, entries) in heldout.suite(args.subjects.split(",")).items():
        db = heldout.held_out_database(subject, patterns)
        matcher = Matcher(db)
        for entry, seed in entries:
            path = heldout.make_capture(entry, seed)
            capture = Capture.open(path)
            truth = read_joints(path / "gt.json")
            fitted = estimate(capture, db, replace(settings, players=[int(p) for p in truth.players]),
                              matcher=matcher)
            for player, result in fitted.items():
                row = {"capture": entry[0], "player": player, "cameras": entry[4],
                       **player_bias(capture, player, result, truth, db, settings)}
                rows.append(row)
                print(f"{entry[0]}: final {row['final_rr_mm']:.1f} mm, from the truth {row['from_truth_rr_mm']:.1f}",
                      file=sys.stderr, flush=True)
        del db, matcher
    command = "python -m bench.energy_bias" + "".join(f" --set {t}" for t in args.set) + (
        f" --subjects {args.subjects}" if args.subjects != ",".join(heldout.DEFAULT_SUBJECTS) else "")
    text = report(rows, command, time.perf_counter() - started)
    atomic.write_text(args.out, text)
    atomic.write_text(args.out.with_suffix(".json"), json.dumps(rows, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
