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
from typing import Callable

import numpy as np

from ..core import atomic
from ..core.database.bvh import file_checksum, load_clip
from ..core.capture.camera import Camera, look_at
from ..core.database.format import DEFAULT_DATABASE, PoseDatabase, save_database
from ..core.errors import DatabaseError
from ..core.database.index import INDEX_ARRAYS, INDEX_MIN_ENTRIES, build_index
from ..core.results.joints import frame_runs
from ..core.database.silhouette import fit_to_grid, pack, unpack
from ..core.skeleton import FIT_JOINTS, FIT_SKELETON
from ..core.database.template import DATA as TEMPLATE_DIR
from ..core.database.template import load_template, pose_template, rest_alignment, template_joints

ROOT = Path(__file__).resolve().parent.parent.parent  # the extension's (and repository's) root
# 2: CMU-convention pelvis and thorax; 3: the Hips bone leans like CMU's lower back; 4: the template bound to each
# clip's own skeleton, mirrored poses, body builds, near-duplicates pruned, 32 views
BUILDER_VERSION = "4"
DEFAULT_CLIPS = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "data" / "mocap").glob("cmu_*/*.bvh"))

# Body builds the silhouettes are rendered on, so that matching tolerates a player who is not the template:
# (width across the bones, inflation along the normals in metres; clothing is part of it).
BUILDS = {"slim": (0.94, 0.006), "average": (1.0, 0.014), "heavy": (1.07, 0.026)}
WINDOW_HALO = 2  # frames kept on both sides of every kept pose, so that eq. 1's window finds its neighbours


def default_database_path() -> Path:
    """Where the default database lives (:data:`addon.core.database.format.DEFAULT_DATABASE`): the repository's .cache in a
    checkout, else a user data folder outside Blender's extension folders, so that uninstalling or updating the
    extension does not delete a database that takes minutes to build."""
    return DEFAULT_DATABASE


@dataclass
class BuildConfig:
    clips: list[str]
    fps: float = 25.0
    azimuths: int = 16
    elevations: tuple[float, ...] = (12.0, 28.0)
    distance_m: float = 50.0
    render_size: int = 128
    field_m: float = 3.0  # the square the render covers at the player, metres
    # "skeleton": the template bound to every clip's own skeleton (its proportions, CMU's joints); "template": the
    # motion retargeted onto the template's proportions (builder versions 1-3)
    binding: str = "skeleton"
    mirror: bool = True  # the left/right mirror of every motion, with its temporal neighbours
    builds: tuple[str, ...] = ("slim", "average", "heavy")  # one per clip, in turn
    prune_mm: float = 30.0  # poses within this RMS joint distance of a pose kept elsewhere are left out; 0 keeps all
    decimate: float = 0.3  # share of the template's triangles drawn (see engine.decimated); 1 draws them all
    sources: list[dict] = field(default_factory=list)

    @property
    def focal_px(self) -> float:
        return self.render_size / self.field_m * self.distance_m

    def views(self) -> list[tuple[float, float]]:
        return [(360.0 * a / self.azimuths, e) for e in self.elevations for a in range(self.azimuths)]

    def mirror_views(self) -> np.ndarray:
        """(V,) for every view, the view whose image, flipped left to right, shows the mirrored pose from it."""
        V = len(self.views())
        a, e = np.divmod(np.arange(V), self.azimuths)[::-1]
        return ((-a) % self.azimuths) + e * self.azimuths

    def describe(self) -> dict:
        return {"builder_version": BUILDER_VERSION, "fps": self.fps, "views": self.views(), "distance_m": self.distance_m,
                "render_size": self.render_size, "focal_px": self.focal_px, "binding": self.binding,
                "mirror": self.mirror, "builds": {b: BUILDS[b] for b in self.builds}, "prune_mm": self.prune_mm,
                "decimate": self.decimate, "window_halo": WINDOW_HALO, "sources": self.sources,
                "template": {n: file_checksum(TEMPLATE_DIR / n) for n in ("base.obj", "rig.cmu_mb.json", "weights.cmu_mb.json")}}

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.describe(), sort_keys=True).encode()).hexdigest()

    def check(self) -> None:
        if self.binding not in ("skeleton", "template"):
            raise DatabaseError(f"binding must be 'skeleton' or 'template', not {self.binding!r}")
        unknown = [b for b in self.builds if b not in BUILDS]
        if unknown or not self.builds:
            raise DatabaseError(f"unknown body build(s) {unknown}: choose from {', '.join(BUILDS)}")
        if self.azimuths < 1 or not self.elevations:
            raise DatabaseError("a database needs at least one view")


def view_camera(config: BuildConfig, azimuth: float, elevation: float, target: np.ndarray) -> Camera:
    a, e = np.radians(azimuth), np.radians(elevation)
    centre = target + config.distance_m * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at("view", centre, target, config.render_size, config.render_size, config.focal_px)


# --------------------------------------------------------------------------- #
# Motions and their poses
# --------------------------------------------------------------------------- #
@dataclass
class Motion:
    """One clip as the database sees it: the source motion on its skeleton, how the template follows it, its joints."""

    name: str
    clip: object  # core.bvh.Clip (possibly re-proportioned)
    build: str
    rotations: np.ndarray  # (F, J, 3, 3) per template bone
    heads: np.ndarray  # (F, J, 3)
    scales: np.ndarray | None  # (F, J) axial stretch, None for the template binding
    fit: np.ndarray  # (F, 15, 3) capture-format joints
    donor: str | None = None  # whose proportions a Daz clip was given


def is_daz(path: Path) -> bool:
    return Path(path).parent.name.startswith("cmu_daz")


def donor_lengths(config: BuildConfig, clips: list[Path]) -> list[tuple[str, np.ndarray]]:
    """Real subjects' segment lengths, one per CMU subject among the build's MotionBuilder clips.

    The Daz conversions carry one generic figure's offsets (cmu_daz/SOURCE.md); each Daz clip takes a subject's
    proportions from this list in turn. Only subjects the build contains are used, so a database that holds a
    subject out holds out its proportions too.
    """
    from ..core.database.bvh import segment_lengths

    donors = {}
    for path in clips:
        if not is_daz(path):
            subject = path.stem.split("_")[0]
            if subject not in donors:
                donors[subject] = segment_lengths(load_clip(path, config.fps).rest_offsets)
    return sorted(donors.items())


def load_motion(config: BuildConfig, path: Path, build: str, template, donor=None) -> Motion:
    """A clip bound to the template (the binding uses the bones only, so any build's template will do)."""
    from ..core.database.bvh import reproportioned
    from ..core.skeleton import cmu_to_fit
    from ..core.database.template import bind_to_skeleton

    clip = load_clip(path, config.fps)
    if config.binding == "template":
        delta, positions = pose_template(template, clip.global_rotations, clip.positions[:, 0],
                                         rest_alignment(template, clip.rest_offsets))
        return Motion(path.stem, clip, build, delta, positions, None, template_joints(template, delta, positions))
    if donor is not None and is_daz(path):
        clip = reproportioned(clip, donor[1])
    rotations, scales, heads = bind_to_skeleton(template, clip.positions, clip.global_rotations, clip.rest_offsets)
    return Motion(path.stem, clip, build, rotations, heads, scales, cmu_to_fit(clip.positions),
                  donor[0] if donor is not None and is_daz(path) else None)


def canonical_poses(fit: np.ndarray) -> np.ndarray:
    """(F, 45) poses made comparable: pelvis at the origin, hips turned to face the same way about Z."""
    rel = fit - fit[:, :1]
    lateral = fit[:, FIT_JOINTS.index("l_hip")] - fit[:, FIT_JOINTS.index("r_hip")]
    angle = np.arctan2(lateral[:, 1], lateral[:, 0])
    c, s = np.cos(-angle), np.sin(-angle)
    turned = rel.copy()
    turned[..., 0] = c[:, None] * rel[..., 0] - s[:, None] * rel[..., 1]
    turned[..., 1] = s[:, None] * rel[..., 0] + c[:, None] * rel[..., 1]
    return turned.reshape(len(fit), -1)


def mirrored_fit(fit: np.ndarray) -> np.ndarray:
    """The left/right mirror of capture-format poses: reflected through the plane y = pelvis y, labels exchanged.

    What a view of azimuth a shows of the mirrored pose is the view of azimuth -a of the pose, flipped left to
    right (:meth:`BuildConfig.mirror_views`).
    """
    out = fit.copy()
    out[..., 1] = 2.0 * fit[:, :1, 1] - fit[..., 1]
    return out[:, FIT_SKELETON.mirror]


def prune(poses: np.ndarray, owner: np.ndarray, frame: np.ndarray, threshold_m: float, near_frames: int = 12,
          block: int = 1024) -> np.ndarray:
    """(N,) bool: which poses to keep so that no kept pose recurs elsewhere within ``threshold_m``.

    ``poses`` (N, D) are canonical poses (:func:`canonical_poses`), ``owner`` (N,) which motion each comes from
    (a mirror is a motion of its own) and ``frame`` its frame. Greedy in the given order: a pose is left out when
    a pose kept before it lies within the RMS joint distance ``threshold_m``, unless that pose is its own motion's
    within ``near_frames`` (a slow movement keeps its frames; only a repetition elsewhere is pruned).
    """
    N, D = poses.shape
    keep = np.zeros(N, bool)
    if threshold_m <= 0:
        keep[:] = True
        return keep
    limit = threshold_m ** 2 * (D // 3)  # RMS over joints -> squared Euclidean over all coordinates
    sq = (poses ** 2).sum(axis=1)
    kept_idx = np.zeros(0, np.int64)
    for start in range(0, N, block):
        idx = np.arange(start, min(N, start + block))
        redundant = np.zeros(len(idx), bool)
        if len(kept_idx):
            d2 = sq[idx, None] + sq[None, kept_idx] - 2.0 * poses[idx] @ poses[kept_idx].T
            near = (owner[idx, None] == owner[None, kept_idx]) & (np.abs(frame[idx, None] - frame[None, kept_idx]) <= near_frames)
            redundant = ((d2 < limit) & ~near).any(axis=1)
        d2 = sq[idx, None] + sq[None, idx] - 2.0 * poses[idx] @ poses[idx].T
        near = (owner[idx, None] == owner[None, idx]) & (np.abs(frame[idx, None] - frame[None, idx]) <= near_frames)
        close = (d2 < limit) & ~near
        chosen = []
        for k in range(len(idx)):
            if redundant[k]:
                continue
            if chosen and close[k, chosen].any():
                continue
            chosen.append(k)
        keep[idx[chosen]] = True
        kept_idx = np.concatenate([kept_idx, idx[chosen]])
    return keep


def _dilate(mask: np.ndarray, halo: int) -> np.ndarray:
    out = mask.copy()
    for k in range(1, halo + 1):
        out[k:] |= mask[:-k]
        out[:-k] |= mask[k:]
    return out


@dataclass
class Plan:
    """What the build renders of every clip: which frames, for the pose itself and for its mirror."""

    builds: list[str]
    keep: list[np.ndarray]  # per clip (F,) bool
    keep_mirror: list[np.ndarray]
    donors: list[str | None]

    def digest(self, i: int) -> str:
        h = hashlib.sha256(np.packbits(self.keep[i]).tobytes() + np.packbits(self.keep_mirror[i]).tobytes())
        return h.hexdigest()[:12]


def plan_build(config: BuildConfig, clips: list[Path], log=print) -> Plan:
    """Bind every clip, then decide which poses to render: pruning near-duplicates across clips and mirrors."""
    template = load_template()
    donors = donor_lengths(config, clips) if config.binding == "skeleton" else []
    builds, fits, donor_names = [], [], []
    daz = 0
    for i, path in enumerate(clips):
        donor = None
        if is_daz(path) and donors:
            donor = donors[daz % len(donors)]
            daz += 1
        build = config.builds[i % len(config.builds)]
        motion = load_motion(config, path, build, template, donor)
        builds.append(build)
        donor_names.append(motion.donor)
        fits.append(motion.fit)
    poses, owner, frame = [], [], []
    for i, fit in enumerate(fits):
        variants = [fit, mirrored_fit(fit)] if config.mirror else [fit]
        for m, variant in enumerate(variants):
            poses.append(canonical_poses(variant))
            owner.append(np.full(len(fit), 2 * i + m))
            frame.append(np.arange(len(fit)))
    keep = prune(np.concatenate(poses), np.concatenate(owner), np.concatenate(frame), config.prune_mm / 1000.0)
    keep_of, keep_mirror_of = [], []
    start = 0
    for fit in fits:
        n = len(fit)
        keep_of.append(_dilate(keep[start:start + n], WINDOW_HALO))
        start += n
        if config.mirror:
            keep_mirror_of.append(_dilate(keep[start:start + n], WINDOW_HALO))
            start += n
        else:
            keep_mirror_of.append(np.zeros(n, bool))
    total = sum(len(f) for f in fits) * (2 if config.mirror else 1)
    kept = sum(int(k.sum()) + int(m.sum()) for k, m in zip(keep_of, keep_mirror_of))
    if config.prune_mm > 0:
        log(f"pruning at {config.prune_mm:g} mm keeps {kept} of {total} poses")
    return Plan(builds, keep_of, keep_mirror_of, donor_names)


# --------------------------------------------------------------------------- #
# Rendering
# --------------------------------------------------------------------------- #
class Engines:
    """One Blender body per build (the template inflated), created when first needed."""

    def __init__(self, config: BuildConfig):
        self.config = config
        self.template = load_template()
        self._engines = {}

    def get(self, build: str):
        from ..core.database.template import inflated
        from .engine import Engine

        if build not in self._engines:
            _width, inflate = BUILDS[build]
            self._engines[build] = Engine(inflated(self.template, inflate), self.config.render_size,
                                          decimate=self.config.decimate if self.config.decimate < 1 else None)
        return self._engines[build]

    def close(self):
        for engine in self._engines.values():
            engine.close()
        self._engines.clear()


def _entry(mask: np.ndarray, cam: Camera, joints3d: np.ndarray, flip: bool):
    """(bits (160,), joints2d (15, 2)) of one rendered view; flipped left to right for a mirrored pose."""
    uv = cam.project(joints3d)
    if flip:
        mask = mask[:, ::-1]
        uv = uv.copy()
        uv[:, 0] = cam.width - 1 - uv[:, 0]
        uv = uv[FIT_SKELETON.mirror]
    fitted = fit_to_grid(mask)
    if fitted is None:  # the body left the render: an empty entry, never matched
        return np.zeros(160, np.uint8), np.full((len(FIT_JOINTS), 2), np.nan, np.float32)
    grid, _occ, gfit = fitted
    return pack(grid), gfit.image_to_grid(uv).astype(np.float32)


def motion_steps(engines: Engines, config: BuildConfig, motion: Motion, keep: np.ndarray, keep_mirror: np.ndarray,
                 progress=None):
    """Generator over one clip's rendered frames; returns its chunk: the kept poses and kept mirrored poses."""
    from .engine import opencv_to_gl_projection

    views = config.views()
    mirror_of = config.mirror_views()
    engine = engines.get(motion.build)
    width = BUILDS[motion.build][0]
    out = {k: [] for k in ("bits", "joints2d", "mirror_bits", "mirror_joints2d")}
    mirrored = mirrored_fit(motion.fit)
    for f in np.flatnonzero(keep | keep_mirror):
        scales = None if motion.scales is None else motion.scales[f]
        vertices = engine.posed_vertices(motion.rotations[f], motion.heads[f], scales, width)
        pelvis = motion.fit[f, 0]
        cams = [view_camera(config, az, el, pelvis) for az, el in views]
        masks = engine.renderer.render(vertices, engine.body_template.triangles,
                                       [opencv_to_gl_projection(c.K, c.R, c.t, c.width, c.height) for c in cams])
        if keep[f]:
            rows = [_entry(masks[v], cams[v], motion.fit[f], False) for v in range(len(views))]
            out["bits"].append(np.stack([r[0] for r in rows]))
            out["joints2d"].append(np.stack([r[1] for r in rows]))
        if keep_mirror[f]:
            rows = [_entry(masks[mirror_of[v]], cams[mirror_of[v]], motion.fit[f], True) for v in range(len(views))]
            out["mirror_bits"].append(np.stack([r[0] for r in rows]))
            out["mirror_joints2d"].append(np.stack([r[1] for r in rows]))
        if progress:
            progress(1)
        yield
    V = len(views)
    chunk = {}
    for key, width_ in (("bits", 160), ("mirror_bits", 160)):
        chunk[key] = np.stack(out[key]) if out[key] else np.zeros((0, V, width_), np.uint8)
    for key in ("joints2d", "mirror_joints2d"):
        chunk[key] = np.stack(out[key]) if out[key] else np.zeros((0, V, len(FIT_JOINTS), 2), np.float32)
    chunk["fit"] = motion.fit[keep].astype(np.float32)
    chunk["mirror_fit"] = mirrored[keep_mirror].astype(np.float32)
    chunk["frames"] = np.flatnonzero(keep)
    chunk["mirror_frames"] = np.flatnonzero(keep_mirror)
    return chunk


def render_clip(engines: Engines, config: BuildConfig, clip_path: Path, progress=None) -> dict:
    """Every frame of one clip from every view (nothing pruned), on the config's first build."""
    motion = load_motion(config, Path(clip_path), config.builds[0], engines.template)
    everything = np.ones(len(motion.fit), bool)
    return run_to_end(motion_steps(engines, config, motion, everything, everything & config.mirror, progress))


def start_engine(config: BuildConfig | None = None) -> Engines:
    """Blender bodies of the template in a scene of their own, and an offscreen renderer."""
    return Engines(config or BuildConfig(clips=[]))


def _resolve(clip: str) -> Path:
    return Path(clip) if Path(clip).is_absolute() else ROOT / clip


def _read_chunk(path: Path) -> dict | None:
    """A finished chunk, or None when it is missing or damaged (then it is rendered again)."""
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as data:
            chunk = {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError, KeyError) as exc:  # a truncated or zero-byte file
        del exc
        return None
    needed = ("bits", "joints2d", "mirror_bits", "mirror_joints2d", "fit", "mirror_fit", "frames", "mirror_frames")
    return chunk if all(k in chunk for k in needed) else None


def _write_chunk(path: Path, chunk: dict) -> None:
    tmp = path.with_suffix(".partial.npz")
    with open(tmp, "wb") as f:
        np.savez(f, **chunk)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def render_chunks(job_path: Path) -> None:
    """A worker process of a parallel build: render the chunks listed in a job file (see :func:`_render_parallel`)."""
    from dataclasses import fields

    job = json.loads(Path(job_path).read_text())
    names = {f.name for f in fields(BuildConfig)}
    config = BuildConfig(**{k: (tuple(v) if isinstance(v, list) and k in ("elevations", "builds") else v)
                            for k, v in job["config"].items() if k in names})
    clips = [_resolve(c) for c in config.clips]
    donors = dict(donor_lengths(config, clips)) if any(t["donor"] for t in job["tasks"]) else {}
    engines = Engines(config)
    try:
        for task in job["tasks"]:
            donor = task["donor"]
            motion = load_motion(config, Path(task["clip"]), task["build"], engines.template,
                                 (donor, donors[donor]) if donor else None)
            keep, keep_mirror = np.array(task["keep"], bool), np.array(task["keep_mirror"], bool)
            _write_chunk(Path(task["chunk"]), run_to_end(motion_steps(engines, config, motion, keep, keep_mirror)))
    finally:
        engines.close()


def build_steps(config: BuildConfig, out: Path, work: Path | None = None, force: bool = False,
                progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print,
                jobs: int = 1):
    """The build as a generator: yields after every frame (after every clip with ``jobs`` > 1); returns the database.

    Closing the generator early (a cancelled operator, Ctrl-C) keeps the finished clips' chunks, so the next
    build continues from there. ``jobs`` > 1 renders clips in that many processes (headless builds).
    """
    config.check()
    out = Path(out)
    clips = [_resolve(c) for c in config.clips]
    missing = [str(c) for c in clips if not c.is_file()]
    if missing:
        raise DatabaseError(f"no such clip(s): {', '.join(missing)}")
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
    for stale in work.glob("*.partial.npz"):  # a chunk a killed build was writing: never complete, never read
        stale.unlink(missing_ok=True)
    engines = None
    started = time.monotonic()
    try:
        plan = plan_build(config, clips, log)
        frames_of = [int((k | m).sum()) for k, m in zip(plan.keep, plan.keep_mirror)]
        total = sum(frames_of)
        done = [0]

        def step(n):
            done[0] += n
            if progress:
                progress(done[0], total)

        chunk_paths = [work / f"{p.stem}-{digest[:12]}-{plan.digest(i)}.npz" for i, p in enumerate(clips)]
        chunks = [None] * len(clips)
        todo = []
        for i, path in enumerate(chunk_paths):
            if force:
                path.unlink(missing_ok=True)
            chunks[i] = _read_chunk(path)
            if chunks[i] is not None:
                step(frames_of[i])
            elif frames_of[i]:
                todo.append(i)
            else:
                chunks[i] = _empty_chunk(config)
        if jobs > 1 and len(todo) > 1:
            yield from _render_parallel(config, clips, plan, todo, chunk_paths, frames_of, step, jobs, work)
            for i in todo:
                chunks[i] = _read_chunk(chunk_paths[i])
                if chunks[i] is None:
                    raise DatabaseError(f"a build worker wrote no readable chunk for {clips[i].name}")
        else:
            donors = dict(donor_lengths(config, clips)) if any(plan.donors) else {}
            for i in todo:
                engines = engines or Engines(config)
                donor = plan.donors[i]
                motion = load_motion(config, clips[i], plan.builds[i], engines.template,
                                     (donor, donors[donor]) if donor else None)
                chunk = yield from motion_steps(engines, config, motion, plan.keep[i], plan.keep_mirror[i], step)
                _write_chunk(chunk_paths[i], chunk)
                chunks[i] = chunk
        seconds = time.monotonic() - started
        db = assemble(config, clips, plan, chunks, out, digest)
        shutil.rmtree(work, ignore_errors=True)
    finally:
        if engines is not None:
            engines.close()
        lock.close()
    log(f"{out}: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views) in {seconds:.0f} s")
    return db


def _empty_chunk(config: BuildConfig) -> dict:
    V = len(config.views())
    return {"bits": np.zeros((0, V, 160), np.uint8), "mirror_bits": np.zeros((0, V, 160), np.uint8),
            "joints2d": np.zeros((0, V, len(FIT_JOINTS), 2), np.float32),
            "mirror_joints2d": np.zeros((0, V, len(FIT_JOINTS), 2), np.float32),
            "fit": np.zeros((0, len(FIT_JOINTS), 3), np.float32), "mirror_fit": np.zeros((0, len(FIT_JOINTS), 3), np.float32),
            "frames": np.zeros(0, np.int64), "mirror_frames": np.zeros(0, np.int64)}


def _render_parallel(config, clips, plan, todo, chunk_paths, frames_of, step, jobs, work: Path):
    """Render the clips ``todo`` in ``jobs`` worker processes, each a Python of its own with its own bpy.

    The clips are dealt out longest first to the least loaded worker; a worker writes its chunks as it goes, so
    progress is the chunks that have appeared, and an interrupted build keeps them. Yields while it waits.
    """
    import subprocess
    import sys
    from dataclasses import asdict

    loads = [[0, []] for _ in range(min(jobs, len(todo)))]
    for i in sorted(todo, key=lambda i: -frames_of[i]):
        worker = min(loads, key=lambda w: w[0])
        worker[0] += frames_of[i]
        worker[1].append(i)
    package = __name__.rsplit(".", 2)[0]  # "addon" in a checkout
    procs = []
    try:
        for w, (_load, mine) in enumerate(loads):
            job = work / f"job-{w}.json"
            tasks = [{"clip": str(clips[i]), "build": plan.builds[i], "donor": plan.donors[i],
                      "keep": plan.keep[i].tolist(), "keep_mirror": plan.keep_mirror[i].tolist(),
                      "chunk": str(chunk_paths[i])} for i in mine]
            job.write_text(json.dumps({"config": asdict(config), "tasks": tasks}))
            log = open(work / f"job-{w}.log", "w")
            code = f"import {package}.blender.database_build as b; b.render_chunks({str(job)!r})"
            procs.append((subprocess.Popen([sys.executable, "-c", code], cwd=str(ROOT.parent if package != "addon" else ROOT),
                                           stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}),
                          log, mine, work / f"job-{w}.log"))
        reported = set()
        while True:
            for _proc, _log, mine, _path in procs:
                for i in mine:
                    if i not in reported and chunk_paths[i].is_file():
                        reported.add(i)
                        step(frames_of[i])
            if all(proc.poll() is not None for proc, *_ in procs):
                break
            time.sleep(0.2)
            yield
        for proc, log, _mine, path in procs:
            if proc.returncode != 0:
                log.close()
                tail = path.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
                raise DatabaseError(f"a build worker failed (exit {proc.returncode}): {tail[0]}")
    finally:
        # Stop the workers at once (Ctrl-C, an error): their chunks are written atomically, so a worker killed
        # mid-chunk loses only that chunk. One still starting Blender ignores SIGTERM for seconds: then SIGKILL.
        for proc, *_ in procs:
            if proc.poll() is None:
                proc.terminate()
        deadline = time.monotonic() + 0.5
        for proc, log, _mine, _path in procs:
            try:
                proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()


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
                   progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print,
                   jobs: int = 1) -> PoseDatabase:
    return run_to_end(build_steps(config, out, work, force, progress, log, jobs))


def _runs(frames: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the runs of consecutive frame numbers."""
    if len(frames) == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    return np.split(np.arange(len(frames)), breaks)


def assemble(config: BuildConfig, clips: list[Path], plan: Plan, chunks: list[dict], out: Path, digest: str) -> PoseDatabase:
    """The database from the chunks: every run of consecutive kept frames (of a pose or its mirror) is a segment,
    the unit of temporal neighbours."""
    bits, joints2d, fits, seg_sizes = [], [], [], []
    seg_source, seg_mirror, seg_first, seg_build, source_frame = [], [], [], [], []
    for i, chunk in enumerate(chunks):
        for mirrored, prefix in ((False, ""), (True, "mirror_")):
            frames = chunk[prefix + "frames"]
            for run in _runs(frames):
                bits.append(chunk[prefix + "bits"][run].reshape(-1, 160))
                joints2d.append(chunk[prefix + "joints2d"][run].reshape(-1, len(FIT_JOINTS), 2))
                fits.append(chunk[prefix + "fit"][run])
                seg_sizes.append(len(run))
                seg_source.append(i)
                seg_mirror.append(mirrored)
                seg_first.append(int(frames[run[0]]))
                seg_build.append(config.builds.index(plan.builds[i]))
                source_frame.append(frames[run])
    if not seg_sizes:
        raise DatabaseError("the build kept no poses")
    fit = np.concatenate(fits).astype(np.float64)
    angles = FIT_SKELETON.inverse(fit)
    template = load_template()
    views = np.array(config.views(), dtype=np.float32)
    arrays = {
        "bits": np.concatenate(bits),
        "joints2d": np.concatenate(joints2d),
        "pose_root_position": angles.root_position, "pose_root_rotation": angles.root_rotation,
        "pose_swing": angles.swing, "pose_lengths": angles.lengths,
        "fit_positions": fit,
        "clip_of_pose": np.repeat(np.arange(len(seg_sizes)), seg_sizes),
        "frame_of_pose": np.concatenate([np.arange(n) for n in seg_sizes]),
        "clip_first_pose": np.cumsum([0] + seg_sizes[:-1]),
        "clip_n_poses": np.array(seg_sizes),
        "segment_source": np.array(seg_source, np.int32), "segment_mirrored": np.array(seg_mirror, bool),
        "segment_first_frame": np.array(seg_first, np.int32), "segment_build": np.array(seg_build, np.int32),
        "source_frame_of_pose": np.concatenate(source_frame).astype(np.int32),
        "view_azimuth": views[:, 0], "view_elevation": views[:, 1],
        "template_vertices": template.vertices.astype(np.float32),
        "template_triangles": template.triangles,
        "template_weights": template.weights,
        "template_heads": template.heads, "template_tails": template.tails,
        "template_fit_lengths": FIT_SKELETON.segment_lengths(
            template_joints(template, np.tile(np.eye(3), (1, len(template.heads), 1, 1)), template.heads[None]))[0],
    }
    if len(arrays["bits"]) >= INDEX_MIN_ENTRIES:
        arrays.update(build_index(arrays["bits"]))
    header = {**config.describe(), "config_hash": digest, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
              "clips": [s["name"] for s in config.sources], "build_names": list(config.builds),
              "donors": {config.sources[i]["name"]: d for i, d in enumerate(plan.donors) if d},
              "fit_joints": list(FIT_JOINTS),
              "view_camera": {"distance_m": config.distance_m, "focal_px": config.focal_px,
                              "width": config.render_size, "height": config.render_size,
                              "note": "camera at the pelvis + distance * (cos e cos a, cos e sin a, sin e), looking at the pelvis"},
              "segments": "clip_of_pose indexes segments (runs of consecutive kept frames); segment_source names "
                          "their clip in 'clips', segment_mirrored marks a mirrored motion"}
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
    builds = tuple(header.get("build_names") or ("average",))
    config = BuildConfig(clips=[], fps=header["fps"], azimuths=azimuths, elevations=elevations,
                         distance_m=header["distance_m"], render_size=header["render_size"], builds=builds,
                         decimate=header.get("decimate", 1.0))
    config.field_m = config.render_size * config.distance_m / header["focal_px"]
    if config.views() != [tuple(map(float, v)) for v in views]:
        raise DatabaseError("this database's views are not an azimuth x elevation grid; cannot render poses for it")
    return config


def append_steps(db_path: Path, sequences: list[tuple[str, np.ndarray]], source_sha256: str = "",
                 progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print):
    """Add fitted pose sequences (name, (F, 15, 3) capture-format joints) to a database, as new clips.

    The template is posed from each fit (:func:`~addon.core.database.template.pose_from_fit`) on the database's
    average build and rendered with the database's own views. The database keeps its ``config_hash``, so
    rebuilding it from the same clips does not lose what was added.
    """
    from ..core.database.template import pose_from_fit

    db = PoseDatabase.load(db_path)
    config = config_from_header(db.header)
    build = "average" if "average" in config.builds else config.builds[0]
    total = sum(len(seq) for _name, seq in sequences)
    done = [0]

    def step(n):
        done[0] += n
        if progress:
            progress(done[0], total)

    engines = Engines(config)
    new = []
    try:
        for name, fit in sequences:
            delta, positions = pose_from_fit(engines.template, fit)
            motion = Motion(name, None, build, delta, positions, None, template_joints(engines.template, delta, positions))
            everything = np.ones(len(fit), bool)
            chunk = yield from motion_steps(engines, config, motion, everything, ~everything, step)
            new.append((name, chunk))
    finally:
        engines.close()
    arrays = {k: np.array(v) for k, v in db.arrays.items()}  # copies: the memory-mapped files are replaced below
    n_segments = len(arrays["clip_n_poses"])
    n_sources = len(db.header.get("clips", []))
    fit = np.concatenate([arrays["fit_positions"]] + [c["fit"] for _n, c in new]).astype(np.float64)
    angles = FIT_SKELETON.inverse(fit)
    sizes = [len(c["fit"]) for _n, c in new]
    arrays.update({
        "bits": np.concatenate([arrays["bits"]] + [c["bits"].reshape(-1, 160) for _n, c in new]),
        "joints2d": np.concatenate([arrays["joints2d"]] + [c["joints2d"].reshape(-1, len(FIT_JOINTS), 2) for _n, c in new]),
        "fit_positions": fit,
        "pose_root_position": angles.root_position, "pose_root_rotation": angles.root_rotation,
        "pose_swing": angles.swing, "pose_lengths": angles.lengths,
        "clip_of_pose": np.concatenate([arrays["clip_of_pose"]] + [np.full(s, n_segments + i) for i, s in enumerate(sizes)]),
        "frame_of_pose": np.concatenate([arrays["frame_of_pose"]] + [np.arange(s) for s in sizes]),
        "clip_first_pose": np.concatenate([arrays["clip_first_pose"], len(arrays["clip_of_pose"]) + np.cumsum([0] + sizes[:-1])]),
        "clip_n_poses": np.concatenate([arrays["clip_n_poses"], sizes]),
    })
    segment_arrays = {"segment_source": n_sources + np.arange(len(sizes)), "segment_mirrored": np.zeros(len(sizes), bool),
                      "segment_first_frame": np.zeros(len(sizes)), "segment_build": np.full(len(sizes), config.builds.index(build))}
    for key, extra in segment_arrays.items():
        if key in arrays:
            arrays[key] = np.concatenate([arrays[key], extra.astype(arrays[key].dtype)])
    if "source_frame_of_pose" in arrays:
        arrays["source_frame_of_pose"] = np.concatenate([arrays["source_frame_of_pose"]] + [np.arange(s) for s in sizes]).astype(np.int32)
    for name in INDEX_ARRAYS:  # the new entries need a new index
        arrays.pop(name, None)
    if len(arrays["bits"]) >= INDEX_MIN_ENTRIES:
        arrays.update(build_index(arrays["bits"]))
    header = {k: v for k, v in db.header.items() if k not in ("arrays", "counts", "format", "version", "grid")}
    header["clips"] = list(header.get("clips", [])) + [n for n, _c in new]
    header["appended"] = list(header.get("appended", [])) + [
        {"name": n, "poses": len(c["fit"]), "sha256": source_sha256, "added": time.strftime("%Y-%m-%dT%H:%M:%S")} for n, c in new]
    del db  # release the memory maps before the folder is replaced
    result = save_database(db_path, header, arrays)
    write_contact_sheet(result, Path(db_path) / "contact_sheet.png")
    log(f"{db_path}: added {sum(sizes)} poses in {len(sizes)} clip(s), now {result.n_entries} entries")
    return result


def result_sequences(result_path: Path, players: list[str] | None = None) -> list[tuple[str, np.ndarray]]:
    """The fitted pose sequences of a result.json: one per player and run of consecutive frames."""
    from ..core.results.joints import read_joints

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
