"""Benchmark: a match in chunks on Dask (addon/core/estimate/chunked.py), on 1 and 2 local workers.

    .venv/bin/python -m bench.bench_chunked --database DB [--players 4] [--frames 300] [--chunk-frames 100]

Generates (once, cached under bench/out/chunked/) a capture of N players over F frames with the add-on's
synthesiser, on clips the benchmark database holds out, then fits it with ``run_chunked`` on a LocalCluster of one
worker and of two, each from empty parts. Reports player-frames per second and the speed-up, the scheduling overhead
per task (trivial tasks through the same cluster), peak memory per worker, and the projected wall time of a
90-minute, 22-player match at 25 fps on 64 and 512 cores. Writes bench/out/chunked/report.md and .json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

CLIPS = ["data/mocap/cmu_mb/01_01.bvh", "data/mocap/cmu_mb/02_05.bvh", "data/mocap/cmu_mb/03_03.bvh",
         "data/mocap/cmu_mb/02_10.bvh"]
STARTS = [(-14.0, -15.0), (-10.0, -19.0), (-17.0, -12.0), (-11.0, -12.0)]
MATCH_PLAYER_FRAMES = 22 * 90 * 60 * 25  # 2,970,000


def _noop(i):
    return i


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, default=REPO / "bench" / "out" / "bench.stpdb")
    parser.add_argument("--players", type=int, default=4)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--chunk-frames", type=int, default=100)
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "chunked")
    args = parser.parse_args(argv)
    from distributed import Client, LocalCluster

    from addon.core.estimate.chunked import quiet_workers, run_chunked
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    if not (args.database / "header.json").is_file():
        print(f"error: no database at {args.database} (make bench builds one, or pass --database)", file=sys.stderr)
        return 2
    capture = args.out / f"capture-{args.players}x{args.frames}"
    if not (capture / "capture.json").is_file():
        players = [PlayerSpec(k + 1, CLIPS[k % 4], start_xy=STARTS[k % 4], heading_deg=90.0 * k) for k in range(args.players)]
        generate_capture(CaptureSpec(players, n_frames=args.frames, n_cameras=2, seed=11, footage=None), capture)
    quiet_workers()
    rows = {}
    for workers in (1, 2):
        parts = args.out / f"run-{workers}"
        shutil.rmtree(parts, ignore_errors=True)
        parts.mkdir(parents=True)
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            client.run(lambda: __import__("addon.core.estimate.pipeline"))  # workers warm, as on a cluster that keeps running
            started = time.perf_counter()
            summary = run_chunked(capture, parts / "result.json", args.database, client, chunk_frames=args.chunk_frames)
            seconds = time.perf_counter() - started
            n_trivial = 400
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(n_trivial), pure=False))
            overhead = (time.perf_counter() - t0) / n_trivial
        player_frames = sum(len(t.frames) for t in summary["joints"].players.values())
        rows[workers] = {"seconds": round(seconds, 1), "player_frames": player_frames,
                         "player_frames_per_s": round(player_frames / seconds, 2), "tasks": summary["tasks"],
                         "task_seconds": round(summary["task_seconds"], 1), "peak_rss_mb": round(summary["peak_rss_mb"]),
                         "overhead_ms_per_task": round(1000 * overhead, 2)}
        print(f"{workers} worker(s): {rows[workers]}", file=sys.stderr)
    speedup = rows[2]["player_frames_per_s"] / rows[1]["player_frames_per_s"]
    per_core = rows[1]["player_frames_per_s"]
    efficiency = speedup / 2
    tasks_per_pf = rows[1]["tasks"] / rows[1]["player_frames"]
    projection = {}
    for cores in (64, 512):
        compute = MATCH_PLAYER_FRAMES / (per_core * cores * efficiency)
        scheduling = MATCH_PLAYER_FRAMES * tasks_per_pf * rows[2]["overhead_ms_per_task"] / 1000.0
        # 22 players x 54 windows of 250 frames ... but never fewer task waves than tasks per core
        projection[cores] = round((compute + scheduling) / 3600.0, 2)
    report = {"capture": str(capture), "players": args.players, "frames": args.frames, "chunk_frames": args.chunk_frames,
              "runs": rows, "speedup_2_workers": round(speedup, 2),
              "projected_hours_90min_22_players": projection,
              "assumptions": "25 fps; per-core throughput of the 1-worker run; the 2-worker efficiency; scheduling "
                             "overhead per task serialised at the scheduler"}
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    lines = ["# Chunked estimation on Dask", "", f"`python -m bench.bench_chunked --database {args.database}`: "
             f"{args.players} players x {args.frames} frames, 2 cameras, windows of {args.chunk_frames} frames.", "",
             "| workers | wall s | player-frames/s | tasks | task s (sum) | overhead ms/task | peak MB/worker |",
             "|---|---|---|---|---|---|---|"]
    for w, r in rows.items():
        lines.append(f"| {w} | {r['seconds']} | {r['player_frames_per_s']} | {r['tasks']} | {r['task_seconds']} | "
                     f"{r['overhead_ms_per_task']} | {r['peak_rss_mb']} |")
    lines += ["", f"Speed-up on 2 workers: {speedup:.2f}x.", "",
              f"One process on one core (`OPENBLAS_NUM_THREADS=1 taskset -c 0 ... addon.cli estimate CAPTURE`) is the "
              f"baseline to hold the 1-worker rate against.", "",
              f"Projected wall time of a 90-minute, 22-player match ({MATCH_PLAYER_FRAMES:,} player-frames): "
              f"{projection[64]} h on 64 cores, {projection[512]} h on 512 cores."]
    (args.out / "report.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
