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

``--breakdown`` says where the final error lies (torso, arms, legs; heading and left-right labelling taken out)
and what a perfect estimate of the bone lengths would take off it (the optimisation again with the truth's).

``--lengths`` (only the initial stage, a few minutes) measures eq. 4's starting bone lengths against the truth's, by
each rule of ``length_start`` (:func:`addon.core.estimate.optimise.start_lengths`): their sum over the truth's, the
mean relative error per segment, and the triangulated lengths per quartile of the frames' E_t (the more the cameras'
hypotheses disagree, the shorter their average's bones); writes bench/out/energy_bias_lengths.md and .json.

``--starts`` also asks how near a start must be, and whether the database holds one near enough: the optimisation
runs again from the consistency stage's poses moved the share ``a`` of the way to the truth (``--blends``, joint
positions), and from the floor poses, in every frame the database pose nearest the truth (best heading, pelvis on the
truth's: the start a perfect lookup would give, no better than the coverage floor). Writes
bench/out/energy_bias.md and .json (``--out``).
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


def floor_poses(db, truth: np.ndarray, block: int = 50000) -> np.ndarray:
    """(F, 15, 3) per frame the database pose nearest the truth pose (pelvis-relative, after the turn about the
    vertical that fits it best), turned by that angle and put on the truth's pelvis: the coverage floor's poses."""
    from addon.core.skeleton import FIT_SKELETON
    from bench.devset import _best_heading_errors, best_heading_turned

    poses = FIT_SKELETON.forward(db.angle_poses())
    relative = poses - poses[:, :1]
    out = np.empty_like(truth)
    for t, pose in enumerate(truth):
        target = pose - pose[0]
        errors = np.concatenate([_best_heading_errors(target, relative[i:i + block])
                                 for i in range(0, len(relative), block)])
        nearest = int(np.argmin(errors))
        out[t] = best_heading_turned(target, relative[nearest:nearest + 1])[0] + pose[0]
    return out


def relative_mm(a: np.ndarray, b: np.ndarray) -> float:
    """Pelvis-relative MPJPE (mm) of poses a against b (F, 15, 3), frame for frame."""
    from bench.devset import pelvis_relative_distances

    return float(pelvis_relative_distances(a, b).mean() * 1000)


def start_distances(capture, player: str, result: dict, truth_file, db, settings, blends) -> dict:
    """The optimisation from starts between the consistency stage's poses and the truth, and from the floor poses:
    {name: (start mm, final mm, eq. 4 per frame)}, pelvis-relative against the truth."""
    from addon.core.estimate.optimise import optimise, prepare_views
    from addon.core.estimate.pipeline import chosen_shifts

    init = result["initial"]
    consistent = result.get("consistency", init)
    track = truth_file.players[player]
    keep = np.isin(init.frames, track.frames)
    frames = init.frames[keep]
    truth = np.asarray(track.positions)[np.searchsorted(track.frames, frames)]
    opt = settings.optimise_settings()
    views = prepare_views(capture, int(player), frames, (init.entries >= 0)[keep], opt.cell_stride)
    shifts = chosen_shifts(init, consistent)[keep]
    prior = np.asarray(db.pose_swing)[:, 1:]
    start = np.asarray(consistent.positions)[keep]
    starts = {f"a={a:g}": start + a * (truth - start) for a in blends}
    starts["floor"] = floor_poses(db, truth)
    out = {}
    for name, positions in starts.items():
        fitted = optimise(frames, positions, shifts, views, prior, opt, fps=capture.fps)
        out[name] = (relative_mm(positions, truth), relative_mm(fitted.positions, truth), fitted.energy_after)
    return out


JOINT_GROUPS = {"torso": ("thorax", "head", "l_shoulder", "r_shoulder", "l_hip", "r_hip"),
                "arms": ("l_elbow", "l_wrist", "r_elbow", "r_wrist"),
                "legs": ("l_knee", "l_ankle", "r_knee", "r_ankle")}


def breakdown(capture, player: str, result: dict, truth_file, db, settings) -> dict:
    """Where the final fit's pelvis-relative error lies, and what the truth's bone lengths would take off it.

    Per group of joints (torso: thorax, head, shoulders, hips; arms: elbows, wrists; legs: knees, ankles) the mean
    error (mm; the pelvis, 0 by construction, is in none: 6 torso + 4 arm + 4 leg errors over 15 give the MPJPE); the MPJPE with each frame turned to its best heading,
    and with its best limb labelling too (what heading and left-right errors cost); the fit's bone lengths over the
    truth's (their sum); and the optimisation again from the same start, shifts and errors as shipped with the bone
    lengths fixed at the truth's (a perfect length estimate: "truth lengths")."""
    from addon.core.estimate.pipeline import chosen_errors, chosen_shifts, run_optimise
    from addon.core.skeleton import FIT_JOINTS, FIT_SKELETON
    from bench.devset import _best_heading_errors, pelvis_relative_distances

    init, final = result["initial"], result["optimise"]
    start = result.get("consistency", init)
    track = truth_file.players[player]
    tf = np.asarray(track.frames)
    keep = np.isin(final.frames, tf)
    truth = np.asarray(track.positions)[np.searchsorted(tf, final.frames[keep])]
    fit = final.positions[keep]
    per_joint = pelvis_relative_distances(fit, truth).mean(axis=0) * 1000  # (15,)
    groups = {name: float(np.mean([per_joint[FIT_JOINTS.index(j)] for j in joints]))
              for name, joints in JOINT_GROUPS.items()}
    rel_t, rel_f = truth - truth[:, :1], fit - fit[:, :1]
    heading_free = np.array([_best_heading_errors(g, q[None])[0] for g, q in zip(rel_t, rel_f)])
    labelled = np.array([min(_best_heading_errors(g, FIT_SKELETON.swap_limbs(q, arms=a, legs=b)[None])[0]
                             for a in (False, True) for b in (False, True)) for g, q in zip(rel_t, rel_f)])
    lengths = FIT_SKELETON.segment_lengths(np.asarray(track.positions)).mean(axis=0)
    fixed = run_optimise(capture, db, int(player), init, start.positions, settings, lengths=lengths,
                         shifts=chosen_shifts(init, start), errors=chosen_errors(init, start))
    keep_fixed = np.isin(fixed.frames, tf)
    truth_fixed = np.asarray(track.positions)[np.searchsorted(tf, fixed.frames[keep_fixed])]
    return {"per_joint_mm": [round(float(v), 1) for v in per_joint], "groups_mm": groups,
            "heading_free_mm": float(heading_free.mean() * 1000), "labelled_mm": float(labelled.mean() * 1000),
            "length_ratio": float(FIT_SKELETON.segment_lengths(fit).mean(axis=0)[1:].sum() / lengths[1:].sum()),
            "truth_lengths_mm": relative_mm(fixed.positions[keep_fixed], truth_fixed),
            "truth_lengths_energy": fixed.energy_after}


def generator_body(capture_path: Path, player: str) -> dict:
    """The generator's body of a player (gt.json "bodies": scale, width, inflate_m), what the lengths' error
    follows; {} where the capture has none."""
    body = json.loads((capture_path / "gt.json").read_text()).get("bodies", {}).get(player) or {}
    return {k: body[k] for k in ("scale", "width", "inflate_m") if k in body}


def start_length_errors(player: str, init, truth_file) -> dict:
    """Eq. 4's starting bone lengths of one player by every rule of ``length_start``, against the truth's mean
    lengths: their sum over the truth's and the mean of |l / l_truth - 1| over the 14 segments; and the triangulated
    per-frame lengths' sum over the truth's, median per quartile of E_t (lowest first)."""
    from addon.core.estimate.optimise import LENGTH_STARTS, start_lengths
    from addon.core.skeleton import FIT_SKELETON

    truth = FIT_SKELETON.segment_lengths(np.asarray(truth_file.players[player].positions)).mean(axis=0)
    rules = {}
    for how in LENGTH_STARTS:
        lengths = start_lengths(init.positions, init.error, init.hypothesis_lengths, how)
        rules[how] = {"sum_ratio": float(lengths[1:].sum() / truth[1:].sum()),
                      "segment_error": float(np.abs(lengths[1:] / truth[1:] - 1.0).mean())}
    per_frame = FIT_SKELETON.segment_lengths(init.positions)[:, 1:].sum(axis=1) / truth[1:].sum()
    quartile = np.digitize(init.error, np.quantile(init.error, [0.25, 0.5, 0.75]))
    return {"rules": rules, "by_error_quartile": [float(np.median(per_frame[quartile == q])) if (quartile == q).any()
                                                  else float("nan") for q in range(4)]}


def lengths_report(rows: list, command: str, seconds: float) -> str:
    from addon.core.estimate.optimise import LENGTH_STARTS

    lines = ["# Eq. 4's starting bone lengths against the truth's", "",
             f"Command `{command}`; {seconds:.0f} s. The initial stage of every capture of the leave-one-subject-out "
             "suite on its held-out database. Per rule of `length_start`: the lengths' sum over the truth's, and the "
             "mean relative error over the 14 segments; then the triangulated per-frame lengths (sum over the "
             "truth's, median) per quartile of the frames' E_t, from the frames where the cameras agree best.", "",
             "| capture | body width | " + " | ".join(f"{h} sum / segments" for h in LENGTH_STARTS)
             + " | triangulated by E_t quartile |", "|---|---:|" + "---|" * len(LENGTH_STARTS) + "---|"]
    for r in rows:
        cells = [f"{r['lengths']['rules'][h]['sum_ratio']:.3f} / {100 * r['lengths']['rules'][h]['segment_error']:.1f} %"
                 for h in LENGTH_STARTS]
        lines.append(f"| {r['capture']} | {r.get('body', {}).get('width', float('nan')):.3f} | " + " | ".join(cells)
                     + " | " + " / ".join(f"{v:.3f}" for v in r["lengths"]["by_error_quartile"]) + " |")
    if rows:
        lines += ["", "Means: " + "; ".join(
            f"{h} {np.mean([r['lengths']['rules'][h]['sum_ratio'] for r in rows]):.3f} of the truth's sum, "
            f"{100 * np.mean([r['lengths']['rules'][h]['segment_error'] for r in rows]):.2f} % per segment"
            for h in LENGTH_STARTS) + "; triangulated by E_t quartile " + " / ".join(
            f"{np.nanmean([r['lengths']['by_error_quartile'][q] for r in rows]):.3f}" for q in range(4)) + "."]
        widths = [r for r in rows if "width" in r.get("body", {})]
        if len(widths) >= 3:
            lines += ["", "Correlation of the sum's ratio with the body's width: " + ", ".join(
                f"{h} {np.corrcoef([r['lengths']['rules'][h]['sum_ratio'] for r in widths], [r['body']['width'] for r in widths])[0, 1]:.2f}"
                for h in LENGTH_STARTS) + "."]
    return "\n".join(lines) + "\n"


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
    if rows and "breakdown" in rows[0]:
        lines += ["", "## Where the error lies, and what the truth's bone lengths would take off", "",
                  "Final pelvis-relative error per group of joints (mean over its joints, mm); the MPJPE with every "
                  "frame at its best heading, and with its best limb labelling too; the fit's bone lengths over the "
                  "truth's (sum); the optimisation again as shipped (same start, shifts, errors) with the bone "
                  "lengths fixed at the truth's.", "",
                  "| capture | final mm | torso / arms / legs mm | heading free mm | + labelling mm | lengths fit / "
                  "truth | truth lengths mm |", "|---|---:|---|---:|---:|---:|---:|"]
        for r in rows:
            b = r["breakdown"]
            g = b["groups_mm"]
            lines.append(f"| {r['capture']} | {r['final_rr_mm']:.1f} | {g['torso']:.0f} / {g['arms']:.0f} / "
                         f"{g['legs']:.0f} | {b['heading_free_mm']:.1f} | {b['labelled_mm']:.1f} | "
                         f"{b['length_ratio']:.3f} | {b['truth_lengths_mm']:.1f} |")
        mean = {k: np.mean([r["breakdown"][k] for r in rows])
                for k in ("heading_free_mm", "labelled_mm", "length_ratio", "truth_lengths_mm")}
        groups = {k: np.mean([r["breakdown"]["groups_mm"][k] for r in rows]) for k in JOINT_GROUPS}
        lines += ["", f"Means: final {np.mean([r['final_rr_mm'] for r in rows]):.1f} mm; torso "
                  f"{groups['torso']:.1f}, arms {groups['arms']:.1f}, legs {groups['legs']:.1f}; heading free "
                  f"{mean['heading_free_mm']:.1f}, with the best labelling {mean['labelled_mm']:.1f}; lengths "
                  f"{mean['length_ratio']:.3f} of the truth's; with the truth's lengths {mean['truth_lengths_mm']:.1f} "
                  f"(nearer the truth on {sum(r['breakdown']['truth_lengths_mm'] < r['final_rr_mm'] for r in rows)} "
                  f"of {len(rows)})."]
        bodies = [r for r in rows if len(r.get("body", {})) == 3]
        if len(bodies) >= 3:
            ratio = np.array([r["breakdown"]["length_ratio"] for r in bodies])
            lines += ["", "Correlation of the fit's lengths over the truth's with the body's " + ", ".join(
                f"{k} {np.corrcoef(ratio, [r['body'][k] for r in bodies])[0, 1]:.2f}"
                for k in ("scale", "width", "inflate_m")) + f" ({len(bodies)} captures)."]
    starts = [name for name in (rows[0].get("starts") or {})] if rows else []
    if starts:
        lines += ["", "## How near a start must be", "",
                  "The optimisation again, from the consistency stage's poses moved the share a of the way to the truth "
                  "(the run from the truth is the table above), and from the floor poses (per frame the database pose nearest the truth, best "
                  "heading, on the truth's pelvis). Each cell: the start's pelvis-relative mm -> the fit's (eq. 4 per "
                  "frame).", "",
                  "| capture | consistent -> final | " + " | ".join(starts) + " |",
                  "|---|---|" + "---|" * len(starts)]
        for r in rows:
            cells = [f"{r['starts'][k][0]:.0f} -> {r['starts'][k][1]:.1f} ({r['starts'][k][2]:.3f})" for k in starts]
            lines.append(f"| {r['capture']} | {r['consistent_rr_mm']:.0f} -> {r['final_rr_mm']:.1f} "
                         f"({r['energy_final']:.3f}) | " + " | ".join(cells) + " |")
        means = [np.mean([r["starts"][k][1] for r in rows]) for k in starts]
        lines += ["", "Mean final mm: shipped " + f"{np.mean([r['final_rr_mm'] for r in rows]):.1f}, "
                  + ", ".join(f"from {k} {m:.1f}" for k, m in zip(starts, means)) + "."]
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
    parser.add_argument("--starts", action="store_true",
                        help="also optimise from starts between the consistent poses and the truth, and from the "
                             "database's floor poses (how near a start must be)")
    parser.add_argument("--blends", default="0.75,0.5,0.25", help="with --starts: the shares of the way to the truth")
    parser.add_argument("--captures", default="", help="only these captures of the suite (comma-separated names)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also the error per group of joints, heading and labelling free, and the optimisation "
                             "with the truth's bone lengths")
    parser.add_argument("--lengths", action="store_true",
                        help="only eq. 4's starting bone lengths by every rule against the truth's (the initial stage)")
    args = parser.parse_args(argv)
    if args.lengths and args.out == REPORT:
        args.out = REPORT.with_name("energy_bias_lengths.md")
    changes = {}
    for text in args.set:
        name, values = parse_option(text, EstimateSettings)
        changes[name] = values[0]
    settings = replace(EstimateSettings(), **changes).validate()
    started = time.perf_counter()
    rows = []
    chosen = set(args.captures.split(",")) if args.captures else None
    for subject, (patterns, entries) in heldout.suite(args.subjects.split(",")).items():
        entries = [(entry, seed) for entry, seed in entries if chosen is None or entry[0] in chosen]
        if not entries:
            continue
        db = heldout.held_out_database(subject, patterns)
        matcher = Matcher(db)
        for entry, seed in entries:
            path = heldout.make_capture(entry, seed)
            capture = Capture.open(path)
            truth = read_joints(path / "gt.json")
            players = [int(p) for p in truth.players]
            if args.lengths:
                fitted = estimate(capture, db, replace(settings, players=players, stages=("initial",)),
                                  matcher=matcher)
                for player, result in fitted.items():
                    rows.append({"capture": entry[0], "player": player, "cameras": entry[4],
                                 "body": generator_body(path, player),
                                 "lengths": start_length_errors(player, result["initial"], truth)})
                    print(f"{entry[0]}: " + ", ".join(f"{h} {v['sum_ratio']:.3f}" for h, v in
                                                      rows[-1]["lengths"]["rules"].items()), file=sys.stderr, flush=True)
                continue
            fitted = estimate(capture, db, replace(settings, players=players), matcher=matcher)
            for player, result in fitted.items():
                row = {"capture": entry[0], "player": player, "cameras": entry[4],
                       **player_bias(capture, player, result, truth, db, settings)}
                if args.starts:
                    from bench.bench_prepare import fit_distance

                    row["consistent_rr_mm"] = fit_distance(result.get("consistency", result["initial"]),
                                                           truth.players[player])[0]
                    row["energy_final"] = result["optimise"].energy_after
                    row["starts"] = start_distances(capture, player, result, truth, db, settings,
                                                    [float(a) for a in args.blends.split(",") if a])
                if args.breakdown:
                    row["breakdown"] = breakdown(capture, player, result, truth, db, settings)
                    row["body"] = generator_body(path, player)
                rows.append(row)
                print(f"{entry[0]}: final {row['final_rr_mm']:.1f} mm, from the truth {row['from_truth_rr_mm']:.1f}",
                      file=sys.stderr, flush=True)
        del db, matcher
    command = "python -m bench.energy_bias" + "".join(f" --set {t}" for t in args.set) + (
        " --starts" + (f" --blends {args.blends}" if args.blends != "0.75,0.5,0.25" else "") if args.starts else "") + (
        f" --captures {args.captures}" if args.captures else "") + (" --breakdown" if args.breakdown else "") + (
        " --lengths" if args.lengths else "") + (
        f" --subjects {args.subjects}" if args.subjects != ",".join(heldout.DEFAULT_SUBJECTS) else "")
    text = (lengths_report if args.lengths else report)(rows, command, time.perf_counter() - started)
    atomic.write_text(args.out, text)
    atomic.write_text(args.out.with_suffix(".json"), json.dumps(rows, indent=1))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
