"""Why the chunked final stage lands away from one process's: eq. 4's energy of each optimisation window's fit
against one process's poses on the same frames (issue 23, item 5).

    flock /tmp/cpu.lock .venv/bin/python -m bench.bench_chunked_energy [--run bench/out/chunked/run-1]
        [--single bench/out/chunked/single/result.json] [--capture bench/out/chunked/capture-4x300]
        [--database bench/out/speed/heldout.stpdb]

Reads what bench.bench_chunked left (a chunked run's parts and the one-process result). For every window
(player x frames, its overlap included) it evaluates :func:`addon.core.estimate.optimise.sequence_energy` (eq. 4 per
frame, the default settings) of (a) the window's own fit (its fixed lengths, girth and camera shifts), (b) one
process's final poses on the window's frames with one process's lengths, girth and shifts, and (c) the same poses
with the window's lengths and girth. A window lower than one process on its own frames fitted at least as well: the
distance between the two is then one process's optimisation stopping short (15 iterations over the whole sequence,
the energy still falling), not the windows' seams or their fixed lengths.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    out = REPO / "bench" / "out" / "chunked"
    parser.add_argument("--run", type=Path, default=out / "run-1")
    parser.add_argument("--single", type=Path, default=out / "single" / "result.json")
    parser.add_argument("--capture", type=Path, default=out / "capture-4x300")
    parser.add_argument("--database", type=Path, default=REPO / "bench" / "out" / "speed" / "heldout.stpdb")
    args = parser.parse_args(argv)
    _rows, lines = compare(args.run, args.single, args.capture, args.database)
    print("\n".join(lines))
    return 0


def compare(run: Path, single_path: Path, capture_path: Path, database: Path) -> tuple[list, list]:
    """(a row per window, the report's lines)."""
    import numpy as np

    from addon.core.capture.format import Capture
    from addon.core.database.format import PoseDatabase
    from addon.core.estimate import chunked
    from addon.core.estimate.optimise import prepare_views, sequence_energy
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.results.joints import read_joints

    single = read_joints(single_path)
    parts = Path(str(Path(run) / "result.json") + ".parts")
    capture = Capture.open(capture_path, check=False)
    db = PoseDatabase.load(database, verify=False)
    swings = np.asarray(db.pose_swing)[:, 1:]
    settings = EstimateSettings().optimise_settings()
    rows = []
    for pid, track in single.players.items():
        final = track.extra["final"]
        shifts, lengths, width = np.asarray(final["shifts"]), np.asarray(final["bone_lengths"]), final["body_width"]
        inits = [str(p) for p in sorted(parts.glob(f"initial-p{pid}-*.npz"))]
        init, arrays = chunked.merged_initial(inits, int(pid), views=True)
        observations = chunked.unpack_views(arrays, int(pid), capture.cameras)
        for path in sorted(parts.glob(f"optimise-p{pid}-*.npz")):
            a, meta = chunked.load_part(path)
            frames = a["frames"]
            views = prepare_views(capture, int(pid), frames, init.entries[np.isin(init.frames, frames)] >= 0,
                                  settings.cell_stride, observations)
            k = np.isin(track.frames, frames)
            own = sequence_energy(frames, a["positions"], a["shifts"], views, swings, settings, a["lengths"],
                                  capture.fps, float(a["body_width"]))[0]
            one = sequence_energy(frames, track.positions[k], shifts[k], views, swings, settings, lengths,
                                  capture.fps, width)[0]
            one_fixed = sequence_energy(frames, track.positions[k], shifts[k], views, swings, settings, a["lengths"],
                                        capture.fps, float(a["body_width"]))[0]
            d = float(np.linalg.norm(track.positions[k] - a["positions"], axis=-1).mean() * 1e3)
            rows.append({"player": pid, "window": meta["window"]["start"], "window_energy": round(own, 5),
                         "one_process_energy": round(one, 5), "one_process_with_window_lengths": round(one_fixed, 5),
                         "distance_mm": round(d, 1)})
            print(json.dumps(rows[-1]), file=sys.stderr)
    lower = sum(r["window_energy"] < r["one_process_energy"] for r in rows)
    lines = ["| player | window from | eq. 4 per frame, window's fit | one process's poses | one process's poses, "
             "window's lengths and girth | mm apart |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['player']} | {r['window']} | {r['window_energy']} | {r['one_process_energy']} | "
              f"{r['one_process_with_window_lengths']} | {r['distance_mm']} |" for r in rows]
    mean = {k: np.mean([r[k] for r in rows]) for k in ("window_energy", "one_process_energy",
                                                         "one_process_with_window_lengths")}
    lines += ["", f"The window's fit is lower than one process's on {lower} of {len(rows)} windows; mean per frame "
              f"{mean['window_energy']:.5f} against {mean['one_process_energy']:.5f} (with the window's lengths and "
              f"girth {mean['one_process_with_window_lengths']:.5f})."]
    return rows, lines


if __name__ == "__main__":
    sys.exit(main())
