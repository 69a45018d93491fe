"""The pose database: one versioned folder of memory-mappable arrays plus a JSON header.

Layout of ``<name>.stpdb/``::

    header.json           format, version, builder version, sources (sha256), fps, views, grid,
                          skeleton, counts, and per array its dtype, shape and CRC-32
    bits.npy              (E, 160) uint8   bit-packed 40x32 silhouettes
    joints2d.npy          (E, 15, 2) f32   2D joints in grid coordinates
    pose_*.npy            per pose (P): angle space (root_position, root_rotation, swing, lengths)
    fit_positions.npy     (P, 15, 3) f32   the template's capture-format joints, clip world
    clip_of_pose.npy, frame_of_pose.npy, clip_first_pose.npy, clip_n_poses.npy
    view_azimuth.npy, view_elevation.npy   (V,) degrees
    template_*.npy        the rest template (vertices, triangles, weights, heads) for run-time rendering

Entries are pose-major: entry ``e = pose * V + view``. Poses of one clip are
consecutive, one database frame apart, so "same clip, same view, k frames
later" is ``e + k * V`` when ``frame + k`` stays inside the clip: constant time.
Arrays are memory-mapped on load, so 1M entries (about 280 MB) open at once.
"""
from __future__ import annotations

import json
import os
import shutil
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import atomic
from ..errors import DatabaseError
from .silhouette import GRID_H, GRID_W, PACKED_BYTES
from ..skeleton import FIT_JOINTS, AnglePose

DB_FORMAT = "spacetime-posedb"
DB_VERSION = 1


def user_data_dir() -> Path:
    """The add-on's per-user data folder, which no uninstall touches: $SPACETIME_POSE_DATA, else the platform's
    (Linux $XDG_DATA_HOME or ~/.local/share, macOS ~/Library/Application Support, Windows %LOCALAPPDATA%)."""
    import sys

    if os.environ.get("SPACETIME_POSE_DATA"):
        return Path(os.environ["SPACETIME_POSE_DATA"])
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Application Support"
    else:
        base = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share")
    return base / "spacetime-pose"


def _default_database() -> Path:
    """A repository checkout keeps its database in .cache (`make database`); an installed add-on in the user data
    folder, where uninstalling or updating the extension leaves it."""
    repo = Path(__file__).resolve().parents[3]  # addon/core/database/format.py
    if (repo / "database_builder").is_dir() and (repo / "Makefile").is_file():
        return repo / ".cache" / "databases" / "default.stpdb"
    return user_data_dir() / "databases" / "default.stpdb"


DEFAULT_DATABASE = _default_database()

REQUIRED_ARRAYS = {
    "bits": np.uint8, "joints2d": np.float32,
    "pose_root_position": np.float32, "pose_root_rotation": np.float32, "pose_swing": np.float32, "pose_lengths": np.float32,
    "fit_positions": np.float32, "clip_of_pose": np.int32, "frame_of_pose": np.int32,
    "clip_first_pose": np.int32, "clip_n_poses": np.int32, "view_azimuth": np.float32, "view_elevation": np.float32,
}


def _crc32(path: Path, chunk: int = 1 << 24) -> int:
    crc = 0
    with open(path, "rb") as f:
        while True:
            block = f.read(chunk)
            if not block:
                return crc
            crc = zlib.crc32(block, crc)


@dataclass
class PoseDatabase:
    path: Path
    header: dict
    arrays: dict

    # -- sizes ---------------------------------------------------------------- #
    @property
    def n_views(self) -> int:
        return len(self.arrays["view_azimuth"])

    @property
    def n_poses(self) -> int:
        return len(self.arrays["clip_of_pose"])

    @property
    def n_entries(self) -> int:
        return len(self.arrays["bits"])

    def __len__(self) -> int:
        return self.n_entries

    def __getattr__(self, name):
        arrays = self.__dict__.get("arrays", {})
        if name in arrays:
            return arrays[name]
        raise AttributeError(name)

    # -- indexing ------------------------------------------------------------- #
    def entry(self, pose: np.ndarray | int, view: np.ndarray | int):
        return np.asarray(pose) * self.n_views + np.asarray(view)

    def pose_of(self, entry):
        return np.asarray(entry) // self.n_views

    def view_of(self, entry):
        return np.asarray(entry) % self.n_views

    def neighbour(self, entry, k: int):
        """The entry of the same clip and view ``k`` frames later (earlier if k < 0), or -1 if absent."""
        entry = np.asarray(entry)
        pose = entry // self.n_views
        clip = self.arrays["clip_of_pose"][pose]
        frame = self.arrays["frame_of_pose"][pose] + k
        inside = (frame >= 0) & (frame < self.arrays["clip_n_poses"][clip])
        return np.where(inside, entry + k * self.n_views, -1)

    def angle_poses(self, poses=None) -> AnglePose:
        sel = slice(None) if poses is None else poses
        a = self.arrays
        return AnglePose(np.asarray(a["pose_root_position"][sel], np.float64), np.asarray(a["pose_root_rotation"][sel], np.float64),
                         np.asarray(a["pose_swing"][sel], np.float64), np.asarray(a["pose_lengths"][sel], np.float64))

    # -- I/O ------------------------------------------------------------------ #
    @classmethod
    def load(cls, path: str | os.PathLike, verify: bool = True, mmap: bool = True) -> "PoseDatabase":
        path = Path(path)
        header_path = path / "header.json"
        if not header_path.is_file():
            raise DatabaseError(f"{path} is not a pose database (no header.json); build one (Database panel > Build, or `make database` in a checkout)")
        header = atomic.read_json(header_path, DatabaseError, problem="is corrupt")
        if not isinstance(header, dict):
            raise DatabaseError(f"{header_path} is corrupt: it must hold a JSON object")
        if header.get("format") != DB_FORMAT:
            raise DatabaseError(f"{path} is not a pose database (format {header.get('format')!r})")
        version = header.get("version")
        if type(version) is not int or version != DB_VERSION:  # "1" is not 1: say which it is
            raise DatabaseError(f"{path} is pose database version {version!r}, this add-on reads version "
                                f"{DB_VERSION}: rebuild it (Database panel, or `make database`)")
        if header.get("grid") != [GRID_H, GRID_W]:
            raise DatabaseError(f"{path} uses a {header.get('grid')} grid, expected {[GRID_H, GRID_W]}")
        fps = header.get("fps", 25.0)
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not np.isfinite(fps) or not 1 <= fps <= 1000:
            raise DatabaseError(f"{header_path} is corrupt: fps {fps!r} is not a frame rate")
        listed = header.get("arrays")
        if not isinstance(listed, dict) or not all(
                isinstance(m, dict) and isinstance(m.get("crc32"), int) and isinstance(m.get("shape"), list)
                and isinstance(m.get("dtype"), str) for m in listed.values()):
            raise DatabaseError(f"{header_path} is corrupt: 'arrays' must map each array to its dtype, shape and crc32")
        arrays = {}
        for name, meta in listed.items():
            if not isinstance(name, str) or not name.replace("_", "").isalnum():
                raise DatabaseError(f"{header_path} is corrupt: array name {name!r}")
            file = path / f"{name}.npy"
            if not file.is_file():
                raise DatabaseError(f"{path} is incomplete: {file.name} is missing")
            if verify and _crc32(file) != meta["crc32"]:
                raise DatabaseError(f"{path} is corrupt: {file.name} does not match its checksum; rebuild it")
            try:
                arr = np.load(file, mmap_mode="r" if mmap else None, allow_pickle=False)
            except (ValueError, OSError, EOFError) as exc:
                raise DatabaseError(f"{path} is corrupt: cannot read {file.name} ({exc})") from None
            if list(arr.shape) != meta["shape"] or str(arr.dtype) != meta["dtype"]:
                raise DatabaseError(f"{path} is corrupt: {file.name} is {arr.dtype}{list(arr.shape)}, "
                                    f"the header says {meta['dtype']}{meta['shape']}")
            arrays[name] = arr
        missing = [n for n in REQUIRED_ARRAYS if n not in arrays]
        if missing:
            raise DatabaseError(f"{path} is incomplete: no {', '.join(missing)}")
        db = cls(path, header, arrays)
        db._check_consistency()
        return db

    def _check_consistency(self) -> None:
        a = self.arrays
        P, V = self.n_poses, self.n_views
        problems = []
        if a["bits"].shape != (P * V, PACKED_BYTES):
            problems.append(f"bits {a['bits'].shape} for {P} poses x {V} views")
        if a["joints2d"].shape != (P * V, len(FIT_JOINTS), 2):
            problems.append(f"joints2d {a['joints2d'].shape}")
        n_clips = len(a["clip_n_poses"])
        if int(np.sum(a["clip_n_poses"])) != P:
            problems.append("clip sizes do not add up to the poses")
        elif P and (int(a["clip_of_pose"].min()) < 0 or int(a["clip_of_pose"].max()) >= n_clips):
            problems.append("clip_of_pose names clips that do not exist")
        elif P and np.any((a["frame_of_pose"] < 0) | (a["frame_of_pose"] >= a["clip_n_poses"][a["clip_of_pose"]])):
            problems.append("frame_of_pose lies outside its clip")
        elif not np.array_equal(np.asarray(a["clip_first_pose"]), np.concatenate([[0], np.cumsum(a["clip_n_poses"])[:-1]])
                                if n_clips else np.zeros(0)):
            problems.append("clip_first_pose does not match the clip sizes")
        for name in ("view_azimuth", "view_elevation", "pose_lengths", "pose_swing", "pose_root_rotation",
                     "pose_root_position", "fit_positions"):
            if not np.all(np.isfinite(a[name])):
                problems.append(f"{name} holds numbers that are not finite")
        if P * V and not np.isfinite(np.asarray(a["joints2d"][:: max(1, (P * V) // 4096)])).all():
            problems.append("joints2d holds numbers that are not finite")
        if problems:
            raise DatabaseError(f"{self.path} is inconsistent: {'; '.join(problems)}")


def save_database(path: str | os.PathLike, header: dict, arrays: dict) -> PoseDatabase:
    """Write a database atomically: into ``<path>.partial`` then renamed; an existing one is kept as ``.previous``."""
    path = Path(path)
    missing = [n for n in REQUIRED_ARRAYS if n not in arrays]
    if missing:
        raise DatabaseError(f"cannot save a database without {', '.join(missing)}")
    staging = path.with_name(path.name + ".partial")
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    meta = {}
    for name, arr in arrays.items():
        arr = np.ascontiguousarray(arr, dtype=REQUIRED_ARRAYS.get(name, np.asarray(arr).dtype))
        file = staging / f"{name}.npy"
        np.save(file, arr, allow_pickle=False)
        meta[name] = {"dtype": str(arr.dtype), "shape": list(arr.shape), "crc32": _crc32(file)}
    header = {**header, "format": DB_FORMAT, "version": DB_VERSION, "grid": [GRID_H, GRID_W], "arrays": meta,
              "counts": {"poses": int(len(arrays["clip_of_pose"])), "views": int(len(arrays["view_azimuth"])),
                         "entries": int(len(arrays["bits"]))}}
    (staging / "header.json").write_text(json.dumps(header, indent=1) + "\n", encoding="utf-8")
    if path.exists():
        backup = path.with_name(path.name + ".previous")
        if backup.exists():
            shutil.rmtree(backup)
        os.replace(path, backup)
    os.replace(staging, path)
    return PoseDatabase.load(path)
