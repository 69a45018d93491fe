"""Running the estimation stages over a capture and writing ``result.json``.

The stages so far: "initial" (section IV-B). Each stage's joints are kept
under ``stages`` in the result; the top-level ``players`` hold the latest
stage, as the spec's readers expect.
"""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from .capture import Capture
from .database import PoseDatabase
from .errors import SpacetimeError
from .initial import InitialResult, InitialSettings, estimate_initial, observe
from .joints import JointsFile, PlayerTrack, write_joints
from .matching import Matcher

STAGES = ("initial",)
PLANNED_STAGES = ("consistency", "optimise")


def check_stages(stages: list[str]) -> list[str]:
    unknown = [s for s in stages if s not in STAGES + PLANNED_STAGES]
    if unknown:
        raise SpacetimeError(f"unknown stage(s) {', '.join(unknown)}: choose from {', '.join(STAGES + PLANNED_STAGES)}")
    missing = [s for s in stages if s in PLANNED_STAGES]
    if missing:
        raise SpacetimeError(f"stage(s) {', '.join(missing)} are not built yet; run --stages initial")
    return stages


def estimate(capture: Capture, db: PoseDatabase, players: list[int] | None = None, stages=("initial",),
             initial: InitialSettings | None = None, progress: Callable[[int, int], None] | None = None) -> dict:
    """{player id: {stage: result}} for the chosen players (default: every listed player)."""
    check_stages(list(stages))
    ids = players or [p.id for p in capture.players]
    for pid in ids:
        capture.player(pid)  # a clear error for an unknown player
    if not ids:
        raise SpacetimeError(f"{capture.root} lists no players; pass --players")
    matcher = Matcher(db)
    observations = observe(capture, ids)
    out = {}
    for k, pid in enumerate(ids):
        out[str(pid)] = {"initial": estimate_initial(capture, db, pid, initial, observations, matcher)}
        if progress:
            progress(k + 1, len(ids))
    return out


def to_joints_file(results: dict, settings: InitialSettings, database: Path, seconds: float) -> JointsFile:
    players, stages = {}, {}
    for pid, by_stage in results.items():
        latest_name = [s for s in STAGES if s in by_stage][-1]
        latest: InitialResult = by_stage[latest_name]
        players[pid] = PlayerTrack(latest.frames, latest.positions, extra={"initial": by_stage["initial"].extra()})
        for name, res in by_stage.items():
            stages.setdefault(name, {})[pid] = {"frames": res.frames.tolist(),
                                                "positions": res.positions.round(6).tolist()}
    timings = {pid: by_stage["initial"].timings for pid, by_stage in results.items()}
    return JointsFile(players, extra={"stage": latest_name, "stages": stages, "settings": {"initial": asdict(settings)},
                                      "database": str(database), "timings": {"total_s": round(seconds, 3), "players": timings}})


def run(capture_path: Path, out: Path, database: Path, players=None, stages=("initial",),
        settings: InitialSettings | None = None, progress=None) -> JointsFile:
    started = time.perf_counter()
    settings = settings or InitialSettings()
    check_stages(list(stages))
    capture = Capture.open(capture_path)
    db = PoseDatabase.load(database)
    results = estimate(capture, db, players, stages, settings, progress)
    joints = to_joints_file(results, settings, database, time.perf_counter() - started)
    write_joints(out, joints)
    return joints
