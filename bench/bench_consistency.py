"""Benchmark: label images for the consistency stage, core vertex splatting against Blender's gpu drawing.

    .venv/bin/python bench/bench_consistency.py [--database .cache/databases/default.stpdb]

Per image: skin the template to a pose (4 flip combinations share nothing) and draw its per-part labels into a
120 x 60 px crop of a broadcast camera.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy


def main():
    from addon.core.capture.camera import look_at
    from addon.core.estimate.consistency import posed_vertices, splat_labels, vertex_parts
    from addon.core.database.format import DEFAULT_DATABASE, PoseDatabase
    from addon.core.database.template import template_from_database

    parser = argparse.ArgumentParser()
    parser.add_argument("--database", type=Path, default=DEFAULT_DATABASE)
    parser.add_argument("--n", type=int, default=40)
    args = parser.parse_args()
    db = PoseDatabase.load(args.database)
    template = template_from_database(db)
    parts = vertex_parts(template)
    poses = np.asarray(db.fit_positions[:args.n], dtype=np.float64)
    poses = poses - poses[:, :1] + [0.0, 0.0, 1.0]
    cam = look_at("c", (0.0, -50.0, 12.0), (0.0, 0.0, 1.0), 1920, 1080, 3000.0)
    uv = cam.project(np.zeros(3) + [0, 0, 1.0])
    box = (int(uv[0]) - 30, int(uv[1]) - 60, 60, 120)

    t0 = time.perf_counter()
    vertices = [posed_vertices(template, p[None])[0] for p in poses]
    t1 = time.perf_counter()
    for v in vertices:
        splat_labels(v, parts, cam, (0.0, 0.0), box)
    t2 = time.perf_counter()
    print(f"core skinning: {(t1 - t0) / args.n * 1000:.2f} ms per pose; splatting: {(t2 - t1) / args.n * 1000:.2f} ms per image")

    import bpy  # noqa: F401

    from addon.blender.engine import SceneRenderer
    from addon.synthesis import _crop_projection

    renderer = SceneRenderer()
    colours = np.c_[parts[:, None].repeat(3, 1) / 255.0, np.ones(len(parts))]
    proj = _crop_projection(cam, box[0], box[1], box[2], box[3])
    renderer.render([(vertices[0], template.triangles, colours)], proj, box[2], box[3])  # warm-up
    t3 = time.perf_counter()
    for v in vertices:
        renderer.render([(v, template.triangles, colours)], proj, box[2], box[3])
    t4 = time.perf_counter()
    renderer.free()
    print(f"Blender gpu drawing (depth-tested triangles): {(t4 - t3) / args.n * 1000:.2f} ms per image (plus the same skinning)")


if __name__ == "__main__":
    main()
