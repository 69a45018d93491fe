"""Seconds per player-frame of the whole estimate on one core, by stage, with a profile (issue 23 item 4).

    .venv/bin/python -m bench.bench_speed                       # the synthetic broadcast capture (make bench-speed)
    .venv/bin/python -m bench.bench_speed --database DB --repeat 3 --save-joints before.npz
    .venv/bin/python -m bench.bench_speed --compare before.npz  # max |difference| of every stage's joints
    .venv/bin/python -m bench.bench_speed --capture tests/data/s02_walk_3cam --database .cache/databases/default.stpdb

The capture: one player (CMU 02_04, jump and balance, the whole clip; held out of the database) before a
broadcast rig of 2 cameras, 1920x1080, 100 frames at 25 fps, with bench.run's noise (loose calibration, mask noise), rendered once by the
synthesiser (bench.run.make_capture) under ``bench/out/speed/``. It is fitted with the default settings
(EstimateSettings()) on one core: every BLAS and OpenMP pool and OpenCV get one thread before numpy loads.

The database: ``--database`` when given; else the benchmark database ``bench/out/bench.stpdb`` when a ``make
bench`` left one; else a held-out copy of the default database (``assemble.hold_out``: the clips that
bench.run.HELD_OUT names and the Daz clips on those subjects' proportions dropped, the index rebuilt; seconds, no
rendering), made once under ``bench/out/speed/``: the size class of a user's default database (about 1.1M of its
1.28M entries, with the index), which is what the matching costs depend on. ``--build`` renders bench.run's benchmark database instead (Blender, 10+ minutes).

Per run: the wall time of ``estimate`` and of its stages, as the pipeline calls them: the set-up (matcher,
pose prior, template), the initial stage's silhouettes (masks read and fitted to the grid), matching (eq. 1 through
the index, hypotheses, perspective) and lifting, the consistency stage, the optimisation (its views: masks read
again, distance transforms; then the iterations). The median of ``--repeat`` runs in one process, then one more
under cProfile for the hottest functions. Accuracy: pelvis-relative and world MPJPE of every stage against gt.json,
so that a speed-up that costs accuracy shows. Writes ``bench/out/speed.md``.
"""
from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS",
             "VECLIB_MAXIMUM_THREADS", "BLIS_NUM_THREADS"):
    os.environ[_var] = "1"  # one core, before numpy (or anything that imports it) loads

import argparse  # noqa: E402
import cProfile  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import pstats  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

import numpy as np  # noqa: E402

# name, clip, cameras, noisy, frames, extra (bench.run's entries)
CAPTURE = ("speed_balance_2cam_noisy", "02_04", 2, True, 100, {})
SEED = 6
STAGES = [("setup", "set-up: matcher, pose prior, template"),
          ("silhouettes", "initial: silhouettes (masks to the grid)"),
          ("matching", "initial: matching (eq. 1, hypotheses)"),
          ("lifting", "initial: lifting (triangulation, candidates)"),
          ("consistency", "consistency"),
          ("views", "optimisation: views (masks, distance transforms)"),
          ("iterations", "optimisation: iterations"),
          ("other", "the rest (checks, bookkeeping)")]


def one_thread() -> None:
    import cv2

    cv2.setNumThreads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)
    except ImportError:
        pass


# -- the database ------------------------------------------------------------------------------------------------ #
def held_out_copy(source: Path, out: Path, held_out: list[str]):
    """The database at ``source`` without the clips matching ``held_out`` (``assemble.hold_out``: no rendering, the
    index rebuilt), made once and reused while the source is unchanged."""
    from addon.core.database.assemble import hold_out
    from addon.core.database.format import PoseDatabase

    if (out / "header.json").is_file():
        db = PoseDatabase.load(out, verify=False)
        made = db.header.get("held_out", {})
        source_hash = PoseDatabase.load(source, verify=False).header.get("config_hash", "")
        if made.get("patterns") == list(held_out) and made.get("from_config_hash") == source_hash:
            return db
    print(f"making {out}: {source} without {', '.join(held_out)}", file=sys.stderr)
    return hold_out(source, list(held_out), out, log=lambda line: print(line, file=sys.stderr))


def database(args):
    from addon.core.database.format import DEFAULT_DATABASE, PoseDatabase
    from bench.run import HELD_OUT, benchmark_database

    if args.database:
        return PoseDatabase.load(args.database), f"`{args.database}` (given)"
    bench_db = REPO / "bench" / "out" / "bench.stpdb"
    if args.build:
        return benchmark_database(REPO / "bench" / "out", "full"), "bench.run's benchmark database (built)"
    if (bench_db / "header.json").is_file():
        return PoseDatabase.load(bench_db, verify=False), "bench.run's benchmark database `bench/out/bench.stpdb`"
    if not (DEFAULT_DATABASE / "header.json").is_file():
        raise SystemExit(f"no database: pass --database, or --build, or `make database` ({DEFAULT_DATABASE})")
    db = held_out_copy(DEFAULT_DATABASE, args.work / "heldout.stpdb", HELD_OUT)
    return db, (f"the default database without the clips of bench.run.HELD_OUT ({', '.join(HELD_OUT)}) and the Daz "
                f"clips on those subjects' proportions, index rebuilt (assemble.hold_out; "
                f"`{db.path.relative_to(REPO) if db.path.is_relative_to(REPO) else db.path}`)")


# -- one timed run ----------------------------------------------------------------------------------------------- #
class StageClock:
    """Wraps the pipeline's stage functions for one ``estimate`` and adds up their wall time."""

    def __init__(self):
        self.seconds = {name: 0.0 for name, _ in STAGES}
        self.first_initial = None

    def __enter__(self):
        from addon.core.estimate import optimise, pipeline

        self._saved = [(pipeline, n, getattr(pipeline, n)) for n in ("observe", "run_initial", "run_consistency",
                                                                    "run_optimise")]
        self._saved.append((optimise, "prepare_views", optimise.prepare_views))
        originals = {n: f for _m, n, f in self._saved}

        def timed(name, key):
            def wrapper(*a, **k):
                started = time.perf_counter()
                if name == "run_initial" and self.first_initial is None:
                    self.first_initial = started
                try:
                    return originals[name](*a, **k)
                finally:
                    self.seconds[key] += time.perf_counter() - started
            return wrapper

        pipeline.observe = timed("observe", "silhouettes")
        pipeline.run_initial = timed("run_initial", "_initial")
        pipeline.run_consistency = timed("run_consistency", "consistency")
        pipeline.run_optimise = timed("run_optimise", "_optimise")
        optimise.prepare_views = timed("prepare_views", "views")
        self.seconds.update(_initial=0.0, _optimise=0.0)
        return self

    def __exit__(self, *exc):
        for module, name, f in self._saved:
            setattr(module, name, f)


def run_once(capture_path: Path, db, settings, profile: cProfile.Profile | None = None):
    from addon.core.capture.format import Capture
    from addon.core.estimate.pipeline import estimate

    capture = Capture.open(capture_path)
    with StageClock() as clock:
        started = time.perf_counter()
        if profile:
            profile.enable()
        fitted = estimate(capture, db, settings)
        if profile:
            profile.disable()
        total = time.perf_counter() - started
    s = clock.seconds
    timings = [r["initial"].timings for r in fitted.values()]
    s["matching"] = sum(t["match_s"] for t in timings)
    s["lifting"] = sum(t["lift_s"] for t in timings)
    s["iterations"] = s["_optimise"] - s["views"]
    s["setup"] = (clock.first_initial or started) - started - s["silhouettes"]
    s["other"] = total - sum(s[name] for name, _ in STAGES if name != "other")
    player_frames = sum(len(capture.frames) for _ in fitted)
    per = {name: s[name] / max(player_frames, 1) for name, _ in STAGES}
    per["total"] = total / max(player_frames, 1)
    return fitted, per, player_frames, capture


def accuracy(capture_path: Path, fitted: dict) -> dict | None:
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score

    if not (capture_path / "gt.json").is_file():
        return None
    gt = read_joints(capture_path / "gt.json")
    gt = JointsFile({pid: gt.players[pid] for pid in fitted if pid in gt.players})
    out = {}
    for stage in ("initial", "consistency", "optimise"):
        s = score(gt, JointsFile({pid: PlayerTrack(r[stage].frames, r[stage].positions) for pid, r in fitted.items()}))
        out[stage] = {"rr": s["rr_mpjpe_mm"], "world": s["mpjpe_mm"], "flips_arms": s["flip_rate_arms"],
                      "flips_legs": s["flip_rate_legs"]}
    return out


def joints_of(fitted: dict) -> dict:
    return {f"{pid}/{stage}/{part}": np.asarray(getattr(r[stage], part)) for pid, r in fitted.items()
            for stage in ("initial", "consistency", "optimise") for part in ("frames", "positions")}


def compare(a: dict, b: dict) -> list[str]:
    lines = []
    for key in sorted(k for k in a if k.endswith("/positions")):
        frames = key.replace("/positions", "/frames")
        if key not in b or not np.array_equal(a[frames], b[frames]):
            lines.append(f"{key}: not comparable (other frames)")
            continue
        diff = np.abs(a[key] - b[key])
        lines.append(f"{key}: max |difference| {diff.max(initial=0.0) * 1000:.6f} mm, mean {diff.mean() * 1000:.6f} mm")
    return lines


def profile_lines(profile: cProfile.Profile, top: int) -> list[str]:
    text = io.StringIO()
    stats = pstats.Stats(profile, stream=text)
    stats.sort_stats("tottime").print_stats(top)
    out = []
    for line in text.getvalue().splitlines():
        line = line.replace(str(REPO) + "/", "").replace(str(Path(sys.prefix)) + "/lib/python3.11/site-packages/", "")
        if line.strip() and not line.lstrip().startswith(("Ordered by", "List reduced")):
            out.append(line.rstrip())
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, help="the database to match against (default: see above)")
    parser.add_argument("--build", action="store_true", help="build bench.run's benchmark database (Blender)")
    parser.add_argument("--capture", type=Path, help="time this capture instead of the synthetic one")
    parser.add_argument("--frames", type=int, default=CAPTURE[4], help="frames of the synthetic capture")
    parser.add_argument("--repeat", type=int, default=3, help="timed runs (their median is reported)")
    parser.add_argument("--no-profile", action="store_true", help="skip the profiled run")
    parser.add_argument("--prepare", action="store_true", help="only make the capture and the database")
    parser.add_argument("--top", type=int, default=30, help="functions in the profile")
    parser.add_argument("--save-joints", type=Path, help="write every stage's joints here (.npz)")
    parser.add_argument("--compare", type=Path, help="a --save-joints file to compare the joints with")
    parser.add_argument("--baseline", type=Path, help="the speed.json of an earlier run, shown beside this one")
    parser.add_argument("--work", type=Path, default=REPO / "bench" / "out" / "speed")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "speed.md")
    args = parser.parse_args(argv)
    one_thread()
    args.work.mkdir(parents=True, exist_ok=True)
    from addon.core.estimate.settings import EstimateSettings
    from bench.run import make_capture

    db, db_note = database(args)
    if args.capture:
        capture_path = args.capture.resolve()
    else:
        entry = CAPTURE[:4] + (args.frames,) + CAPTURE[5:]
        capture_path = make_capture(args.work, entry, SEED)
    if args.prepare:
        print(f"{capture_path}; database {db.path}: {db.n_entries} entries", file=sys.stderr)
        return 0
    settings = EstimateSettings()
    load = [os.getloadavg()[0]]
    runs = []
    fitted = None
    for k in range(max(1, args.repeat)):
        fitted, per, player_frames, capture = run_once(capture_path, db, settings)
        load.append(os.getloadavg()[0])
        runs.append(per)
        print(f"run {k + 1}: {per['total']:.4f} s per player-frame ({player_frames} player-frames)", file=sys.stderr)
    median = {key: float(np.median([r[key] for r in runs])) for key in runs[0]}
    scores = accuracy(capture_path, fitted)
    joints = joints_of(fitted)
    if args.save_joints:
        np.savez(args.save_joints, **joints)
    compared = compare(joints, dict(np.load(args.compare))) if args.compare else []
    top = []
    if not args.no_profile:
        profile = cProfile.Profile()
        run_once(capture_path, db, settings, profile)
        top = profile_lines(profile, args.top)

    cams = capture.cameras
    lines = ["# Speed of the estimate (issue 23, item 4)", "",
             f"`{' '.join(['bench/bench_speed.py'] + (argv if argv is not None else sys.argv[1:]))}`", "",
             f"Capture: `{capture_path.relative_to(REPO) if capture_path.resolve().is_relative_to(REPO) else capture_path}`, "
             f"{len(cams)} cameras {cams[0].width}x{cams[0].height}, {len(capture.frames)} frames at {capture.fps:g} fps, "
             f"{player_frames} player-frames. Database: {db_note}, {db.n_entries} entries ({db.n_poses} poses x "
             f"{db.n_views} views){', with its index' if 'index_coords' in db.arrays else ', no index (scanned)'}. "
             f"Default settings, one thread (BLAS, OpenMP, OpenCV); median of {len(runs)} runs in one process "
             f"(each with a fresh matcher); 1-minute load average {min(load):.2f}-{max(load):.2f}.", "",
             ]
    base = json.loads(args.baseline.read_text()) if args.baseline else None
    if base:
        lines += [f"Beside the run of `{args.baseline}` ({base.get('note', 'before')}; its runs: "
                  + ", ".join(f"{r['total']:.4f}" for r in base["runs"]) + ").", "",
                  "| stage | before, s per player-frame | s per player-frame | share |", "|---|---|---|---|"]
        for name, label in STAGES:
            lines.append(f"| {label} | {base['median'][name]:.4f} | {median[name]:.4f} | "
                         f"{100 * median[name] / median['total']:.0f} % |")
        lines.append(f"| **total** | **{base['median']['total']:.4f}** | **{median['total']:.4f}** | |")
    else:
        lines += ["| stage | s per player-frame | share |", "|---|---|---|"]
        for name, label in STAGES:
            lines.append(f"| {label} | {median[name]:.4f} | {100 * median[name] / median['total']:.0f} % |")
        lines.append(f"| **total** | **{median['total']:.4f}** | |")
    lines += ["", "Runs (total s per player-frame): " + ", ".join(f"{r['total']:.4f}" for r in runs), ""]
    if scores:
        before = (base or {}).get("scores") or {}
        lines += ["| stage | pelvis-relative MPJPE mm | world MPJPE mm | flips arms / legs |"
                  + (" before: pelvis-relative / world mm |" if before else ""), "|---|---|---|---|" + ("---|" if before else "")]
        for stage, s in scores.items():
            b = before.get(stage)
            lines.append(f"| {stage} | {s['rr']:.2f} | {s['world']:.2f} | {s['flips_arms']:.3f} / {s['flips_legs']:.3f} |"
                         + (f" {b['rr']:.2f} / {b['world']:.2f} |" if b else (" - |" if before else "")))
        lines.append("")
    if compared:
        lines += [f"Joints against `{args.compare}`:", ""] + [f"- {c}" for c in compared] + [""]
    if top:
        lines += [f"Profile of one more run (cProfile, {args.top} functions by own time; its overhead inflates the "
                  "many small calls):", "", "```"] + top + ["```", ""]
    text = "\n".join(lines)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(text)
    print(text)
    (args.work / "speed.json").write_text(json.dumps({"runs": runs, "median": median, "scores": scores,
                                                      "player_frames": player_frames, "entries": db.n_entries,
                                                      "capture": str(capture_path)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
