"""Benchmark: eq. 1 matching at scale, the index (PCA, clusters, exact re-ranking) against the exhaustive scan.

    .venv/bin/python bench/bench_matching.py [--database bench/out/bench.stpdb] [--sizes 50000,200000,1000000]
        [--frames 24] [--window 5]

Databases of the given sizes are cut from a real one (its first segments, so that clips keep their temporal
neighbours) and indexed; the queries are the development set's silhouettes (``../shared/samples``), or, where it
is missing, the database's own silhouettes with cells flipped at random. Per size: recall of the exhaustive top-2
in the index's top-2, and milliseconds per camera-frame of both, on one thread (set OPENBLAS_NUM_THREADS=1; the
script does before numpy loads).
"""
import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from addon.core.database.format import PoseDatabase, save_database  # noqa: E402
from addon.core.database.index import INDEX_ARRAYS, build_index  # noqa: E402
from addon.core.estimate.matching import Matcher, Query  # noqa: E402
from addon.core.database.silhouette import unpack  # noqa: E402

PER_POSE = ("pose_root_position", "pose_root_rotation", "pose_swing", "pose_lengths", "fit_positions", "clip_of_pose",
            "frame_of_pose", "source_frame_of_pose")
PER_SEGMENT = ("segment_source", "segment_mirrored", "segment_first_frame", "segment_build")


def cut(db: PoseDatabase, entries: int, path: Path) -> PoseDatabase:
    """The database's first whole segments holding about ``entries`` entries, indexed."""
    V = db.n_views
    sizes = np.asarray(db.clip_n_poses)
    segments = int(np.searchsorted(np.cumsum(sizes) * V, entries)) + 1
    segments = min(segments, len(sizes))
    poses = int(sizes[:segments].sum())
    arrays = {}
    for name, arr in db.arrays.items():
        if name in INDEX_ARRAYS:
            continue
        if name in ("bits", "joints2d"):
            arrays[name] = np.asarray(arr[:poses * V])
        elif name in PER_POSE:
            arrays[name] = np.asarray(arr[:poses])
        elif name in PER_SEGMENT or name in ("clip_first_pose", "clip_n_poses"):
            arrays[name] = np.asarray(arr[:segments])
        else:
            arrays[name] = np.asarray(arr)
    arrays.update(build_index(arrays["bits"]))
    header = {k: v for k, v in db.header.items() if k not in ("arrays", "counts", "format", "version", "grid")}
    return save_database(path, header, arrays)


def queries(db: PoseDatabase, frames: int) -> list[Query]:
    try:
        from bench.devset import available
        from addon.core.capture.format import Capture
        from addon.core.estimate.initial import observe

        out = []
        for path in available():
            cap = Capture.open(path)
            obs = observe(cap, [1], range(cap.frame_start, min(cap.frame_end, cap.frame_start + frames - 1) + 1))
            out += [obs[1, c.name].query for c in cap.cameras]
        if out:
            return out
    except Exception as exc:  # noqa: BLE001 - a benchmark falls back, and says so
        print(f"development set not usable ({exc}); querying the database's own silhouettes", file=sys.stderr)
    rng = np.random.default_rng(0)
    picks = rng.choice(db.n_entries, size=frames, replace=False)
    grids = unpack(np.asarray(db.bits)[np.sort(picks)]) ^ (rng.random((frames, 40, 32)) < 0.03)
    return [Query(grids, np.ones_like(grids), np.ones(frames, bool))]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, default=REPO / "bench" / "out" / "bench.stpdb")
    parser.add_argument("--sizes", default="50000,200000,1000000")
    parser.add_argument("--frames", type=int, default=24, help="query frames per camera")
    parser.add_argument("--window", type=int, default=5)
    args = parser.parse_args()
    source = PoseDatabase.load(args.database, verify=False)
    qs = queries(source, args.frames)
    n_frames = sum(int(q.present.sum()) for q in qs)
    print(f"{len(qs)} query sequences, {n_frames} camera-frames, window {args.window}; source {source.n_entries} entries")
    print("| entries | recall of the exhaustive top-2 | index ms / camera-frame | exhaustive ms / camera-frame |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(s) for s in args.sizes.split(",")]:
            db = cut(source, n, Path(tmp) / f"db{n}.stpdb")
            matcher = Matcher(db)
            t0 = time.perf_counter()
            indexed = [matcher.candidates(q, args.window, count=8) for q in qs]
            t_index = time.perf_counter() - t0
            matcher.exhaustive = True
            t0 = time.perf_counter()
            exact = [matcher.candidates(q, args.window, count=8) for q in qs]
            t_exact = time.perf_counter() - t0
            hits = []
            for q, (a, _ac), (e, _ec) in zip(qs, indexed, exact):
                for t in np.flatnonzero(q.present):
                    hits += list(np.isin(e[t, :2], a[t, :2]))
            print(f"| {db.n_entries} | {np.mean(hits):.4f} | {t_index / n_frames * 1000:.2f} | {t_exact / n_frames * 1000:.2f} |",
                  flush=True)
            del matcher, db


if __name__ == "__main__":
    main()
