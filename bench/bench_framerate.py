"""Frame rates and frame sizes: one motion at 23.976-120 fps on a 25 fps database, and the cost of a fit per player-frame.

    .venv/bin/python -m bench.bench_framerate [--database DB] [--out bench/out/framerate.md] [--rates 25,29.97,50,60]
        [--capture CAPTURE ...]    # also time (and score, where gt.json is there) these captures, e.g. a portrait lab one

The same second and a half of 02_01 (CMU subject 2, held out of the database: a database of subjects 07, 08 and
09's 09_05 is built when none is given) on the same body and cameras, rendered at each rate by the synthesiser.
Per rate: pelvis-relative and world MPJPE of the single-frame match, of eq. 1's window and of the whole estimate,
the flip rates, and seconds per player-frame of the whole estimate on one process. Captures given with --capture
are fitted with the same database and timed the same way (their frame size and camera count in the table).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

HELD_OUT_DB_CLIPS = ["data/mocap/cmu_mb/07_01.bvh", "data/mocap/cmu_mb/08_01.bvh", "data/mocap/cmu_mb/07_04.bvh",
                     "data/mocap/cmu_mb/09_05.bvh"]
CLIP = "data/mocap/cmu_mb/02_01.bvh"
SECONDS = 1.6


def _database(path: Path | None, work: Path):
    from addon.core.database.format import PoseDatabase

    if path:
        return PoseDatabase.load(path)
    from addon.blender.database_build import build_database
    from addon.core.database.build_plan import BuildConfig

    out = work / "walks.stpdb"
    if (out / "header.json").is_file():
        return PoseDatabase.load(out)
    print(f"building the benchmark database {out} (subject 2 held out)", file=sys.stderr)
    return build_database(BuildConfig(clips=HELD_OUT_DB_CLIPS, azimuths=12, elevations=(12.0, 28.0)), out,
                          log=lambda _line: None)


def _capture(fps: float, work: Path) -> Path:
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    out = work / f"walk_{fps:g}fps"
    if (out / "gt.json").is_file():
        return out
    spec = CaptureSpec([PlayerSpec(1, CLIP, heading_deg=25.0)], n_frames=int(round(SECONDS * fps)), n_cameras=3,
                       seed=5, footage=None, fps=fps)
    return generate_capture(spec, out)


def _fit(capture_path: Path, db) -> dict:
    from addon.core.capture.format import Capture
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.metrics import score
    from addon.core.estimate.pipeline import estimate
    from addon.core.estimate.settings import EstimateSettings

    capture = Capture.open(capture_path)
    ids = [p.id for p in capture.players]
    started = time.perf_counter()
    full = estimate(capture, db, EstimateSettings(players=ids, window=5))
    seconds = time.perf_counter() - started
    frames = sum(len(r["initial"].frames) for r in full.values())
    row = {"fps": capture.fps, "cameras": len(capture.cameras),
           "size": f"{capture.cameras[0].width}x{capture.cameras[0].height}",
           "s_per_player_frame": seconds / max(frames, 1), "player_frames": frames}
    gt_path = capture_path / "gt.json"
    if gt_path.is_file():
        gt = read_joints(gt_path)
        gt = JointsFile({pid: gt.players[pid] for pid in full if pid in gt.players})
        single = estimate(capture, db, EstimateSettings(players=ids, stages=("initial",), window=1))
        for name, res, stage in (("single", single, "initial"), ("window", full, "initial"), ("final", full, "optimise")):
            s = score(gt, JointsFile({pid: PlayerTrack(r[stage].frames, r[stage].positions) for pid, r in res.items()}))
            row[name] = {"rr": s["rr_mpjpe_mm"], "world": s["mpjpe_mm"], "flip_arms": s["flip_rate_arms"],
                         "flip_legs": s["flip_rate_legs"]}
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, help="a 25 fps database without subject 2 (default: built here)")
    parser.add_argument("--rates", default="23.976,25,29.97,50,59.94,60,120")
    parser.add_argument("--capture", type=Path, nargs="*", default=[], help="more captures to time (and score)")
    parser.add_argument("--work", type=Path, default=ROOT / "bench" / "out" / "framerate")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "framerate.md")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    db = _database(args.database, args.work)
    rows = []
    for fps in [float(r) for r in args.rates.split(",")]:
        row = _fit(_capture(fps, args.work), db)
        row["name"] = f"02_01 at {fps:g} fps"
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    for path in args.capture:
        row = _fit(path, db)
        row["name"] = path.name
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)

    def cell(row, key):
        r = row.get(key)
        return f"{r['rr']:.1f} / {r['world']:.1f}" if r else "-"

    lines = [f"# Frame rates and frame sizes (database {db.header.get('fps', 25.0):g} fps, {db.n_entries} entries)", "",
             "RR / world MPJPE in mm; flips of the final fit; seconds per player-frame of the whole estimate, one process.",
             "", "| capture | cameras | frame | single frame | eq. 1 window | final | flips arms / legs | s per player-frame |",
             "|---|---|---|---|---|---|---|---|"]
    for row in rows:
        final = row.get("final")
        flips = f"{final['flip_arms']:.2f} / {final['flip_legs']:.2f}" if final else "-"
        lines.append(f"| {row['name']} | {row['cameras']} | {row['size']} | {cell(row, 'single')} | "
                     f"{cell(row, 'window')} | {cell(row, 'final')} | {flips} | {row['s_per_player_frame']:.3f} |")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
