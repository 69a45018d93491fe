"""Benchmark: silhouettes per second through Blender (skinning by the depsgraph, gpu offscreen drawing, grid fit).

    .venv/bin/python database_builder/bench_render.py [--clip data/mocap/cmu_mb/02_01.bvh] [--views 24]
"""
import argparse
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy


def main():
    from addon.blender.database_build import render_clip, start_engine
    from addon.core.database.build_plan import BuildConfig

    parser = argparse.ArgumentParser()
    parser.add_argument("--clip", default=str(REPO / "data" / "mocap" / "cmu_mb" / "02_01.bvh"))
    parser.add_argument("--azimuths", type=int, default=12)
    args = parser.parse_args()
    config = BuildConfig(clips=[args.clip], azimuths=args.azimuths)
    t0 = time.perf_counter()
    engine = start_engine(config)
    t1 = time.perf_counter()
    frames = [0]
    data = render_clip(engine, config, Path(args.clip), lambda n: frames.__setitem__(0, frames[0] + n))
    t2 = time.perf_counter()
    n = len(data["bits"])
    print(f"start-up (template, armature, gpu warm-up): {t1 - t0:.2f} s")
    print(f"{frames[0]} frames x {len(config.views())} views = {n} silhouettes in {t2 - t1:.2f} s: "
          f"{n / (t2 - t1):.0f} silhouettes/s, {(t2 - t1) / frames[0] * 1000:.1f} ms per frame")
    engine.close()


if __name__ == "__main__":
    main()
