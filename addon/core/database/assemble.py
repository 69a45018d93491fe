"""A pose database's arrays from its segments: the one writer of the layout :mod:`.format` describes.

A segment is a run of consecutive poses of one motion (a clip, its mirror, or fitted poses added later), every pose
rendered from every view; segments are the database's clips, the unit of eq. 1's temporal neighbours.
:func:`database_arrays` lays segments out as the database's arrays (pose-major entries, per-pose angle space and
joints, per-segment source, mirror flag and build, views, template, and the index of a large database). A build
makes its segments from the chunks of its clips (:func:`assemble`); adding fitted poses reads the database back
into segments and appends new ones (:func:`append_chunks`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import atomic
from ..errors import DatabaseError
from ..results.joints import frame_runs
from ..skeleton import FIT_JOINTS, FIT_SKELETON
from .build_plan import BuildConfig, Plan, appended_build, config_from_header
from .format import PoseDatabase, save_database
from .index import INDEX_MIN_ENTRIES, build_index
from .silhouette import PACKED_BYTES, unpack
from .template import load_template, template_arrays


@dataclass
class Segment:
    """A run of consecutive poses of one motion, each pose from every view."""

    bits: np.ndarray  # (n, V, PACKED_BYTES) uint8 bit-packed silhouettes
    joints2d: np.ndarray  # (n, V, 15, 2) float32 2D joints in grid coordinates
    fit: np.ndarray  # (n, 15, 3) float32 capture-format joints
    source: int  # the motion's clip in the header's "clips"
    mirrored: bool  # the clip's left/right mirror
    build: int  # its body build in the header's "build_names"
    source_frames: np.ndarray  # (n,) the poses' frames in the source clip


def database_arrays(segments: list[Segment], views: np.ndarray, template: dict,
                    index_min_entries: int = INDEX_MIN_ENTRIES) -> dict:
    """The arrays of a database holding ``segments`` in order, seen from ``views`` ((V, 2) azimuth, elevation in
    degrees), with the ``template`` arrays (:func:`~.template.template_arrays`); a database of at least
    ``index_min_entries`` entries also gets its index (:func:`~.index.build_index`)."""
    if not segments:
        raise DatabaseError("the build kept no poses")
    sizes = [len(s.fit) for s in segments]
    fit = np.concatenate([s.fit for s in segments]).astype(np.float64)
    angles = FIT_SKELETON.inverse(fit)
    views = np.asarray(views, np.float32)
    arrays = {
        "bits": np.concatenate([s.bits.reshape(-1, PACKED_BYTES) for s in segments]),
        "joints2d": np.concatenate([s.joints2d.reshape(-1, len(FIT_JOINTS), 2) for s in segments]),
        "pose_root_position": angles.root_position, "pose_root_rotation": angles.root_rotation,
        "pose_swing": angles.swing, "pose_lengths": angles.lengths,
        "fit_positions": fit,
        "clip_of_pose": np.repeat(np.arange(len(sizes)), sizes),
        "frame_of_pose": np.concatenate([np.arange(n) for n in sizes]),
        "clip_first_pose": np.cumsum([0] + sizes[:-1]),
        "clip_n_poses": np.array(sizes),
        "segment_source": np.array([s.source for s in segments], np.int32),
        "segment_mirrored": np.array([s.mirrored for s in segments], bool),
        "segment_first_frame": np.array([s.source_frames[0] for s in segments], np.int32),
        "segment_build": np.array([s.build for s in segments], np.int32),
        "source_frame_of_pose": np.concatenate([s.source_frames for s in segments]).astype(np.int32),
        "view_azimuth": views[:, 0], "view_elevation": views[:, 1],
        **template,
    }
    if len(arrays["bits"]) >= index_min_entries:
        arrays.update(build_index(arrays["bits"]))
    return arrays


def chunk_segments(config: BuildConfig, plan: Plan, chunks: list[dict]) -> list[Segment]:
    """The segments of a build: every run of consecutive kept frames of a clip, then of its mirror, clip by clip."""
    segments = []
    for i, chunk in enumerate(chunks):
        for mirrored, prefix in ((False, ""), (True, "mirror_")):
            frames = chunk[prefix + "frames"]
            for run in frame_runs(frames):
                segments.append(Segment(chunk[prefix + "bits"][run], chunk[prefix + "joints2d"][run],
                                        chunk[prefix + "fit"][run], i, mirrored, config.builds.index(plan.builds[i]),
                                        frames[run]))
    return segments


def database_segments(db: PoseDatabase) -> list[Segment]:
    """A database's own segments, read back (those of builder versions before 4, which store no segment arrays,
    are each a whole clip of the source of the same number)."""
    a = db.arrays
    V = db.n_views
    n_clips = len(a["clip_n_poses"])
    source = a.get("segment_source", np.arange(n_clips))
    mirrored = a.get("segment_mirrored", np.zeros(n_clips, bool))
    build = a.get("segment_build", np.zeros(n_clips, np.int32))
    source_frames = a.get("source_frame_of_pose", a["frame_of_pose"])
    segments = []
    for c, (first, n) in enumerate(zip(np.asarray(a["clip_first_pose"]), np.asarray(a["clip_n_poses"]))):
        poses = slice(int(first), int(first + n))
        entries = slice(int(first) * V, int(first + n) * V)
        segments.append(Segment(np.asarray(a["bits"][entries]).reshape(n, V, PACKED_BYTES),
                                np.asarray(a["joints2d"][entries]).reshape(n, V, len(FIT_JOINTS), 2),
                                np.asarray(a["fit_positions"][poses]), int(source[c]), bool(mirrored[c]),
                                int(build[c]), np.asarray(source_frames[poses])))
    return segments


def assemble(config: BuildConfig, plan: Plan, chunks: list[dict], out: Path, digest: str) -> PoseDatabase:
    """The database of a build from its clips' chunks, written to ``out`` with its contact sheet."""
    arrays = database_arrays(chunk_segments(config, plan, chunks), np.array(config.views(), dtype=np.float32),
                             template_arrays(load_template()))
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


def append_chunks(db_path: Path, new: list[tuple[str, dict]], source_sha256: str = "", log=print) -> PoseDatabase:
    """Add rendered fitted poses to a database as new clips, one per ``(name, chunk)`` (its "bits", "joints2d" and
    "fit"), rendered on :func:`~.build_plan.appended_build` with the database's own views. The database keeps its
    ``config_hash``, so rebuilding it from the same clips does not lose what was added."""
    db = PoseDatabase.load(db_path)
    config = config_from_header(db.header)
    build = config.builds.index(appended_build(config))
    n_sources = len(db.header.get("clips", []))
    added = [Segment(c["bits"], c["joints2d"], c["fit"], n_sources + i, False, build, np.arange(len(c["fit"])))
             for i, (_name, c) in enumerate(new)]
    template = {k: np.array(v) for k, v in db.arrays.items() if k.startswith("template_")}
    views = np.stack([np.asarray(db.view_azimuth), np.asarray(db.view_elevation)], axis=1)
    arrays = database_arrays(database_segments(db) + added, views, template)  # copies: the files are replaced below
    header = {k: v for k, v in db.header.items() if k not in ("arrays", "counts", "format", "version", "grid")}
    header["clips"] = list(header.get("clips", [])) + [n for n, _c in new]
    header["appended"] = list(header.get("appended", [])) + [
        {"name": n, "poses": len(c["fit"]), "sha256": source_sha256, "added": time.strftime("%Y-%m-%dT%H:%M:%S")} for n, c in new]
    del db  # release the memory maps before the folder is replaced
    result = save_database(db_path, header, arrays)
    write_contact_sheet(result, Path(db_path) / "contact_sheet.png")
    log(f"{db_path}: added {sum(len(s.fit) for s in added)} poses in {len(added)} clip(s), now {result.n_entries} entries")
    return result


def hold_out(db_path: Path, patterns: list[str], out: Path, log=print) -> PoseDatabase:
    """A copy of a database at ``out`` without the clips whose names match ``patterns`` (``fnmatch``, e.g. ``05_*``),
    nor the Daz clips that were given a held-out subject's proportions: a held-out database in seconds, without
    rendering. It is a little harder than a database built without those clips: the pruning was decided with them
    present, so the near-duplicates of their poses that other clips lost stay lost."""
    import fnmatch
    import hashlib

    if Path(out).resolve() == Path(db_path).resolve():
        raise DatabaseError(f"a held-out copy needs another folder than {db_path}")
    db = PoseDatabase.load(db_path)
    clips = list(db.header.get("clips", []))
    donors = db.header.get("donors", {})
    dropped = {c for c in clips if any(fnmatch.fnmatch(c, pat) for pat in patterns)}
    subjects = {c.split("_")[0] for c in dropped if c not in donors}
    dropped |= {c for c, subject in donors.items() if subject in subjects}
    if not dropped:
        raise DatabaseError(f"{db_path} has no clip matching {' '.join(patterns)}")
    keep = [s for s in database_segments(db) if s.source >= len(clips) or clips[s.source] not in dropped]
    if not keep:
        raise DatabaseError(f"holding out {', '.join(sorted(dropped))} leaves no poses in {db_path}")
    template = {k: np.array(v) for k, v in db.arrays.items() if k.startswith("template_")}
    views = np.stack([np.asarray(db.view_azimuth), np.asarray(db.view_elevation)], axis=1)
    arrays = database_arrays(keep, views, template)
    header = {k: v for k, v in db.header.items() if k not in ("arrays", "counts", "format", "version", "grid")}
    header["held_out"] = {"patterns": list(patterns), "clips": sorted(dropped), "from": str(db_path),
                          "from_config_hash": db.header.get("config_hash", "")}
    # never mistaken for the database it came from (a build compares this hash to decide it is up to date)
    header["config_hash"] = hashlib.sha256((header["held_out"]["from_config_hash"] + " ".join(sorted(dropped))).encode()).hexdigest()
    header["created"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    n_before = db.n_entries
    del db
    result = save_database(Path(out), header, arrays)
    write_contact_sheet(result, Path(out) / "contact_sheet.png")
    log(f"{out}: {result.n_entries} of {n_before} entries, without {len(dropped)} clips ({', '.join(sorted(dropped))})")
    return result


def result_sequences(result_path: Path, players: list[str] | None = None) -> list[tuple[str, np.ndarray]]:
    """The fitted pose sequences of a result.json: one per player and run of consecutive frames."""
    from ..results.joints import read_joints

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


def write_contact_sheet(db: PoseDatabase, path: Path, n: int = 48) -> None:
    """A grid of database silhouettes with their 2D joints, to check at a glance that poses look human."""
    import cv2

    pick = np.linspace(0, db.n_entries - 1, n).astype(int)
    scale = 4
    grey = 160  # the silhouette's grey, so that the joints drawn over it stand out
    tiles = []
    for e in pick:
        img = np.repeat(np.repeat(unpack(db.bits[e]).astype(np.uint8) * grey, scale, 0), scale, 1)
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        for j, (x, y) in enumerate(db.joints2d[e]):
            if np.isfinite(x):
                colour = (255, 255, 0) if FIT_JOINTS[j].startswith("l_") else (255, 0, 255) if FIT_JOINTS[j].startswith("r_") else (0, 255, 255)
                cv2.circle(img, (int(x * scale), int(y * scale)), 2, colour, -1)
        tiles.append(img)
    rows = [np.hstack(tiles[i:i + 12]) for i in range(0, len(tiles), 12)]
    ok, data = cv2.imencode(".png", np.vstack(rows))
    atomic.write_bytes(path, data.tobytes())
