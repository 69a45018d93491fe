"""The joints JSON (``spacetime-joints/1``): ``result.json`` and ``gt.json``.

Unknown keys are kept (at the top level and per player) so that a file read
and written again loses nothing; readers of the format ignore them.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import atomic
from ..errors import CaptureError
from ..skeleton import FIT_JOINTS

JOINTS_FORMAT = "spacetime-joints/1"
MAX_FRAME_NUMBER = 10 ** 9  # as a capture's (capture.MAX_FRAME_NUMBER)
MAX_COORDINATE_M = 1e5  # a joint 100 km from the origin is damage, not a pose
# Player ids name files (player_<id>.bvh, billboard folders): letters, digits, '_', '-' and '.', never a path.
PLAYER_ID_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")


def check_player_id(pid: str, where: str) -> str:
    if not pid or len(pid) > 64 or not set(pid) <= PLAYER_ID_CHARS or pid.strip(".") == "":
        raise CaptureError(f"{where}: player id {pid[:70]!r} is not usable as a file name "
                           "(letters, digits, '_', '-', '.'; at most 64)")
    return pid


def result_fps(joints: "JointsFile", default: float, where: str) -> float:
    """The frame rate a result says it has (``fps``), checked, or ``default`` when it says none."""
    fps = joints.extra.get("fps")
    if fps is None:
        return float(default)
    # the range test first: it is exact for integers of any length, where np.isfinite overflows, and false for NaN
    if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not 1 <= fps <= 1000:
        long_int = isinstance(fps, int) and abs(fps) >= 10 ** 12
        shown = f"an integer of {len(str(abs(fps)))} digits" if long_int else repr(fps)
        raise CaptureError(f"{where}: fps must be a number from 1 to 1000, not {shown[:40]}")
    return float(fps)


@dataclass
class PlayerTrack:
    frames: np.ndarray  # (F,) int, increasing
    positions: np.ndarray  # (F, 15, 3) world metres
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.frames = np.asarray(self.frames, dtype=np.int64).reshape(-1)
        self.positions = np.asarray(self.positions, dtype=np.float64).reshape(len(self.frames), len(FIT_JOINTS), 3)

    def at(self, frame: int) -> np.ndarray | None:
        i = np.searchsorted(self.frames, frame)
        if i < len(self.frames) and self.frames[i] == frame:
            return self.positions[i]
        return None


@dataclass
class JointsFile:
    players: dict[str, PlayerTrack]
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        players = {}
        for pid, track in self.players.items():
            players[str(pid)] = {
                **track.extra,
                "frames": [int(f) for f in track.frames],
                "positions": np.round(track.positions, 6).tolist(),
            }
        return {**self.extra, "format": JOINTS_FORMAT, "joints": list(FIT_JOINTS), "players": players}


def frame_runs(frames: np.ndarray) -> list[slice]:
    """Slices of the runs of consecutive frame numbers: a gap (the player absent, unfitted) splits a track."""
    frames = np.asarray(frames)
    if frames.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    edges = np.concatenate([[0], breaks, [len(frames)]])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def parse_joints(data: dict, where: str = "joints file") -> JointsFile:
    if not isinstance(data, dict):
        raise CaptureError(f"{where}: must hold a JSON object")
    if data.get("format") != JOINTS_FORMAT:
        raise CaptureError(f"{where}: format is {data.get('format')!r}, expected {JOINTS_FORMAT!r}")
    names = data.get("joints")
    if not isinstance(names, list) or sorted(map(str, names)) != sorted(FIT_JOINTS):
        raise CaptureError(f"{where}: 'joints' must list the 15 joints {', '.join(FIT_JOINTS)}")
    order = [names.index(j) for j in FIT_JOINTS]  # any order on disk, canonical order in memory
    players_in = data.get("players")
    if not isinstance(players_in, dict):
        raise CaptureError(f"{where}: 'players' must be an object keyed by player id")
    players = {}
    for pid, entry in players_in.items():
        check_player_id(pid, where)
        pwhere = f"{where}: player {pid}"
        if not isinstance(entry, dict) or "frames" not in entry or "positions" not in entry:
            raise CaptureError(f"{pwhere}: needs 'frames' and 'positions'")
        raw = entry["frames"]
        if not isinstance(raw, list) or not all(isinstance(f, int) and not isinstance(f, bool) for f in raw):
            raise CaptureError(f"{pwhere}: frames must be a list of whole frame numbers")
        if raw and max(abs(f) for f in raw) > MAX_FRAME_NUMBER:
            raise CaptureError(f"{pwhere}: frame numbers must be within +-{MAX_FRAME_NUMBER}")
        try:
            frames = np.asarray(raw, dtype=np.int64).reshape(-1)
            positions = np.asarray(entry["positions"], dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise CaptureError(f"{pwhere}: frames must be integers and positions numbers ({exc})") from None
        if positions.size == 0 and frames.size == 0:
            positions = positions.reshape(0, len(FIT_JOINTS), 3)
        if positions.shape != (len(frames), len(names), 3):
            raise CaptureError(f"{pwhere}: positions must be {len(frames)} x {len(names)} x 3, got {positions.shape}")
        if not np.all(np.isfinite(positions)):
            raise CaptureError(f"{pwhere}: positions must be finite (leave unfitted frames out instead)")
        if positions.size and np.abs(positions).max() > MAX_COORDINATE_M:
            raise CaptureError(f"{pwhere}: positions are metres; a joint {np.abs(positions).max():.3g} m away is not one")
        if np.any(np.diff(frames) <= 0):
            raise CaptureError(f"{pwhere}: frames must be strictly increasing")
        extra = {k: v for k, v in entry.items() if k not in ("frames", "positions")}
        players[str(pid)] = PlayerTrack(frames, positions[:, order], extra)
    extra = {k: v for k, v in data.items() if k not in ("format", "joints", "players")}
    return JointsFile(players, extra)


def read_joints(path: str | os.PathLike) -> JointsFile:
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"joints file {path} does not exist")
    return parse_joints(atomic.read_json(path, CaptureError), where=str(path))


def write_joints(path: str | os.PathLike, joints: JointsFile) -> None:
    atomic.write_json(path, joints.to_dict(), indent=None)
