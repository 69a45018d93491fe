"""The benchmark: the development set and synthetic broadcast captures with truth, every stage scored and timed.

    .venv/bin/python -m bench.run            # the full suite (make bench)
    .venv/bin/python -m bench.run --quick    # two development captures and two short own ones (make bench-quick)
    .venv/bin/python -m bench.run --suite smoke --out DIR   # one tiny capture (the CI smoke test)

First the development set: the five independent captures of ``../shared/samples`` (bodies unlike the template,
CMU's joint placement; see ``bench.devset``), beside their naive reference, the database's coverage floor, the
calibration floor and the energy of the truth. Then the project's own captures (``bench.generate``: bodies with
their own proportions and builds). Held out of the benchmark database: all of subject 2 and subject 9's runs
09_01-09_04, the motion of every capture. Writes ``bench/out/report.md``, ``bench/out/results.json`` and plots
(error per frame per stage, error per joint) beside them. Captures and the database are cached under
``bench/out/`` and rebuilt when their settings change. Without ``../shared`` the report says so and runs the rest.
"""
from __future__ import annotations

import argparse
import fnmatch
import json
import os
import resource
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

HELD_OUT = ["02_*", "09_01", "09_02", "09_03", "09_04"]
CROSSER = dict(start_xy=(-10.0, -19.0), heading_deg=160.0, shirt=(0.8, 0.15, 0.1), shorts=(0.95, 0.95, 0.95))

# name, clip, cameras, noisy, frames, extra settings
SUITES = {
    "full": [
        ("walk_3cam_clean", "02_01", 3, False, 120, {}),
        ("walk_3cam_noisy", "02_02", 3, True, 120, {}),
        ("balance_3cam_noisy", "02_04", 3, True, 120, {}),
        ("run_3cam_noisy", "09_01", 3, True, 120, {}),
        ("walk_2cam_clean", "02_02", 2, False, 120, {}),
        ("run_2cam_noisy", "09_02", 2, True, 120, {}),
        ("jog_3cam_noisy_crossing", "02_03", 3, True, 120, {"second": "09_03"}),
        ("walk_3cam_noisy_leaving_nofootage", "02_01", 3, True, 120, {"leave": 0, "footage": None}),
    ],
    "quick": [
        ("walk_3cam_noisy", "02_01", 3, True, 40, {}),
        ("run_2cam_noisy", "09_01", 2, True, 40, {}),
    ],
    "smoke": [
        ("smoke_walk_2cam", "02_01", 2, True, 12, {"footage": None}),
    ],
}

STAGE_LABELS = [("single_frame", "single-frame lookup (Germann 2010)"), ("initial", "space-time initial"),
                ("consistent", "+ consistency"), ("final", "+ optimisation")]


def clip_path(name: str) -> str:
    for sub in ("cmu_mb", "cmu_daz"):
        path = REPO / "data" / "mocap" / sub / f"{name}.bvh"
        if path.is_file():
            return str(path.relative_to(REPO))
    raise SystemExit(f"no clip {name}")


def benchmark_database(out_dir: Path, suite: str):
    """Every shipped clip but the held-out ones (the smoke suite: two walks, few views, to stay fast)."""
    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import DEFAULT_CLIPS, BuildConfig
    from addon.core.progress import TextProgress

    clips = [c for c in DEFAULT_CLIPS if not any(fnmatch.fnmatch(Path(c).stem, pat) for pat in HELD_OUT)]
    config = BuildConfig(clips=clips)
    if suite == "smoke":
        config = BuildConfig(clips=[c for c in clips if Path(c).stem in ("07_01", "08_01")], azimuths=8, elevations=(20.0,),
                             mirror=False, builds=("average",))
    return build_database(config, out_dir / "bench.stpdb", progress=TextProgress("benchmark database"),
                          log=lambda line: print(line, file=sys.stderr), jobs=os.cpu_count() or 1)


def make_capture(out_dir: Path, entry, seed: int) -> Path:
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    name, clip, cameras, noisy, frames, extra = entry
    players = [PlayerSpec(1, clip_path(clip), heading_deg=20.0 + 37.0 * seed)]
    if extra.get("second"):
        players.append(PlayerSpec(2, clip_path(extra["second"]), **CROSSER))
    spec = CaptureSpec(players, n_frames=frames, n_cameras=cameras, seed=seed, calibration_noise=noisy,
                       mask_noise=noisy, footage=extra.get("footage", "video"), leave_frame_camera=extra.get("leave"))
    path = out_dir / "captures" / name
    key = json.dumps(asdict(spec), sort_keys=True, default=str)
    stamp = path / ".spec.json"
    if stamp.is_file() and stamp.read_text() == key:
        return path
    generate_capture(spec, path)
    stamp.write_text(key)
    return path


def run_capture(path: Path, db) -> dict:
    from addon.core.capture.format import Capture
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score
    from addon.core.estimate.pipeline import estimate
    from addon.core.estimate.settings import EstimateSettings

    capture = Capture.open(path)
    gt = read_joints(path / "gt.json")
    ids = [int(p) for p in gt.players]
    started = time.perf_counter()
    single = estimate(capture, db, EstimateSettings(players=ids, stages=("initial",), window=1))
    t_single = time.perf_counter() - started
    full = estimate(capture, db, EstimateSettings(players=ids, window=5))
    n_frames = sum(len(capture.frames) for _ in ids)
    tracks = {"single_frame": {p: single[p]["initial"] for p in single}}
    for stage, key in (("initial", "initial"), ("consistent", "consistency"), ("final", "optimise")):
        tracks[stage] = {p: full[p][key] for p in full}
    scores, per_frame, per_joint = {}, {}, {}
    for stage, by_player in tracks.items():
        joints = JointsFile({p: PlayerTrack(r.frames, r.positions) for p, r in by_player.items()})
        scores[stage] = score(gt, joints)
        r = by_player[str(ids[0])]
        truth = gt.players[str(ids[0])]
        idx = np.searchsorted(truth.frames, r.frames)
        err = np.linalg.norm(r.positions - truth.positions[idx], axis=-1) * 1000
        per_frame[stage] = (r.frames.tolist(), err.mean(axis=1).tolist())
        per_joint[stage] = err.mean(axis=0).tolist()
    timing = {"single_frame": t_single, "initial": 0.0, "consistent": 0.0, "final": 0.0}
    for p in full:
        init = full[p]["initial"].timings
        timing["initial"] += init["match_s"] + init["lift_s"] + init["observe_s"]
        timing["consistent"] += full[p]["consistency"].energies.get("seconds", 0.0)
        timing["final"] += full[p]["optimise"].seconds
    return {"scores": scores, "seconds_per_player_frame": {k: v / n_frames for k, v in timing.items()},
            "per_frame": per_frame, "per_joint": per_joint, "cameras": len(capture.cameras), "players": len(ids),
            "frames": len(capture.frames)}


def plots(results: dict, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from addon.core.skeleton import FIT_JOINTS

    names = []
    fig, axes = plt.subplots(len(results), 1, figsize=(8, 2.2 * len(results)), squeeze=False)
    for ax, (cap, res) in zip(axes[:, 0], results.items()):
        for stage, label in STAGE_LABELS:
            frames, err = res["per_frame"][stage]
            ax.plot(frames, err, label=label, lw=1)
        ax.set_title(cap, fontsize=9)
        ax.set_ylabel("MPJPE mm")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "error_per_frame.png", dpi=90)
    names.append("error_per_frame.png")
    fig, ax = plt.subplots(figsize=(9, 3.5))
    width = 0.2
    x = np.arange(len(FIT_JOINTS))
    for k, (stage, label) in enumerate(STAGE_LABELS):
        mean = np.mean([res["per_joint"][stage] for res in results.values()], axis=0)
        ax.bar(x + (k - 1.5) * width, mean, width, label=label)
    ax.set_xticks(x, FIT_JOINTS, rotation=45, fontsize=7)
    ax.set_ylabel("world error mm")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "error_per_joint.png", dpi=90)
    names.append("error_per_joint.png")
    plt.close("all")
    return names


def report(results: dict, out_dir: Path, db, seconds: float, peak_mb: float, plot_names: list[str],
           dev: dict | None = None, dev_note: str = "", ablation: dict | None = None) -> str:
    from bench import devset

    lines = ["# Space-Time Pose benchmark", "",
             f"Database: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views) without the held-out clips "
             f"({', '.join(HELD_OUT)}).", "", "## Development set (`../shared/samples`, independent captures)", ""]
    if dev:
        lines += ["Pelvis-relative MPJPE (mm) of every stage beside the naive reference (a standing pose at the "
                  "silhouettes' centroid), the coverage floor (the database pose nearest the truth in every frame, with the "
                  "database's lengths and with the subject's), and for the final stage PCK@150, flip rates, world MPJPE "
                  "beside the calibration floor (the truth's own 2D joints triangulated with the given cameras) and eq. 4 "
                  "per frame of the fit and of the truth (a lower truth means the search is at fault, a higher one the "
                  "energy). Seconds per player-frame of the whole pipeline.", ""]
        lines += devset.table(dev) + [""]
    else:
        lines += [dev_note or "The development set was not run.", ""]
    if ablation:
        lines += ["### Ablation on the development set (final pelvis-relative MPJPE, mm)", "",
                  "| variant | " + " | ".join(next(iter(ablation.values())).keys()) + " | mean |",
                  "|" + "---|" * (2 + len(next(iter(ablation.values()))))]
        for name, row in ablation.items():
            lines.append(f"| {name} | " + " | ".join(f"{v:.1f}" for v in row.values()) + f" | {np.mean(list(row.values())):.1f} |")
        lines.append("")
    lines += ["## The project's own captures (bench.generate)", "",
              "Broadcast rigs behind the near touchline, 1920x1080; every player on the clip's own skeleton with its "
              "segments lengthened or shortened independently (+-12 %), 4 % larger, a build of its own (width, 5-25 mm "
              "inflation); noisy = loose calibration (about 0.5 deg, 1.5 % focal, 3 px, centre re-fitted to the pitch) and "
              "mask noise (1 px erosion/dilation, specks).", ""]
    header = "| stage | MPJPE mm | RR-MPJPE mm | PCK@150 | flips arms | flips legs | coverage | s / player-frame |"
    rule = "|---|---|---|---|---|---|---|---|"
    pooled = {stage: {k: [] for k in ("mpjpe_mm", "rr_mpjpe_mm", "pck150", "flip_rate_arms", "flip_rate_legs", "coverage")}
              for stage, _ in STAGE_LABELS}
    for cap, res in results.items():
        lines += [f"### {cap} ({res['cameras']} cameras, {res['frames']} frames, {res['players']} player(s))", "", header, rule]
        for stage, label in STAGE_LABELS:
            s = res["scores"][stage]
            spf = res["seconds_per_player_frame"][stage]
            lines.append(f"| {label} | {s['mpjpe_mm']:.1f} | {s['rr_mpjpe_mm']:.1f} | {s['pck150']:.3f} | "
                         f"{s['flip_rate_arms']:.3f} | {s['flip_rate_legs']:.3f} | {s['coverage']:.2f} | {spf:.3f} |")
            for k in pooled[stage]:
                pooled[stage][k].append(s[k])
        lines.append("")
    lines += ["### Overall (mean over the own captures)", "", header, rule]
    for stage, label in STAGE_LABELS:
        m = {k: float(np.mean(v)) for k, v in pooled[stage].items()}
        spf = np.mean([res["seconds_per_player_frame"][stage] for res in results.values()])
        lines.append(f"| {label} | {m['mpjpe_mm']:.1f} | {m['rr_mpjpe_mm']:.1f} | {m['pck150']:.3f} | "
                     f"{m['flip_rate_arms']:.3f} | {m['flip_rate_legs']:.3f} | {m['coverage']:.2f} | {spf:.3f} |")
    lines += ["", "Seconds per player-frame: the single-frame lookup alone; then each later stage on its own "
              "(initial includes reading the masks). The full pipeline is the sum of the last three.",
              f"Whole run: {seconds:.0f} s, peak memory {peak_mb:.0f} MB.", ""]
    lines += [f"![{n}]({n})" for n in plot_names] + [""]
    text = "\n".join(lines)
    from addon.core import atomic

    atomic.write_text(out_dir / "report.md", text)
    return text


def ablation_settings() -> dict:
    """The four pieces of the generalisation work, each switched off in turn (issue 13)."""
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.estimate.tuning import Weights, paper_weights

    return {
        "all on": EstimateSettings(),
        "proportions off (mean lengths, not refined)": EstimateSettings(refine_lengths=False, length_start="mean"),
        "consistency off (no per-camera flips, no candidates)": EstimateSettings(flips=False, candidates=1),
        "optimisation as printed (J+ filling, frame-to-frame terms)": EstimateSettings(
            filling_points="joints+midpoints", temporal="velocity"),
        "tuning off (Table I weights on these terms)": Weights(optimise=paper_weights().optimise).settings(),
    }


def run_ablation(db, captures) -> dict:
    from bench import devset

    out = {}
    for name, settings in ablation_settings().items():
        results = devset.run_dev(db, captures, single_frame=False, floors=False, settings=settings,
                                 log=lambda line, n=name: print(f"ablation {n}: {line}", file=sys.stderr))
        out[name] = {cap: r["scores"]["final"]["rr_mpjpe_mm"] for cap, r in results.items()}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suite", choices=list(SUITES), default="full")
    parser.add_argument("--quick", action="store_true", help="the quick suite")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out")
    parser.add_argument("--no-heldout", action="store_true",
                        help="skip the leave-one-subject-out suite that ends the full run (bench.heldout)")
    args = parser.parse_args(argv)
    suite = "quick" if args.quick else args.suite
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    db = benchmark_database(out, suite)
    from bench import devset

    dev, dev_note, ablation = None, "", None
    wanted = {"full": devset.DEV_CAPTURES, "quick": devset.QUICK_CAPTURES}.get(suite, [])
    if wanted:
        captures = devset.available(wanted)
        if captures:
            dev = devset.run_dev(db, captures, log=lambda line: print(line, file=sys.stderr))
            if suite == "full":
                ablation = run_ablation(db, captures)
        else:
            dev_note = (f"The development set is missing ({devset.SAMPLES} holds no capture): it was not run. It lives "
                        "in `../shared/samples` beside a checkout in CI; the scores below are the project's own captures only.")
            print(dev_note, file=sys.stderr)
    results = {}
    for seed, entry in enumerate(SUITES[suite]):
        path = make_capture(out, entry, seed + 1)
        print(f"{entry[0]}: fitting", file=sys.stderr)
        results[entry[0]] = run_capture(path, db)
    seconds = time.perf_counter() - started
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    names = plots(results, out)
    dev_json = {k: {kk: vv for kk, vv in v.items() if kk != "raw"} for k, v in (dev or {}).items()}
    (out / "results.json").write_text(json.dumps({"development": dev_json, "ablation": ablation, "own": results},
                                                 indent=1, default=float))
    text = report(results, out, db, seconds, peak_mb, names, dev, dev_note, ablation)
    print(text)
    if suite == "full" and not args.no_heldout:
        from bench import heldout

        del db  # its memory maps; the held-out suite loads a database per subject
        return heldout.main([])  # bench/out/heldout.md
    return 0


if __name__ == "__main__":
    sys.exit(main())
