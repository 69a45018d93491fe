"""Settings chosen out of sample: leave-one-subject-out cross-validation over the held-out suite (issue 22, item 2).

    .venv/bin/python -m bench.heldout_choice --option body_width=0,1          # a setting's candidate values
    .venv/bin/python -m bench.heldout_choice --option w_p=0.5,1 --option iterations=6,10
    .venv/bin/python -m bench.heldout_choice --option body_width=0,1 --subjects 01,03 --report-only

For every combination of the given values (``EstimateSettings`` fields; the rest at their defaults) each capture of
``bench.heldout``'s suite is estimated on its subject's held-out database (made by ``bench.heldout``, reused) and
scored at the final stage. The choice is then made as a user's data would meet it: for each subject, the values with
the lowest mean pelvis-relative MPJPE over the *other* subjects' captures are scored on that subject's captures.
The report gives every candidate's in-sample means (all captures, the numbers a tuner would look at) beside the
held-out score of choosing; ship the values chosen on most folds when their held-out score is the best.

Results are cached per candidate and capture in ``bench/out/heldout/choice.json``, keyed by all the settings the
candidate runs with (so a changed default re-runs it); after a change to the code rather than to a default, run with
``--fresh``. The report goes to ``bench/out/heldout_choice.md``.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from bench import heldout  # noqa: E402  (sets Blender's private config before anything imports bpy)

CACHE = heldout.OUT / "choice.json"
REPORT = REPO / "bench" / "out" / "heldout_choice.md"


def parse_option(text: str, settings_type) -> tuple[str, list]:
    """``name=v1,v2`` into the field's name and its values in the field's type."""
    name, sep, values = text.partition("=")
    known = {f.name: f for f in fields(settings_type)}
    if not sep or name not in known:
        raise SystemExit(f"--option must be FIELD=VALUE[,VALUE...] with FIELD an estimate setting, not {text!r}")
    kind = type(getattr(settings_type(), name))
    cast = (lambda v: v.lower() in ("1", "true", "yes")) if kind is bool else kind
    try:
        return name, [cast(v) for v in values.split(",") if v]
    except ValueError as error:
        raise SystemExit(f"--option {name}: {error}") from None


def candidate_name(candidate: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in candidate.items()) or "defaults"


def candidate_key(candidate: dict) -> str:
    """Every setting the candidate runs with: the same settings reuse a result whatever option named them, and a
    cached result of other defaults is not reused."""
    from dataclasses import asdict

    from addon.core.estimate.settings import EstimateSettings

    return json.dumps(asdict(replace(EstimateSettings(), **candidate)), sort_keys=True, default=str)


def estimate_candidates(plan: dict, candidates: list[dict], cache: dict, log=print) -> dict:
    """cache[key][capture] = final-stage scores, for every candidate and capture of ``plan`` not cached yet."""
    from addon.core.capture.format import Capture
    from addon.core.estimate.matching import Matcher
    from addon.core.estimate.pipeline import estimate
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score

    for subject, (patterns, entries) in plan.items():
        todo = [(c, e, s) for c in candidates for e, s in entries if e[0] not in cache.get(candidate_key(c), {})]
        if not todo:
            continue
        db = heldout.held_out_database(subject, patterns, log)
        matcher = Matcher(db)
        for candidate, entry, seed in todo:
            path = heldout.make_capture(entry, seed, log)
            gt = read_joints(path / "gt.json")
            ids = [int(p) for p in gt.players]
            started = time.perf_counter()
            fitted = estimate(Capture.open(path), db, replace(EstimateSettings(), players=ids, **candidate),
                              matcher=matcher)
            s = score(gt, JointsFile({p: PlayerTrack(r["optimise"].frames, r["optimise"].positions)
                                      for p, r in fitted.items()}))
            cache.setdefault(candidate_key(candidate), {})[entry[0]] = {
                "subject": subject, "cameras": entry[4], "rr_mm": s["rr_mpjpe_mm"], "world_mm": s["mpjpe_mm"],
                "flips_arms": s["flip_rate_arms"], "flips_legs": s["flip_rate_legs"],
                "seconds": time.perf_counter() - started,
                # how the optimisation ran, per player: iterations done and eq. 4 per frame after each
                "iterations": {p: r["optimise"].iterations for p, r in fitted.items()},
                "energy_history": {p: r["optimise"].energies for p, r in fitted.items()}}
            log(f"{candidate_name(candidate)}: {entry[0]} {s['rr_mpjpe_mm']:.1f} mm")
            CACHE.write_text(json.dumps(cache, indent=1))
        del db, matcher
    return cache


def cross_validate(results: dict) -> dict:
    """Per held-out subject the candidate chosen on the others and its score there; the pooled held-out mean."""
    keys = list(results)
    captures = sorted(set.intersection(*(set(results[k]) for k in keys)))
    subject_of = {c: results[keys[0]][c]["subject"] for c in captures}
    folds = {}
    held = []
    for subject in sorted(set(subject_of.values())):
        train = [c for c in captures if subject_of[c] != subject]
        test = [c for c in captures if subject_of[c] == subject]
        chosen = min(keys, key=lambda k: np.mean([results[k][c]["rr_mm"] for c in train]))
        scores = [results[chosen][c]["rr_mm"] for c in test]
        folds[subject] = {"chosen": chosen, "held_out_rr_mm": float(np.mean(scores))}
        held += scores
    return {"captures": captures, "folds": folds, "held_out_rr_mm": float(np.mean(held)) if held else None}


def report(results: dict, cv: dict) -> str:
    captures = cv["captures"]
    lines = ["# Settings chosen out of sample (leave one subject out)", "",
             f"`python -m bench.heldout_choice`; {len(captures)} captures of bench.heldout's suite, each on its "
             "subject's held-out database; final stage.", "",
             "| candidate | mean pelvis-relative mm (in-sample: every capture) | mean world mm | flips arms / legs "
             "| captures passing pelvis-relative target | folds choosing it |", "|---|---|---|---|---|---|"]
    for key, rows in results.items():
        r = [rows[c] for c in captures]
        passing = sum(x["rr_mm"] <= heldout.TARGET_RR_MM[x["cameras"]] for x in r)
        chosen = sum(f["chosen"] == key for f in cv["folds"].values())
        lines.append(f"| {key} | {np.mean([x['rr_mm'] for x in r]):.2f} | {np.mean([x['world_mm'] for x in r]):.2f} | "
                     f"{np.mean([x['flips_arms'] for x in r]):.3f} / {np.mean([x['flips_legs'] for x in r]):.3f} | "
                     f"{passing} of {len(r)} | {chosen} of {len(cv['folds'])} |")
    lines += ["", "| held-out subject | chosen on the other subjects | its captures' pelvis-relative mm |", "|---|---|---|"]
    lines += [f"| {s} | {f['chosen']} | {f['held_out_rr_mm']:.1f} |" for s, f in cv["folds"].items()]
    lines += ["", f"**Held-out mean of choosing by cross-validation: {cv['held_out_rr_mm']:.2f} mm pelvis-relative.**"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from addon.core.estimate.settings import EstimateSettings

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--option", action="append", default=[], help="FIELD=VALUE[,VALUE...] (repeatable)")
    parser.add_argument("--subjects", default=",".join(heldout.DEFAULT_SUBJECTS))
    parser.add_argument("--report-only", action="store_true", help="only the report, from the cached results")
    parser.add_argument("--fresh", action="store_true", help="forget the cached results (after a change to the code)")
    args = parser.parse_args(argv)
    options = [parse_option(o, EstimateSettings) for o in args.option]
    if not options:
        raise SystemExit("give at least one --option FIELD=VALUE[,VALUE...]")
    candidates = [dict(zip([n for n, _v in options], combo)) for combo in itertools.product(*[v for _n, v in options])]
    subjects = [s.strip() for s in args.subjects.split(",") if s.strip()]
    bad = [s for s in subjects if s not in heldout.SUBJECTS or s in heldout.NEVER]
    if bad:
        raise SystemExit(f"unknown or forbidden subject(s) {bad}: choose from {', '.join(heldout.SUBJECTS)}")
    plan = heldout.suite(subjects)
    cache = json.loads(CACHE.read_text()) if CACHE.is_file() and not args.fresh else {}
    if not args.report_only:
        cache = estimate_candidates(plan, candidates, cache, log=lambda line: print(line, file=sys.stderr, flush=True))
    names = {e[0] for _p, entries in plan.values() for e, _s in entries}
    results = {candidate_name(c): {k: v for k, v in cache.get(candidate_key(c), {}).items() if k in names}
               for c in candidates}
    if any(not rows for rows in results.values()):
        print("no results for some candidates yet", file=sys.stderr)
        return 1
    text = report(results, cross_validate(results))
    REPORT.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
