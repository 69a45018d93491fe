"""What a pose database build renders: its settings, the clips bound to the template, and the poses kept.

:class:`BuildConfig` holds the settings (clips, frame rate, views, body builds, binding, pruning); its digest
decides whether a database is up to date. :func:`plan_build` binds every clip to the template (its own skeleton's
proportions, or the template's), adds the left/right mirror of every motion, and prunes poses that recur
elsewhere (:func:`prune`), keeping a halo of temporal neighbours around every kept pose for eq. 1's window.
Rendering the plan needs Blender (``addon/blender/database_build.py``); everything here is numpy.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from ..capture.camera import Camera, look_at
from ..errors import DatabaseError
from ..skeleton import FIT_JOINTS, FIT_SKELETON
from .bvh import file_checksum, load_clip
from .template import DATA as TEMPLATE_DIR
from .template import load_template, pose_template, rest_alignment, template_joints

ROOT = Path(__file__).resolve().parents[3]  # the extension's (and repository's) root: addon/core/database/build_plan.py
# 2: CMU-convention pelvis and thorax; 3: the Hips bone leans like CMU's lower back; 4: the template bound to each
# clip's own skeleton, mirrored poses, body builds, near-duplicates pruned, 32 views
BUILDER_VERSION = "4"
DEFAULT_CLIPS = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "data" / "mocap").glob("cmu_*/*.bvh"))

# Body builds the silhouettes are rendered on, so that matching tolerates a player who is not the template:
# (width across the bones, inflation along the normals in metres; clothing is part of it).
BUILDS = {"slim": (0.94, 0.006), "average": (1.0, 0.014), "heavy": (1.07, 0.026)}
WINDOW_HALO = 2  # frames kept on both sides of every kept pose, so that eq. 1's window finds its neighbours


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

    @classmethod
    def from_dict(cls, data: dict) -> "BuildConfig":
        """The config of :func:`dataclasses.asdict` after a JSON round trip (a parallel build's job file)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) and k in ("elevations", "builds") else v)
                      for k, v in data.items() if k in names})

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


def resolve_clip(clip: str) -> Path:
    """A clip path of a config: relative ones are relative to the extension's root (where ``data/mocap`` is)."""
    return Path(clip) if Path(clip).is_absolute() else ROOT / clip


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


def appended_build(config: BuildConfig) -> str:
    """The body build fitted poses added to a database are rendered on."""
    return "average" if "average" in config.builds else config.builds[0]


def view_camera(config: BuildConfig, azimuth: float, elevation: float, target: np.ndarray) -> Camera:
    a, e = np.radians(azimuth), np.radians(elevation)
    centre = target + config.distance_m * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at("view", centre, target, config.render_size, config.render_size, config.focal_px)


class ViewRig:
    """The build's views of one pose, all at once: every view looks at the pelvis from the same offset, so a frame's
    cameras are the views' cameras around the origin moved with the pelvis (built once, not 32 cameras a frame)."""

    def __init__(self, config: BuildConfig):
        self.config = config
        self.offsets = np.array([config.distance_m * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
                                 for a, e in np.radians(config.views())])
        origin = [view_camera(config, az, el, np.zeros(3)) for az, el in config.views()]
        self.K = origin[0].K
        self.R = np.stack([c.R for c in origin])  # (V, 3, 3): a view's rotation does not depend on where it looks
        self.width = self.height = config.render_size

    def translations(self, pelvis: np.ndarray) -> np.ndarray:
        """(V, 3) the views' camera translations looking at ``pelvis``, as :func:`view_camera` makes them."""
        centres = np.asarray(pelvis, np.float64) + self.offsets
        return -np.einsum("vij,vj->vi", self.R, centres)

    def project(self, points: np.ndarray, pelvis: np.ndarray) -> np.ndarray:
        """(V, N, 2) pixels of world points (N, 3) in every view looking at ``pelvis`` (pinhole views)."""
        cam = np.einsum("vij,nj->vni", self.R, np.asarray(points, np.float64)) + self.translations(pelvis)[:, None]
        xy = cam[..., :2] / cam[..., 2:]
        K = self.K
        return np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2], K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)


# --------------------------------------------------------------------------- #
# Motions and their poses
# --------------------------------------------------------------------------- #
@dataclass
class Motion:
    """One clip as the database sees it: the source motion on its skeleton, how the template follows it, its joints."""

    name: str
    clip: object  # core.database.bvh.Clip (possibly re-proportioned)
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
    from .bvh import segment_lengths

    donors = {}
    for path in clips:
        if not is_daz(path):
            subject = path.stem.split("_")[0]
            if subject not in donors:
                donors[subject] = segment_lengths(load_clip(path, config.fps).rest_offsets)
    return sorted(donors.items())


def load_motion(config: BuildConfig, path: Path, build: str, template, donor=None) -> Motion:
    """A clip bound to the template (the binding uses the bones only, so any build's template will do)."""
    from ..skeleton import cmu_to_fit
    from .bvh import reproportioned
    from .template import bind_to_skeleton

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


def fitted_motion(name: str, build: str, template, fit: np.ndarray) -> Motion:
    """A fitted pose sequence (F, 15, 3) as a motion: the template posed from the fit's limbs."""
    from .template import pose_from_fit

    delta, positions = pose_from_fit(template, fit)
    return Motion(name, None, build, delta, positions, None, template_joints(template, delta, positions))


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

    def frames(self, i: int) -> int:
        """How many frames of clip ``i`` are rendered (for the pose, its mirror or both)."""
        return int((self.keep[i] | self.keep_mirror[i]).sum())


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
