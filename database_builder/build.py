"""Build a pose database: CMU clips -> the skinned MakeHuman template -> silhouettes from many views.

    .venv/bin/python -m database_builder.build                       # the default database
    .venv/bin/python -m database_builder.build --clips data/mocap/cmu_mb/02_0*.bvh --azimuths 8 --out db.stpdb

Resumable: every clip is rendered into its own chunk under ``--work``; an
interrupted build (Ctrl-C) keeps the finished chunks and continues from there.
An up-to-date database (same sources, settings and builder version) is left
alone. Progress and ETA go to stderr.
"""
from __future__ import annotations

import argparse
import fnmatch
import glob
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from addon.cli import TextProgress  # noqa: E402
from addon.core.bvh import file_checksum, load_clip, resampled_frame_count  # noqa: E402
from addon.core.camera import Camera, look_at  # noqa: E402
from addon.core.database import PoseDatabase, save_database  # noqa: E402
from addon.core.errors import DatabaseError, SpacetimeError  # noqa: E402
from addon.core.silhouette import fit_to_grid, pack, unpack  # noqa: E402
from addon.core.skeleton import FIT_JOINTS, FIT_SKELETON, cmu_to_fit  # noqa: E402
from addon.core.template import DATA as TEMPLATE_DIR  # noqa: E402
from addon.core.template import load_template, pose_template, rest_alignment  # noqa: E402

BUILDER_VERSION = "1"
DEFAULT_CLIPS = sorted(str(p.relative_to(REPO)) for p in (REPO / "data" / "mocap").glob("cmu_*/*.bvh"))
DEFAULT_OUT = REPO / ".cache" / "databases" / "default.stpdb"


@dataclass
class BuildConfig:
    clips: list[str]
    fps: float = 25.0
    azimuths: int = 12
    elevations: tuple[float, ...] = (12.0, 28.0)
    distance_m: float = 50.0
    render_size: int = 128
    field_m: float = 3.0  # the square the render covers at the player, metres
    sources: list[dict] = field(default_factory=list)

    @property
    def focal_px(self) -> float:
        return self.render_size / self.field_m * self.distance_m

    def views(self) -> list[tuple[float, float]]:
        return [(360.0 * a / self.azimuths, e) for e in self.elevations for a in range(self.azimuths)]

    def describe(self) -> dict:
        return {"builder_version": BUILDER_VERSION, "fps": self.fps, "views": self.views(), "distance_m": self.distance_m,
                "render_size": self.render_size, "focal_px": self.focal_px, "sources": self.sources,
                "template": {n: file_checksum(TEMPLATE_DIR / n) for n in ("base.obj", "rig.cmu_mb.json", "weights.cmu_mb.json")}}

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.describe(), sort_keys=True).encode()).hexdigest()


def view_camera(config: BuildConfig, azimuth: float, elevation: float, target: np.ndarray) -> Camera:
    a, e = np.radians(azimuth), np.radians(elevation)
    centre = target + config.distance_m * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at("view", centre, target, config.render_size, config.render_size, config.focal_px)


def render_clip(engine, config: BuildConfig, clip_path: Path, progress=None) -> dict:
    """Silhouettes, 2D joints and 3D joints of every frame of one clip from every view."""
    from database_builder.blender_engine import apply_pose, evaluated_vertices, opencv_to_gl_projection, pose_basis

    template, arm, body, renderer, rest = engine.template, engine.arm, engine.body, engine.renderer, engine.rest
    clip = load_clip(clip_path, config.fps)
    align = rest_alignment(template, clip.rest_offsets)
    delta, positions = pose_template(template, clip.global_rotations, clip.positions[:, 0], align)
    fit3d = cmu_to_fit(positions)
    views = config.views()
    V, F = len(views), clip.n_frames
    bits = np.zeros((F * V, 160), np.uint8)
    joints2d = np.full((F * V, len(FIT_JOINTS), 2), np.nan, np.float32)
    for f in range(F):
        apply_pose(arm, pose_basis(rest, delta[f], positions[f]))
        vertices = evaluated_vertices(body)
        cams = [view_camera(config, az, el, positions[f, 0]) for az, el in views]
        masks = renderer.render(vertices, template.triangles, [opencv_to_gl_projection(c.K, c.R, c.t, c.width, c.height) for c in cams])
        for v, (cam, mask) in enumerate(zip(cams, masks)):
            fitted = fit_to_grid(mask)
            if fitted is None:
                continue
            grid, _occ, gfit = fitted
            bits[f * V + v] = pack(grid)
            joints2d[f * V + v] = gfit.image_to_grid(cam.project(fit3d[f]))
        if progress:
            progress(1)
    return {"bits": bits, "joints2d": joints2d, "fit_positions": fit3d.astype(np.float32)}


def start_engine(config: BuildConfig | None = None):
    """Blender objects of the template in a scene of their own, and an offscreen renderer."""
    from database_builder.blender_engine import Engine

    return Engine(load_template(), (config or BuildConfig(clips=[])).render_size)


def build_database(config: BuildConfig, out: Path, work: Path | None = None, force: bool = False,
                   progress_stream=sys.stderr) -> PoseDatabase:
    out = Path(out)
    clips = [Path(c) if Path(c).is_absolute() else REPO / c for c in config.clips]
    config.sources = [{"name": p.stem, "path": str(c), "sha256": file_checksum(p)} for c, p in zip(config.clips, clips)]
    digest = config.digest()
    if not force and (out / "header.json").is_file():
        try:
            existing = PoseDatabase.load(out, verify=False)
            if existing.header.get("config_hash") == digest:
                print(f"{out}: up to date ({existing.n_entries} entries)", file=progress_stream)
                return existing
        except DatabaseError:
            pass  # rebuild a broken one
    work = Path(work or out.with_name(out.name + ".work"))
    work.mkdir(parents=True, exist_ok=True)
    engine = None
    total = sum(resampled_frame_count(c, config.fps) for c in clips)
    bar = TextProgress(f"building {out.name}", progress_stream)
    done = [0]

    def step(n):
        done[0] += n
        bar(done[0], total)

    chunks = []
    started = time.monotonic()
    try:
        for clip_path, source in zip(clips, config.sources):
            chunk = work / f"{source['name']}-{digest[:12]}.npz"
            if not chunk.is_file():
                engine = engine or start_engine(config)
                data = render_clip(engine, config, clip_path, step)
                tmp = chunk.with_suffix(".partial.npz")
                np.savez(tmp, **data)
                os.replace(tmp, chunk)
            else:
                step(resampled_frame_count(clip_path, config.fps))
            chunks.append(chunk)
    finally:
        if engine is not None:
            engine.close()
    seconds = time.monotonic() - started
    db = assemble(config, chunks, out, digest)
    shutil.rmtree(work, ignore_errors=True)
    print(f"{out}: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views) in {seconds:.0f} s", file=progress_stream)
    return db


def assemble(config: BuildConfig, chunks: list[Path], out: Path, digest: str) -> PoseDatabase:
    parts = [dict(np.load(c)) for c in chunks]
    fit = np.concatenate([p["fit_positions"] for p in parts]).astype(np.float64)
    n_poses = [len(p["fit_positions"]) for p in parts]
    angles = FIT_SKELETON.inverse(fit)
    template = load_template()
    views = np.array(config.views(), dtype=np.float32)
    arrays = {
        "bits": np.concatenate([p["bits"] for p in parts]),
        "joints2d": np.concatenate([p["joints2d"] for p in parts]),
        "pose_root_position": angles.root_position, "pose_root_rotation": angles.root_rotation,
        "pose_swing": angles.swing, "pose_lengths": angles.lengths,
        "fit_positions": fit,
        "clip_of_pose": np.repeat(np.arange(len(parts)), n_poses),
        "frame_of_pose": np.concatenate([np.arange(n) for n in n_poses]),
        "clip_first_pose": np.cumsum([0] + n_poses[:-1]),
        "clip_n_poses": np.array(n_poses),
        "view_azimuth": views[:, 0], "view_elevation": views[:, 1],
        "template_vertices": template.vertices.astype(np.float32),
        "template_triangles": template.triangles,
        "template_weights": template.weights,
        "template_heads": template.heads, "template_tails": template.tails,
        "template_fit_lengths": FIT_SKELETON.segment_lengths(cmu_to_fit(template.heads)),
    }
    header = {**config.describe(), "config_hash": digest, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "clips": [s["name"] for s in config.sources], "fit_joints": list(FIT_JOINTS),
              "view_camera": {"distance_m": config.distance_m, "focal_px": config.focal_px,
                              "width": config.render_size, "height": config.render_size,
                              "note": "camera at the pelvis + distance * (cos e cos a, cos e sin a, sin e), looking at the pelvis"}}
    db = save_database(out, header, arrays)
    write_contact_sheet(db, out / "contact_sheet.png")
    return db


def write_contact_sheet(db: PoseDatabase, path: Path, n: int = 48) -> None:
    """A grid of database silhouettes with their 2D joints, to check at a glance that poses look human."""
    import cv2

    pick = np.linspace(0, db.n_entries - 1, n).astype(int)
    scale = 4
    tiles = []
    for e in pick:
        img = np.repeat(np.repeat(unpack(db.bits[e]).astype(np.uint8) * 160, scale, 0), scale, 1)
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        for j, (x, y) in enumerate(db.joints2d[e]):
            if np.isfinite(x):
                colour = (255, 255, 0) if FIT_JOINTS[j].startswith("l_") else (255, 0, 255) if FIT_JOINTS[j].startswith("r_") else (0, 255, 255)
                cv2.circle(img, (int(x * scale), int(y * scale)), 2, colour, -1)
        tiles.append(img)
    rows = [np.hstack(tiles[i:i + 12]) for i in range(0, len(tiles), 12)]
    ok, data = cv2.imencode(".png", np.vstack(rows))
    from addon.core import atomic

    atomic.write_bytes(path, data.tobytes())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clips", nargs="*", default=None, help="BVH files (default: every shipped clip)")
    parser.add_argument("--exclude", nargs="*", default=[], help="clip names to leave out (held-out subjects), e.g. 09_* 02_01")
    parser.add_argument("--fps", type=float, default=25.0, choices=[25.0, 30.0, 50.0])
    parser.add_argument("--azimuths", type=int, default=12)
    parser.add_argument("--elevations", default="12,28", help="degrees, comma-separated")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--work", type=Path, default=None)
    parser.add_argument("--force", action="store_true", help="rebuild even when up to date")
    args = parser.parse_args(argv)
    clips = args.clips or DEFAULT_CLIPS
    expanded = []
    for c in clips:
        expanded += sorted(glob.glob(c)) if any(ch in c for ch in "*?[") else [c]
    expanded = [c for c in expanded if not any(fnmatch.fnmatch(Path(c).stem, pat) for pat in args.exclude)]
    if not expanded:
        print("error: no clips to build from", file=sys.stderr)
        return 2
    config = BuildConfig(clips=expanded, fps=args.fps, azimuths=args.azimuths,
                         elevations=tuple(float(e) for e in args.elevations.split(",")))
    os.environ.setdefault("BLENDER_USER_RESOURCES", str(REPO / ".cache" / "blender-user"))
    try:
        build_database(config, args.out, args.work, args.force)
    except SpacetimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished clips are kept, run again to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
