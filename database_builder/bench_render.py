"""Benchmark: where a database build's time goes, phase by phase, on this machine (`make bench-database`).

    .venv/bin/python database_builder/bench_render.py [--clip data/mocap/cmu_mb/05_03.bvh] [--frames 60]

Per rendered frame (one pose from every view, and its mirror's entries): posing the bones, skinning (Blender's
depsgraph), reading the deformed mesh, the views' cameras, drawing (Mesa's software OpenGL), read-back, and the
grid fit and bit packing. Then the planning (loading and binding every shipped clip, pruning near-duplicates), and
a projection of the whole default build on this machine's cores. The assembly and writing of a finished build
are in its log line (``database_builder.build``).
"""
import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy


def main():
    import numpy as np

    from addon.blender import engine as blender_engine
    from addon.blender.database_build import Engines
    from addon.core.database.build_plan import (BUILDS, DEFAULT_CLIPS, BuildConfig, ViewRig, load_motion, plan_build,
                                                resolve_clip)
    from addon.core.database.chunks import pose_entries

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clip", default="data/mocap/cmu_mb/05_03.bvh")
    parser.add_argument("--frames", type=int, default=60, help="frames rendered and timed")
    parser.add_argument("--no-plan", action="store_true", help="skip timing the default build's plan")
    args = parser.parse_args()
    config = BuildConfig(clips=[args.clip])
    started = time.perf_counter()
    engines = Engines(config)
    build = config.builds[1]
    engine = engines.get(build)
    startup = time.perf_counter() - started
    motion = load_motion(config, resolve_clip(args.clip), build, engines.template)
    rig = ViewRig(config)
    mirror_of = config.mirror_views()
    triangles = engine.body_template.triangles
    view_layer = engine.body.users_scene[0].view_layers[0]
    phases = dict.fromkeys(["posing", "skinning (depsgraph)", "mesh read", "cameras", "drawing", "read-back",
                            "grid fit + packing"], 0.0)
    frames = np.arange(min(args.frames, len(motion.fit)))
    for f in frames:
        t = time.perf_counter()

        def lap(name):
            nonlocal t
            now = time.perf_counter()
            phases[name] += now - t
            t = now

        blender_engine.apply_pose(engine.arm, blender_engine.pose_basis(engine.rest, motion.rotations[f], motion.heads[f],
                                                                        motion.scales[f], BUILDS[build][0]))
        lap("posing")
        view_layer.update()
        lap("skinning (depsgraph)")
        vertices = blender_engine.evaluated_vertices(engine.body)  # updates nothing more: the pose is evaluated
        lap("mesh read")
        pelvis = motion.fit[f, 0]
        projections = blender_engine.opencv_to_gl_projection(rig.K, rig.R, rig.translations(pelvis), rig.width,
                                                             rig.height)
        uv = rig.project(motion.fit[f], pelvis)
        lap("cameras")
        masks = engine.renderer.render(vertices, triangles, projections)
        lap("drawing")
        engine.renderer.render(vertices, triangles[:0], projections)  # clear and read back only
        lap("read-back")
        pose_entries(masks, uv, rig.width, False)
        pose_entries(masks[mirror_of], uv[mirror_of], rig.width, True)
        lap("grid fit + packing")
    phases["drawing"] -= phases["read-back"]  # a render is its drawing plus the same read-back
    engines.close()
    total = sum(phases.values())
    n = len(frames)
    print(f"start-up (template, decimation, armature, gpu warm-up): {startup:.2f} s; {len(triangles)} triangles drawn "
          f"per view, {len(rig.R)} views, {rig.width} px; LP_NUM_THREADS={os.environ.get('LP_NUM_THREADS', 'default')}")
    print(f"{n} frames of {Path(args.clip).name}: {total / n * 1000:.1f} ms per frame, {n / total:.1f} frames/s on one "
          f"process ({n * len(rig.R) / total:.0f} silhouettes/s)")
    print("| phase | ms per frame | share |\n|---|---:|---:|")
    for name, seconds in phases.items():
        print(f"| {name} | {seconds / n * 1000:.2f} | {seconds / total * 100:.1f} % |")
    if args.no_plan:
        return
    started = time.perf_counter()
    plan = plan_build(BuildConfig(clips=DEFAULT_CLIPS), [resolve_clip(c) for c in DEFAULT_CLIPS], log=lambda _l: None)
    planning = time.perf_counter() - started
    rendered = sum(plan.frames(i) for i in range(len(DEFAULT_CLIPS)))
    cores = os.cpu_count() or 1
    print(f"\nthe default build's plan ({len(DEFAULT_CLIPS)} clips loaded, bound and pruned): {planning:.1f} s, "
          f"{rendered} frames to render; at this rate on {cores} cores at best "
          f"{planning + rendered * total / n / cores:.0f} s before assembly")


if __name__ == "__main__":
    main()
