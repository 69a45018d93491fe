"""Leave-one-subject-out: every capture's motion held out of the database it is estimated with (issue 22, item 1).

    .venv/bin/python -m bench.heldout                        # every subject (make bench-heldout)
    .venv/bin/python -m bench.heldout --subjects 01,05       # some subjects (the report covers those with results)
    .venv/bin/python -m bench.heldout --quick                # one capture of each of the first two subjects
    .venv/bin/python -m bench.heldout --stage databases      # only the held-out databases (or: captures, estimate)
    .venv/bin/python -m bench.heldout --report-only          # the report from the results already under bench/out/heldout

For each shipped subject (never 02, the development set's, nor the reserved 11 and 131) a database without it:
``addon.core.database.assemble.hold_out`` copies ``.cache/databases/default.stpdb`` (every shipped clip, `make
database`) without the subject's clips and without the Daz clips that were given its proportions (the header's
"donors"), in seconds and without rendering. That copy is a little harder than a fresh build without those clips:
the near-duplicate pruning was decided with the held-out clips present, so poses of other clips pruned as their
near-duplicates stay pruned. Then about three synthetic broadcast captures of the subject's clips (``addon.synthesis``,
no footage) on bodies unlike the template: per capture its own overall scale (0.95-1.10), segment proportions
(+-12 %), width and inflation spanning and exceeding the database's three builds (slim 0.94 / 6 mm to heavy 1.07 /
26 mm) and a kit of its own, all drawn from a fixed seed; 2 and 3 cameras, loose and exact calibration, mask noise on
most; motions with hops, kicks, a rise from a crouch to a walk, turns, jumps and stops; 40-75 frames at 25 fps.
Each is estimated with default settings (all three stages) on its subject's held-out database and scored per stage
with ``bench.devset`` (pelvis-relative and world MPJPE, PCK@150, flips, coverage floor, calibration floor, eq. 4 of
fit and truth). Writes ``bench/out/heldout.md`` and ``bench/out/heldout.json``; databases, captures and per-subject
results are cached under ``bench/out/heldout/`` (rebuilt when their settings change).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

SOURCE_DB = REPO / ".cache" / "databases" / "default.stpdb"
OUT = REPO / "bench" / "out" / "heldout"
REPORT = REPO / "bench" / "out" / "heldout.md"
NEVER = ("02", "11", "131")  # the development set's subject, and CMU subjects reserved for other uses

# subject: (held-out patterns, [(name, clip, start s, frames, cameras, loose calibration, mask noise, motion)])
SUBJECTS = {
    "01": (["01_*"], [
        ("01_jumps_3cam_loose", "01_01", 1.2, 60, 3, True, True, "forward jumps, stands between them"),
        ("01_high_jump_2cam_exact", "01_01", 5.9, 50, 2, False, True, "forward jump, landing, stop"),
        ("01_crouch_to_walk_3cam_loose", "01_14", 15.3, 64, 3, True, True, "low crouch after a drop, rise, walk"),
    ]),
    "03": (["03_*"], [
        ("03_uneven_walk_3cam_loose", "03_01", 0.4, 60, 3, True, True, "walk on uneven terrain"),
        ("03_uneven_walk_2cam_loose", "03_03", 0.4, 60, 2, True, True, "walk on uneven terrain"),
        ("03_uneven_walk_3cam_exact", "03_04", 0.4, 55, 3, False, False, "walk on uneven terrain"),
    ]),
    "05": (["05_*"], [
        ("05_jete_turn_3cam_loose", "05_05", 2.8, 70, 3, True, True, "leg above hip, jete en tourant (hop, turn)"),
        ("05_small_jetes_pirouette_2cam_loose", "05_13", 4.6, 70, 2, True, True, "small jetes (hops), pirouette"),
        ("05_grand_jete_2cam_exact", "05_17", 4.0, 75, 2, False, True, "coupe dessous, grand jete en tourant"),
    ]),
    "06": (["06_*"], [
        ("06_dribble_right_turns_3cam_loose", "06_11", 1.0, 75, 3, True, True, "dribble, stop, turn on the spot"),
        ("06_dribble_stop_2cam_loose", "06_02", 3.4, 60, 2, True, True, "forward dribble to a stop"),
        ("06_low_fast_dribble_3cam_exact", "06_13", 5.6, 60, 3, False, True, "low fast dribble, change of pace"),
    ]),
    "09": (["09_*"], [
        ("09_walk_turn_back_2cam_loose", "09_12", 3.4, 70, 2, True, True, "walk forward, turn, walk backward"),
        ("09_sideways_turn_3cam_exact", "09_12", 10.2, 70, 3, False, True, "sideways, turn, walk forward"),
        ("09_walk_slow_turn_3cam_loose", "09_12", 6.6, 60, 3, True, True, "walk, slow down, turn, walk on"),
    ]),
    "10": (["10_*"], [
        ("10_kick_3cam_loose", "10_01", 3.6, 55, 3, True, True, "stand, step in, kick the ball (Daz)"),
        ("10_runup_kick_2cam_loose", "10_03", 0.0, 70, 2, True, True, "run-up, kick, stop (Daz)"),
        ("10_kick_2cam_exact", "10_01", 3.9, 45, 2, False, False, "kick the ball (Daz)"),
    ]),
    "13": (["13_*"], [
        ("13_forward_jump_3cam_loose", "13_11", 0.8, 60, 3, True, True, "crouch, forward jump, landing (Daz)"),
        ("13_jump_2cam_loose", "13_39", 0.4, 60, 2, True, True, "crouch, jump up, landing (Daz)"),
        ("13_forward_jump_3cam_exact", "13_13", 0.6, 60, 3, False, True, "forward jump (Daz)"),
    ]),
    "14": (["14_*"], [
        ("14_jump_grab_3cam_loose", "14_07", 1.5, 75, 3, True, True, "jump up to grab, reach, tiptoe (Daz)"),
        ("14_reach_tiptoe_2cam_loose", "14_08", 2.0, 60, 2, True, True, "reach for, tiptoe, turn (Daz)"),
        ("14_jump_grab_3cam_exact", "14_08", 6.0, 60, 3, False, True, "jump up to grab (Daz)"),
    ]),
    "martial": (["martial_*"], [  # not in the default run (kicks are covered by subject 10); --subjects martial
        ("martial_kicks_3cam_loose", "martial_05", 3.8, 60, 3, True, True, "karate kicks and stances (Daz)"),
        ("martial_kicks_2cam_loose", "martial_03", 0.8, 60, 2, True, True, "karate kicks, turns (Daz)"),
    ]),
}
DEFAULT_SUBJECTS = ["01", "03", "05", "06", "09", "10", "13", "14"]
STAGES = ("initial", "consistent", "final")
TARGET_RR_MM = {3: 60.0, 2: 75.0}
TARGET_FLIPS = 0.03
TARGET_WORLD_OVER_FLOOR_MM = 40.0


def clip_path(name: str) -> str:
    for sub in ("cmu_mb", "cmu_daz", "cmu_daz_martial"):
        path = REPO / "data" / "mocap" / sub / f"{name}.bvh"
        if path.is_file():
            return str(path.relative_to(REPO))
    raise SystemExit(f"no clip {name}")


def capture_spec(entry, seed: int):
    """The capture of one suite entry: its body, kit and heading drawn from ``seed``."""
    from addon.synthesis import PROPORTION_SPREAD, PROPORTIONS, CaptureSpec, PlayerSpec

    name, clip, start, frames, cameras, loose, mask_noise, _motion = entry
    rng = np.random.default_rng(1000 + seed)
    build = seed % 3  # slim / average / heavy in turn, each a little beyond the database's own
    width = float(rng.uniform(*[(0.90, 0.95), (0.97, 1.03), (1.06, 1.12)][build]))
    inflate = float(rng.uniform(*[(0.002, 0.007), (0.012, 0.018), (0.024, 0.032)][build]))
    proportions = {k: float(1.0 + rng.uniform(-PROPORTION_SPREAD, PROPORTION_SPREAD)) for k in PROPORTIONS}
    shirt = tuple(float(x) for x in rng.uniform(0.05, 0.95, 3))
    shorts = tuple(float(x) for x in rng.uniform(0.02, 0.9, 3))
    player = PlayerSpec(1, clip_path(clip), heading_deg=float(rng.uniform(0, 360)), start_time=start, shirt=shirt,
                        shorts=shorts, proportions=proportions, width=width, inflate_m=inflate)
    extra = {}
    if "cmu_daz" in player.clip:  # a Daz skeleton places its joints unlike CMU's: put it on a CMU subject's lengths
        extra["daz_donor"] = daz_donor(clip, seed)
    return CaptureSpec([player], n_frames=frames, n_cameras=cameras, seed=seed, calibration_noise=loose,
                       mask_noise=mask_noise, footage=None, body_scale=float(rng.uniform(0.95, 1.10)), extra=extra)


# Daz clips put the thorax at the neck's base (0.55 m above the pelvis against CMU's 0.34), the head 7 cm above it,
# the shoulders and hips nearer the middle; the database renders them on a CMU subject's lengths ("donors"), and
# their captures here get one too (never the one the database gave that clip, never subject 02), before the body's
# own factors: else the truth's joints follow another convention than every fit and the scores measure that.
DAZ_DONORS = {"03": "03_01", "07": "07_01", "08": "08_01"}


def daz_donor(clip: str, seed: int) -> str:
    header = SOURCE_DB / "header.json"
    used = json.loads(header.read_text()).get("donors", {}).get(clip) if header.is_file() else None
    names = [d for d in DAZ_DONORS if d != used]
    return names[seed % len(names)]


def _generate(spec, path: Path) -> None:
    """generate_capture, with a Daz clip first given its donor's segment lengths (``spec.extra["daz_donor"]``)."""
    from addon import synthesis
    from addon.core.database.bvh import load_clip, reproportioned, segment_lengths

    donor = spec.extra.get("daz_donor")
    if donor is None:
        synthesis.generate_capture(spec, path)
        return
    lengths = segment_lengths(load_clip(REPO / clip_path(DAZ_DONORS[donor]), spec.fps).rest_offsets)
    original = synthesis.subject_clip
    synthesis.subject_clip = lambda clip, body: original(reproportioned(clip, lengths), body)
    try:
        synthesis.generate_capture(spec, path)
    finally:
        synthesis.subject_clip = original


def suite(subjects, quick: bool = False) -> dict:
    """{subject: (patterns, [(entry, seed)])}; seeds are fixed by the entry's place in SUBJECTS, not by the run."""
    seeds, k = {}, 0
    for subject, (_patterns, entries) in SUBJECTS.items():
        for entry in entries:
            k += 1
            seeds[entry[0]] = k
    out = {}
    for subject in subjects:
        patterns, entries = SUBJECTS[subject]
        chosen = entries[:1] if quick else entries
        out[subject] = (patterns, [(e, seeds[e[0]]) for e in chosen])
    return out


def held_out_database(subject: str, patterns: list[str], log=print):
    """The subject's held-out copy of the default database (made once, reused while the source is unchanged)."""
    from addon.core.database.assemble import hold_out
    from addon.core.database.format import PoseDatabase

    if not (SOURCE_DB / "header.json").is_file():
        raise SystemExit(f"{SOURCE_DB} is missing: run `make database` first (about 6.5 minutes)")
    source_hash = json.loads((SOURCE_DB / "header.json").read_text()).get("config_hash", "")
    path = OUT / f"without_{subject}.stpdb"
    if (path / "header.json").is_file():
        held = json.loads((path / "header.json").read_text()).get("held_out", {})
        if held.get("from_config_hash") == source_hash and held.get("patterns") == list(patterns):
            return PoseDatabase.load(path)
        shutil.rmtree(path)
    started = time.perf_counter()
    db = hold_out(SOURCE_DB, list(patterns), path, log=log)
    log(f"held-out database for {subject}: {time.perf_counter() - started:.0f} s")
    return db


def make_capture(entry, seed: int, log=print) -> Path:
    spec = capture_spec(entry, seed)
    path = OUT / "captures" / entry[0]
    key = json.dumps(asdict(spec), sort_keys=True, default=str)
    stamp = path / ".spec.json"
    if stamp.is_file() and stamp.read_text() == key:
        return path
    started = time.perf_counter()
    _generate(spec, path)
    stamp.write_text(key)
    log(f"{entry[0]}: rendered in {time.perf_counter() - started:.0f} s")
    return path


def estimate_subject(subject: str, patterns, entries, db, log=print) -> dict:
    """Every capture of one subject estimated on its held-out database and scored per stage (bench.devset)."""
    from bench import devset

    paths = [make_capture(e, s, log) for e, s in entries]
    started = time.perf_counter()
    results = devset.run_dev(db, paths, single_frame=False, floors=True, log=log)
    seconds = time.perf_counter() - started
    held = db.header.get("held_out", {})
    out = {"subject": subject, "patterns": list(patterns), "held_out_clips": held.get("clips", []),
           "entries": db.n_entries, "seconds": seconds, "captures": {}}
    for (entry, seed), path in zip(entries, paths):
        r = results[path.name]
        row = {k: v for k, v in r.items() if k != "raw"}
        name, clip, start, frames, cameras, loose, mask_noise, motion = entry
        row.update({"clip": clip, "start_s": start, "motion": motion, "loose": loose, "mask_noise": mask_noise,
                    "seed": seed, "spec": json.loads((path / ".spec.json").read_text()),
                    "body": json.loads((path / "gt.json").read_text()).get("bodies", {}).get("1")})
        out["captures"][name] = row
    return out


def verdict(row: dict) -> dict:
    final = row["scores"]["final"]
    target = TARGET_RR_MM.get(row["cameras"], TARGET_RR_MM[3] if row["cameras"] > 3 else TARGET_RR_MM[2])
    calib = row.get("calibration_floor_mm")
    checks = {"pelvis-relative": final["rr_mpjpe_mm"] <= target,
              "flips": max(final["flip_rate_arms"], final["flip_rate_legs"]) <= TARGET_FLIPS,
              "world": calib is not None and final["mpjpe_mm"] <= calib + TARGET_WORLD_OVER_FLOOR_MM}
    return {"target_rr_mm": target, "checks": checks, "pass": all(checks.values())}


def _share(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def report(done: dict, wall: float | None) -> str:
    from addon.core import atomic

    n_caps = sum(len(d["captures"]) for d in done.values())
    lines = ["# Leave-one-subject-out benchmark (`make bench-heldout`)", "",
             "Every capture's subject is held out of the database it is estimated with: a copy of the default "
             "database (`.cache/databases/default.stpdb`, every shipped clip) made by "
             "`addon.core.database.assemble.hold_out`, without the subject's clips and without the Daz clips that "
             "were given that subject's proportions. hold_out does not re-prune, so each copy is a little harder than "
             "a fresh build without those clips (the near-duplicates of the held-out poses that other clips lost to "
             "the pruning stay lost). Bodies unlike the template (own scale 0.95-1.10, segments +-12 %, width and "
             "inflation from slimmer than the slim build to heavier than the heavy one, own kit), broadcast rigs "
             "1920x1080 with 2 or 3 cameras, loose (about 0.5 deg, 1.5 % focal, 3 px, centre re-fitted to the pitch) "
             "or exact calibration, mask noise unless marked; default settings, all three stages. A Daz clip's skeleton "
             "places its joints unlike CMU's (thorax at the neck's base, head 7 cm above it, narrow shoulders and "
             "hips), so, as the database does with its Daz clips, its capture is first put on a CMU subject's lengths "
             "(03, 07 or 08, never the donor the database gave that clip; the Bodies table), then on the body's own "
             "factors.", "",
             "| subject | held out (clips dropped) | entries left |", "|---|---|---|"]
    for subject, d in done.items():
        lines.append(f"| {subject} | {', '.join(d['patterns'])}: {', '.join(d['held_out_clips'])} | {d['entries']} |")
    lines += ["", "## Final fit against the targets", "",
              f"Targets: pelvis-relative MPJPE <= {TARGET_RR_MM[3]:.0f} mm with 3 cameras, <= {TARGET_RR_MM[2]:.0f} mm "
              f"with 2; arm and leg flip rates <= {TARGET_FLIPS:.0%}; world MPJPE <= calibration floor + "
              f"{TARGET_WORLD_OVER_FLOOR_MM:.0f} mm.", "",
              "| capture | subject | motion | cams | calibration | mask noise | frames | final pelvis-rel mm | world mm "
              "(calib floor) | flips arms / legs | coverage floor mm (DB / subject lengths) | frames below the floor "
              "| pass |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    n_pass = 0
    for subject, d in done.items():
        for name, r in d["captures"].items():
            v = verdict(r)
            n_pass += v["pass"]
            f = r["scores"]["final"]
            failed = [k for k, ok in v["checks"].items() if not ok]
            calib = r.get("calibration_floor_mm")
            lines.append(
                f"| {name} | {subject} | {r['clip']} {r['start_s']:.1f} s: {r['motion']} | {r['cameras']} | "
                f"{'loose' if r['loose'] else 'exact'} | {'yes' if r['mask_noise'] else 'no'} | {r['frames']} | "
                f"{f['rr_mpjpe_mm']:.1f} | {f['mpjpe_mm']:.1f} ({calib:.1f}) | "
                f"{f['flip_rate_arms']:.3f} / {f['flip_rate_legs']:.3f} | "
                f"{r['floor_db_lengths_mm']:.1f} / {r['floor_subject_lengths_mm']:.1f} | "
                f"{_share(r.get('below_floor_share'))} | "
                f"{'pass' if v['pass'] else 'FAIL (' + ', '.join(failed) + ')'} |")
    lines += ["", f"**{n_pass} of {n_caps} captures pass every target.**", ""]
    below = [r["below_floor_share"] for d in done.values() for r in d["captures"].values()
             if r.get("below_floor_share") is not None]
    if below:
        lines += ["Frames below the floor: the share of a capture's fitted frames whose final pelvis-relative error "
                  "is under that of the database pose nearest the truth in that frame (database lengths, best "
                  f"heading: a floor no lookup goes under). Over the captures: mean {np.mean(below):.2f}, "
                  f"{sum(b > 0.5 for b in below)} of {len(below)} captures above half (issue 22, item 5).", ""]
    finals = [r["scores"]["final"] for d in done.values() for r in d["captures"].values()]
    if finals:
        lines += [f"Mean over the captures, final: pelvis-relative {np.mean([f['rr_mpjpe_mm'] for f in finals]):.1f} mm, "
                  f"world {np.mean([f['mpjpe_mm'] for f in finals]):.1f} mm, PCK@150 "
                  f"{np.mean([f['pck150'] for f in finals]):.3f}.", ""]
    lines += ["## Per capture and stage", "",
              "Pelvis-relative and world MPJPE (mm), PCK@150 (pelvis-relative), arm / leg flip rates; the coverage "
              "floor (the database pose nearest the truth in every frame, best heading, pelvis on pelvis, with the "
              "database's lengths / the subject's), the calibration floor (the truth's own 2D joints triangulated with "
              "the given cameras: world error no estimator avoids) and eq. 4 per frame of the final fit and of the "
              "truth (truth lower: the search is at fault; higher: the energy).", "",
              "| capture | stage | pelvis-rel mm | world mm | PCK@150 | flips arms | flips legs | coverage floor mm "
              "| calib floor mm | eq. 4 fit / truth |", "|---|---|---|---|---|---|---|---|---|---|"]
    for d in done.values():
        for name, r in d["captures"].items():
            energy = r.get("energy") or {}
            for stage in STAGES:
                s = r["scores"][stage]
                e = (f"{energy['fit']:.3f} / {energy['truth']:.3f}" if energy and stage == "final" else "")
                lines.append(f"| {name if stage == 'initial' else ''} | {stage} | {s['rr_mpjpe_mm']:.1f} | "
                             f"{s['mpjpe_mm']:.1f} | {s['pck150']:.3f} | {s['flip_rate_arms']:.3f} | "
                             f"{s['flip_rate_legs']:.3f} | "
                             + (f"{r['floor_db_lengths_mm']:.1f} / {r['floor_subject_lengths_mm']:.1f} | "
                                f"{r['calibration_floor_mm']:.1f}" if stage == "initial" else " | ")
                             + f" | {e} |")
    lines += ["", "## Bodies", "", "| capture | scale | width | inflation mm | proportions | Daz donor |",
              "|---|---|---|---|---|---|"]
    for d in done.values():
        for name, r in d["captures"].items():
            p = r["spec"]["players"][0]
            props = ", ".join(f"{k} {v:.2f}" for k, v in (p.get("proportions") or {}).items())
            donor = r["spec"].get("extra", {}).get("daz_donor", "-")
            lines.append(f"| {name} | {r['spec']['body_scale']:.3f} | {p['width']:.3f} | {p['inflate_m'] * 1000:.1f} | "
                         f"{props} | {donor} |")
    secs = sum(d["seconds"] for d in done.values())
    lines += ["", f"Estimation and scoring: {secs:.0f} s for {n_caps} captures"
              + (f"; this run {wall:.0f} s wall." if wall is not None else "."), ""]
    text = "\n".join(lines)
    atomic.write_text(REPORT, text)
    atomic.write_text(REPORT.with_suffix(".json"), json.dumps(
        {"subjects": done, "verdicts": {n: verdict(r) for d in done.values() for n, r in d["captures"].items()},
         "passing": n_pass, "captures": n_caps}, indent=1, default=float))
    return text


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", default=",".join(DEFAULT_SUBJECTS))
    parser.add_argument("--quick", action="store_true", help="one capture of each of the first two subjects")
    parser.add_argument("--stage", choices=("all", "databases", "captures", "estimate"), default="all")
    parser.add_argument("--report-only", action="store_true", help="write the report from the cached results")
    parser.add_argument("--drop-databases", action="store_true",
                        help="delete each held-out database once its subject is estimated (about 400 MB each)")
    args = parser.parse_args(argv)
    subjects = [s.strip() for s in args.subjects.split(",") if s.strip()]
    if args.quick:
        subjects = subjects[:2]
    bad = [s for s in subjects if s not in SUBJECTS or s in NEVER]
    if bad:
        raise SystemExit(f"unknown or forbidden subject(s) {bad}: choose from {', '.join(SUBJECTS)}")
    log = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "results").mkdir(exist_ok=True)
    started = time.perf_counter()
    plan = suite(subjects, args.quick)
    tag = "quick" if args.quick else "full"
    if not args.report_only:
        for subject, (patterns, entries) in plan.items():
            if args.stage == "captures":
                for e, s in entries:
                    make_capture(e, s, log)
                continue
            db = held_out_database(subject, patterns, log)
            if args.stage == "databases":
                del db
                continue
            result = estimate_subject(subject, patterns, entries, db, log)
            (OUT / "results" / f"{subject}.{tag}.json").write_text(json.dumps(result, indent=1, default=float))
            del db
            if args.drop_databases:
                shutil.rmtree(OUT / f"without_{subject}.stpdb", ignore_errors=True)
        if args.stage != "all" and args.stage != "estimate":
            return 0
    done = {}
    for subject in subjects:
        path = OUT / "results" / f"{subject}.{tag}.json"
        if path.is_file():
            done[subject] = json.loads(path.read_text())
    if not done:
        print("no results yet", file=sys.stderr)
        return 1
    text = report(done, None if args.report_only else time.perf_counter() - started)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
