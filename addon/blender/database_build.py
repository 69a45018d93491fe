"""Building pose databases with Blender: CMU clips -> the skinned template -> silhouettes from many views.

This is the add-on's own builder (the "Build Pose Database" operator and the
headless ``database_builder.build`` command both call it). The build is a
generator, :func:`build_steps`, that yields after every rendered frame, so a
modal operator can run it in slices and cancel it; :func:`build_database`
runs it to the end. Every clip is rendered into its own chunk under the work
folder: an interrupted build keeps the finished chunks and continues from
there. An up-to-date database (same sources, settings and builder version) is
left alone.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from ..core import atomic
from ..core.bvh import file_checksum, load_clip, resampled_frame_count
from ..core.camera import Camera, look_at
from ..core.database import DEFAULT_DATABASE, PoseDatabase, save_database
from ..core.errors import DatabaseError
from ..core.joints import frame_runs
from ..core.silhouette import fit_to_grid, pack, unpack
from ..core.skeleton import FIT_JOINTS, FIT_SKELETON
from ..core.template import DATA as TEMPLATE_DIR
from ..core.template import load_template, pose_template, rest_alignment, template_joints

ROOT = Path(__file__).resolve().parent.parent.parent  # the extension's (and repository's) root
BUILDER_VERSION = "3"  # 2: CMU-convention pelvis and thorax; 3: the Hips bone leans like CMU's lower back
DEFAULT_CLIPS = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "data" / "mocap").glob("cmu_*/*.bvh"))


def default_database_path() -> Path:
    """Where the default database lives: the repository's .cache, or the extension's user folder inside Blender."""
    package = __package__.rsplit(".addon", 1)[0] if __package__ else ""
    if package.startswith("bl_ext."):
        import bpy

        return Path(bpy.utils.extension_path_user(package, path="databases", create=True)) / "default.stpdb"
    return DEFAULT_DATABASE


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


def render_poses(engine, config: BuildConfig, delta: np.ndarray, positions: np.ndarray) -> Iterator[tuple[int, dict]]:
    """Render posed template frames from every view; yields (frame, {bits, joints2d}) per frame.

    ``delta`` (F, J, 3, 3) and ``positions`` (F, J, 3) come from
    :func:`~addon.core.template.pose_template` or :func:`~addon.core.template.pose_from_fit`.
    """
    from .engine import apply_pose, evaluated_vertices, opencv_to_gl_projection, pose_basis

    views = config.views()
    fit3d = template_joints(engine.template, delta, positions)
    for f in range(len(delta)):
        apply_pose(engine.arm, pose_basis(engine.rest, delta[f], positions[f]))
        vertices = evaluated_vertices(engine.body)
        cams = [view_camera(config, az, el, positions[f, 0]) for az, el in views]
        masks = engine.renderer.render(vertices, engine.template.triangles,
                                       [opencv_to_gl_projection(c.K, c.R, c.t, c.width, c.height) for c in cams])
        bits = np.zeros((len(views), 160), np.uint8)
        joints2d = np.full((len(views), len(FIT_JOINTS), 2), np.nan, np.float32)
        for v, (cam, mask) in enumerate(zip(cams, masks)):
            fitted = fit_to_grid(mask)
            if fitted is None:  # the body left the render: an empty entry, never matched
                continue
            grid, _occ, gfit = fitted
            bits[v] = pack(grid)
            joints2d[v] = gfit.image_to_grid(cam.project(fit3d[f]))
        yield f, {"bits": bits, "joints2d": joints2d}


def _collect(frames: Iterator[tuple[int, dict]], fit_positions: np.ndarray, progress: Callable[[int], None] | None):
    bits, joints2d = [], []
    for _f, data in frames:
        bits.append(data["bits"])
        joints2d.append(data["joints2d"])
        if progress:
            progress(1)
        yield
    return {"bits": np.concatenate(bits), "joints2d": np.concatenate(joints2d),
            "fit_positions": fit_positions.astype(np.float32)}


def clip_steps(engine, config: BuildConfig, clip_path: Path, progress=None):
    """Generator over one clip's frames; its return value is the clip's chunk (bits, joints2d, fit_positions)."""
    template = engine.template
    clip = load_clip(clip_path, config.fps)
    delta, positions = pose_template(template, clip.global_rotations, clip.positions[:, 0],
                                     rest_alignment(template, clip.rest_offsets))
    fit = template_joints(template, delta, positions)
    return (yield from _collect(render_poses(engine, config, delta, positions), fit, progress))


def render_clip(engine, config: BuildConfig, clip_path: Path, progress=None) -> dict:
    """Silhouettes, 2D joints and 3D joints of every frame of one clip from every view."""
    return run_to_end(clip_steps(engine, config, clip_path, progress))


def start_engine(config: BuildConfig | None = None):
    """Blender objects of the template in a scene of their own, and an offscreen renderer."""
    from .engine import Engine

    return Engine(load_template(), (config or BuildConfig(clips=[])).render_size)


def _resolve(clip: str) -> Path:
    return Path(clip) if Path(clip).is_absolute() else ROOT / clip


def build_steps(config: BuildConfig, out: Path, work: Path | None = None, force: bool = False,
                progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print):
    """The build as a generator: yields after every frame; returns the database.

    Closing the generator early (a cancelled operator, Ctrl-C) keeps the
    finished clips' chunks, so the next build continues from there.
    """
    out = Path(out)
    clips = [_resolve(c) for c in config.clips]
    config.sources = [{"name": p.stem, "path": str(c), "sha256": file_checksum(p)} for c, p in zip(config.clips, clips)]
    digest = config.digest()
    if not force and (out / "header.json").is_file():
        try:
            existing = PoseDatabase.load(out, verify=False)
            if existing.header.get("config_hash") == digest:
                log(f"{out}: up to date ({existing.n_entries} entries)")
                return existing
        except DatabaseError:
            pass  # rebuild a broken one
    work = Path(work or out.with_name(out.name + ".work"))
    work.mkdir(parents=True, exist_ok=True)
    lock = _lock(work, out)
    total = sum(resampled_frame_count(c, config.fps) for c in clips)
    done = [0]

    def step(n):
        done[0] += n
        if progress:
            progress(done[0], total)

    engine = None
    chunks = []
    started = time.monotonic()
    try:
        for clip_path, source in zip(clips, config.sources):
            chunk = work / f"{source['name']}-{digest[:12]}.npz"
            if not chunk.is_file():
                engine = engine or start_engine(config)
                data = yield from clip_steps(engine, config, clip_path, step)
                tmp = chunk.with_suffix(".partial.npz")
                np.savez(tmp, **data)
                os.replace(tmp, chunk)
            else:
                step(resampled_frame_count(clip_path, config.fps))
            chunks.append(chunk)
        seconds = time.monotonic() - started
        db = assemble(config, chunks, out, digest)
        shutil.rmtree(work, ignore_errors=True)
    finally:
        if engine is not None:
            engine.close()
        lock.close()
    log(f"{out}: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views) in {seconds:.0f} s")
    return db


def _lock(work: Path, out: Path):
    """Hold an exclusive lock on the work folder: two builds of one database would overwrite each other's chunks."""
    handle = open(work / ".lock", "w")
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks here; builds there are rarely concurrent
        return handle
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise DatabaseError(f"another build of {out} is running (lock {work / '.lock'}); wait for it or stop it") from None
    return handle


def run_to_end(steps):
    """Drive a build generator to its end and return its value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def build_database(config: BuildConfig, out: Path, work: Path | None = None, force: bool = False,
                   progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print) -> PoseDatabase:
    return run_to_end(build_steps(config, out, work, force, progress, log))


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
        "template_fit_lengths": FIT_SKELETON.segment_lengths(
            template_joints(template, np.tile(np.eye(3), (1, len(template.heads), 1, 1)), template.heads[None]))[0],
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
    atomic.write_bytes(path, data.tobytes())




# --------------------------------------------------------------------------- #
# Growing a database from fits
# --------------------------------------------------------------------------- #
def config_from_header(header: dict) -> BuildConfig:
    """The render settings a database was built with (appended poses must be rendered the same way)."""
    views = [tuple(v) for v in header["views"]]
    elevations = tuple(dict.fromkeys(e for _a, e in views))
    azimuths = len(views) // len(elevations)
    config = BuildConfig(clips=[], fps=header["fps"], azimuths=azimuths, elevations=elevations,
                         distance_m=header["distance_m"], render_size=header["render_size"])
    config.field_m = config.render_size * config.distance_m / header["focal_px"]
    if config.views() != [tuple(map(float, v)) for v in views]:
        raise DatabaseError("this database's views are not an azimuth x elevation grid; cannot render poses for it")
    return config


def append_steps(db_path: Path, sequences: list[tuple[str, np.ndarray]], source_sha256: str = "",
                 progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print):
    """Add fitted pose sequences (name, (F, 15, 3) capture-format joints) to a database, as new clips.

    The template is posed from each fit (:func:`~addon.core.template.pose_from_fit`)
    and rendered with the database's own views. The database keeps its
    ``config_hash``, so rebuilding it from the same clips does not lose what was added.
    """
    from ..core.template import pose_from_fit

    db = PoseDatabase.load(db_path)
    config = config_from_header(db.header)
    total = sum(len(seq) for _name, seq in sequences)
    done = 0
    engine = start_engine(config)
    new = []
    try:
        for name, fit in sequences:
            delta, positions = pose_from_fit(engine.template, fit)
            bits, joints2d = [], []
            for _f, data in render_poses(engine, config, delta, positions):
                bits.append(data["bits"])
                joints2d.append(data["joints2d"])
                done += 1
                if progress:
                    progress(done, total)
                yield
            new.append((name, np.concatenate(bits), np.concatenate(joints2d), template_joints(engine.template, delta, positions)))
    finally:
        engine.close()
    arrays = {k: np.array(v) for k, v in db.arrays.items()}  # copies: the memory-mapped files are replaced below
    n_clips = len(arrays["clip_n_poses"])
    fit = np.concatenate([arrays["fit_positions"]] + [n[3] for n in new]).astype(np.float64)
    angles = FIT_SKELETON.inverse(fit)
    sizes = [len(n[3]) for n in new]
    arrays.update({
        "bits": np.concatenate([arrays["bits"]] + [n[1] for n in new]),
        "joints2d": np.concatenate([arrays["joints2d"]] + [n[2] for n in new]),
        "fit_positions": fit,
        "pose_root_position": angles.root_position, "pose_root_rotation": angles.root_rotation,
        "pose_swing": angles.swing, "pose_lengths": angles.lengths,
        "clip_of_pose": np.concatenate([arrays["clip_of_pose"]] + [np.full(s, n_clips + i) for i, s in enumerate(sizes)]),
        "frame_of_pose": np.concatenate([arrays["frame_of_pose"]] + [np.arange(s) for s in sizes]),
        "clip_first_pose": np.concatenate([arrays["clip_first_pose"], len(arrays["clip_of_pose"]) + np.cumsum([0] + sizes[:-1])]),
        "clip_n_poses": np.concatenate([arrays["clip_n_poses"], sizes]),
    })
    header = {k: v for k, v in db.header.items() if k not in ("arrays", "counts", "format", "version", "grid")}
    header["clips"] = list(header.get("clips", [])) + [n[0] for n in new]
    header["appended"] = list(header.get("appended", [])) + [
        {"name": n[0], "poses": len(n[3]), "sha256": source_sha256, "added": time.strftime("%Y-%m-%dT%H:%M:%S")} for n in new]
    del db  # release the memory maps before the folder is replaced
    result = save_database(db_path, header, arrays)
    write_contact_sheet(result, Path(db_path) / "contact_sheet.png")
    log(f"{db_path}: added {sum(sizes)} poses in {len(sizes)} clip(s), now {result.n_entries} entries")
    return result


def result_sequences(result_path: Path, players: list[str] | None = None) -> list[tuple[str, np.ndarray]]:
    """The fitted pose sequences of a result.json: one per player and run of consecutive frames."""
    from ..core.joints import read_joints

    result = read_joints(result_path)
    sequences = []
    for pid in players or list(result.players):
        track = result.players.get(str(pid))
        if track is None:
            raise DatabaseError(f"{result_path} has no player {pid} (it has {', '.join(result.players)})")
        for run in frame_runs(track.frames):
            frames = track.frames[run]
            sequences.append((f"{Path(result_path).stem}:player{pid}:{frames[0]}-{frames[-1]}", track.positions[run]))
    if not sequences:
        raise DatabaseError(f"{result_path} has no fitted frames to add")
    return sequences


def append_result(db_path: Path, result_path: Path, players: list[str] | None = None,
                  progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print) -> PoseDatabase:
    """Add the fitted players of a ``result.json`` to a database (one clip per run of consecutive frames)."""
    steps = append_steps(Path(db_path), result_sequences(result_path, players), file_checksum(result_path), progress, log)
    return run_to_end(steps)
