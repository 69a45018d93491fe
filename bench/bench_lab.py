"""The same clip and body as a broadcast capture and as a lab-like capture, estimated and scored (issue 21, item 5).

    .venv/bin/python -m bench.bench_lab                                  # bench/out/lab/report.md (60 fps, 60 frames)
    .venv/bin/python -m bench.bench_lab --lab-db-distance 2.8            # the lab variants on a database seen from 2.8 m
    .venv/bin/python -m bench.bench_lab --variants broadcast,lab,lab_pinhole,lab_nocut --out /tmp/lab_bench

Variants (all of player 1 on one clip, one body: the same seed draws the same proportions and build):
- ``broadcast``: the synthesiser's touchline rig (4 cameras 42-58 m away, 1920x1080, no distortion, grass);
- ``lab``: ``addon.synthesis.lab_spec`` (4 portrait 1088x1920 cameras 2.1-3 m away, the lab's distortion, a platform
  6 cm high, clutter, a contact shadow, a second person in the background, one camera cutting the feet);
- ``lab_pinhole``: the lab without lens distortion (what distortion alone costs);
- ``lab_nocut``: the lab without the close camera that cuts the feet (what the frame border costs).

The database holds the clip's subject out (default: CMU subjects 01-08 without subject 2, 8 azimuths; built once
with ``database_builder.build`` into the output folder, a few minutes; ``--db-distance 2.8`` renders its views from a
camera 2.8 m away, as the lab's, instead of the builder's 50 m). Every capture is estimated with
``python -m addon.cli estimate CAPTURE --out result.json --database DB --players 1`` and every stage scored with
``python -m addon.cli score`` against player 1's truth. Writes ``report.md`` and ``results.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

PY = str(REPO / ".venv" / "bin" / "python") if (REPO / ".venv" / "bin" / "python").is_file() else sys.executable
STAGES = [("initial", "space-time initial"), ("consistent", "+ consistency"), ("final", "+ optimisation")]
VARIANTS = ("broadcast", "lab", "lab_pinhole", "lab_nocut")


def build_database(path: Path, clips: str, exclude: str, azimuths: int, distance_m: float = 50.0) -> None:
    if distance_m == 50.0:  # the builder's own views: its command line
        cmd = [PY, "-m", "database_builder.build", "--clips", clips, "--exclude", exclude, "--azimuths", str(azimuths),
               "--out", str(path)]
        print("$", " ".join(cmd), file=sys.stderr)
        subprocess.run(cmd, cwd=REPO, check=True)  # does nothing when the database is up to date
        return
    # views from a camera distance_m away (the command line has no option for it): the same build, by its API
    import fnmatch
    import glob

    from addon.blender.database_build import build_database as build
    from addon.core.database.build_plan import BuildConfig
    from addon.core.progress import TextProgress

    chosen = sorted(str(Path(c).relative_to(REPO)) for c in glob.glob(str(REPO / clips))
                    if not fnmatch.fnmatch(Path(c).stem, exclude))
    build(BuildConfig(clips=chosen, azimuths=azimuths, distance_m=distance_m), path,
          progress=TextProgress(f"database ({distance_m:g} m views)"), log=lambda line: print(line, file=sys.stderr),
          jobs=os.cpu_count() or 1)


def spec_for(variant: str, args):
    from addon.synthesis import CaptureSpec, PlayerSpec, lab_spec

    clip = f"data/mocap/cmu_mb/{args.clip}.bvh"
    if variant == "broadcast":
        # heading and start as the lab's player 1, so that the views see the same motion from similar sides
        return CaptureSpec([PlayerSpec(1, clip, heading_deg=20.0, start_time=args.start)], n_frames=args.frames,
                           fps=args.fps, n_cameras=4, seed=args.seed, footage="video")
    settings = {"lab_pinhole": {"distortion": None}, "lab_nocut": {"frame_cut_camera": None}}.get(variant, {})
    return lab_spec(clip, f"data/mocap/cmu_mb/{args.second}.bvh" if args.second else None, n_frames=args.frames,
                    fps=args.fps, n_cameras=4, seed=args.seed, start_time=args.start, **settings)


def make_capture(variant: str, out: Path, args) -> Path:
    from addon.core.progress import TextProgress
    from addon.synthesis import generate_capture

    spec = spec_for(variant, args)
    path = out / "captures" / variant
    key = json.dumps(asdict(spec), sort_keys=True, default=str)
    stamp = path / ".spec.json"
    if stamp.is_file() and stamp.read_text() == key:
        return path
    generate_capture(spec, path, progress=TextProgress(f"rendering {variant}"))
    stamp.write_text(key)
    return path


def player_file(doc: dict, players: dict, path: Path) -> Path:
    out = {k: v for k, v in doc.items() if k not in ("players", "stages")}
    out["players"] = players
    path.write_text(json.dumps(out))
    return path


def score(gt: Path, result: Path) -> dict:
    proc = subprocess.run([PY, "-m", "addon.cli", "score", str(gt), str(result), "--json"], cwd=REPO,
                          capture_output=True, text=True)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if not lines:
        raise SystemExit(f"score failed: {proc.stderr[-2000:]}")
    return json.loads(lines[-1])


def run_variant(variant: str, capture: Path, db: Path, out: Path, args) -> dict:
    work = out / "runs" / variant
    work.mkdir(parents=True, exist_ok=True)
    result = work / "result.json"
    cmd = [PY, "-m", "addon.cli", "estimate", str(capture), "--out", str(result), "--database", str(db),
           "--players", "1"]
    print("$", " ".join(cmd), file=sys.stderr)
    started = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    seconds = time.perf_counter() - started
    (work / "estimate.log").write_text(proc.stdout + proc.stderr)
    if proc.returncode != 0:
        return {"error": f"estimate failed ({proc.returncode}): {proc.stderr[-1500:]}", "seconds": seconds}
    gt_doc = json.loads((capture / "gt.json").read_text())
    gt = player_file(gt_doc, {"1": gt_doc["players"]["1"]}, work / "gt_player1.json")
    doc = json.loads(result.read_text())
    scores = {}
    for stage, _label in STAGES:
        by_player = doc.get("stages", {}).get(stage)
        if by_player and "1" in by_player:
            scores[stage] = score(gt, player_file(doc, {"1": by_player["1"]}, work / f"result_{stage}.json"))
    cap = json.loads((capture / "capture.json").read_text())
    return {"scores": scores, "seconds": seconds, "frames": cap["frame_end"] - cap["frame_start"] + 1,
            "cameras": len(cap["cameras"]), "size": f"{cap['cameras'][0]['width']}x{cap['cameras'][0]['height']}",
            "distortion": [round(v, 4) for v in cap["cameras"][0]["dist"][:2]],
            "body": gt_doc.get("bodies", {}).get("1")}


def report(results: dict, args, db: Path) -> str:
    lines = ["# Broadcast vs lab-like capture (issue 21, items 5 and 6)", "",
             f"Clip {args.clip} from {args.start:g} s, {args.frames} frames at {args.fps:g} fps, player 1 (the same body "
             f"in every capture: seed {args.seed}); database `{db}` (subjects of `{args.db_clips}` without "
             f"`{args.db_exclude}`, {args.azimuths} azimuths, views from {args.db_distance:g} m unless --database). Scored with `addon.cli score` against player 1's truth.", "",
             "| capture | database | cameras | size | k1, k2 | stage | pelvis-relative MPJPE mm | world MPJPE mm | "
             "PCK@150 | flips arms | flips legs | estimate s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for variant, res in results.items():
        if "error" in res:
            lines.append(f"| {variant} | | | | | failed | {res['error'][:200]!r} | | | | | {res['seconds']:.0f} |")
            continue
        for stage, label in STAGES:
            s = res["scores"].get(stage)
            if s is None:
                continue
            lines.append(f"| {variant} | {Path(res.get('database', db)).name} | {res['cameras']} | {res['size']} | "
                         f"{res['distortion']} | {label} | "
                         f"{s['rr_mpjpe_mm']:.1f} | {s['mpjpe_mm']:.1f} | {s['pck150']:.3f} | {s['flip_rate_arms']:.3f} | "
                         f"{s['flip_rate_legs']:.3f} | {res['seconds']:.0f} |")
    base = results.get("broadcast", {}).get("scores", {}).get("final")
    if base:
        lines += ["", "Final stage minus broadcast (the target of issue 21: within 20 mm):", ""]
        for variant, res in results.items():
            s = res.get("scores", {}).get("final")
            if variant != "broadcast" and s:
                lines.append(f"- {variant}: pelvis-relative {s['rr_mpjpe_mm'] - base['rr_mpjpe_mm']:+.1f} mm, "
                             f"world {s['mpjpe_mm'] - base['mpjpe_mm']:+.1f} mm")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "lab")
    parser.add_argument("--database", type=Path, default=None,
                        help="a database without the clip's subject (default: built into OUT/lab_db.stpdb)")
    parser.add_argument("--db-clips", default="data/mocap/cmu_mb/0[1-8]_*.bvh")
    parser.add_argument("--db-exclude", default="02_*")
    parser.add_argument("--azimuths", type=int, default=8)
    parser.add_argument("--db-distance", type=float, default=50.0,
                        help="camera distance of the database's views (the builder's 50 m; 2.8 is the lab's)")
    parser.add_argument("--lab-database", type=Path, default=None,
                        help="another database for the lab variants (default: the same as the broadcast's)")
    parser.add_argument("--lab-db-distance", type=float, default=None,
                        help="build the lab variants' database with views from this distance (e.g. 2.8)")
    parser.add_argument("--clip", default="02_04", help="a clip held out of the database (default 02_04: balance)")
    parser.add_argument("--start", type=float, default=2.2, help="seconds into the clip")
    parser.add_argument("--second", default="02_10", help="the lab's background person ('' for nobody)")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--fps", type=float, default=60.0, help="the lab's 60 (the database is at 25 fps)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--variants", default="broadcast,lab,lab_pinhole")
    args = parser.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}: choose from {', '.join(VARIANTS)}")
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    db = args.database or out / ("lab_db.stpdb" if args.db_distance == 50.0 else f"lab_db_{args.db_distance:g}m.stpdb")
    if args.database is None:
        build_database(db, args.db_clips, args.db_exclude, args.azimuths, args.db_distance)
    lab_db = args.lab_database or db
    if args.lab_database is None and args.lab_db_distance is not None:
        lab_db = out / f"lab_db_{args.lab_db_distance:g}m.stpdb"
        build_database(lab_db, args.db_clips, args.db_exclude, args.azimuths, args.lab_db_distance)
    results = {}
    for variant in variants:
        capture = make_capture(variant, out, args)
        results[variant] = run_variant(variant, capture, db if variant == "broadcast" else lab_db, out, args)
        results[variant]["database"] = str(db if variant == "broadcast" else lab_db)
        print(f"{variant}: {json.dumps({k: v.get('rr_mpjpe_mm') for k, v in results[variant].get('scores', {}).items()})}",
              file=sys.stderr)
        (out / "results.json").write_text(json.dumps(results, indent=1, default=float))
        (out / "report.md").write_text(report(results, args, db))
    text = report(results, args, db)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
