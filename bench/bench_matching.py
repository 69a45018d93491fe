"""Benchmark: eq. 1 matching time per camera-frame against databases of 20k, 200k and 1M entries.

    .venv/bin/python bench/bench_matching.py [--sizes 20000,200000,1000000] [--frames 150] [--window 5]

Databases are synthetic (random silhouettes laid out as clips of 100 frames x 24 views): the cost depends only on
the entry count. A query sequence of T frames is matched in one call, as the estimator does.
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from addon.core.database import PoseDatabase, save_database  # noqa: E402
from addon.core.matching import Matcher, Query  # noqa: E402
from addon.core.silhouette import GRID_H, GRID_W  # noqa: E402


def synthetic_db(path: Path, n_entries: int, views: int = 24, clip_len: int = 100, seed: int = 0) -> PoseDatabase:
    rng = np.random.default_rng(seed)
    poses = n_entries // views
    clips = int(np.ceil(poses / clip_len))
    sizes = [clip_len] * (poses // clip_len) + ([poses % clip_len] if poses % clip_len else [])
    arrays = {
        "bits": rng.integers(0, 256, (poses * views, 160), dtype=np.uint8),
        "joints2d": np.zeros((poses * views, 15, 2), np.float32),
        "pose_root_position": np.zeros((poses, 3)), "pose_root_rotation": np.zeros((poses, 3)),
        "pose_swing": np.zeros((poses, 15, 2)), "pose_lengths": np.zeros((poses, 15)), "fit_positions": np.zeros((poses, 15, 3)),
        "clip_of_pose": np.repeat(np.arange(len(sizes)), sizes), "frame_of_pose": np.concatenate([np.arange(s) for s in sizes]),
        "clip_first_pose": np.cumsum([0] + sizes[:-1]), "clip_n_poses": np.array(sizes),
        "view_azimuth": np.arange(views) * 360.0 / views, "view_elevation": np.full(views, 20.0),
    }
    assert clips == len(sizes)
    return save_database(path, {"synthetic": True}, arrays)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", default="20000,200000,1000000")
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--window", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(1)
    T = args.frames
    query = Query(rng.random((T, GRID_H, GRID_W)) < 0.3, rng.random((T, GRID_H, GRID_W)) < 0.95, np.ones(T, bool))
    with tempfile.TemporaryDirectory() as tmp:
        for n in [int(s) for s in args.sizes.split(",")]:
            db = synthetic_db(Path(tmp) / f"db{n}.stpdb", n)
            matcher = Matcher(db)
            matcher.candidates(query, args.window)  # first call unpacks the database (cached when it fits in 1 GB)
            t0 = time.perf_counter()
            matcher.candidates(query, args.window)
            dt = time.perf_counter() - t0
            print(f"{db.n_entries:>8} entries: {dt:.3f} s for {T} frames -> {dt / T * 1000:.2f} ms per camera-frame "
                  f"(window {args.window}, 64 candidates)")
            del matcher, db


if __name__ == "__main__":
    main()
