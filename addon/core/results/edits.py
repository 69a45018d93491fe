"""Editing stored results: the one-click flip fix, and rerunning later stages from a result without matching again.

Running the stages over a capture lives in :mod:`.pipeline`; this module only reads a result, changes it and
writes it back (the file before a fix is kept beside it).
"""
from __future__ import annotations

import time
from pathlib import Path

from ..capture.format import Capture
from ..database.format import PoseDatabase
from ..errors import SpacetimeError
from ..estimate.initial import InitialResult
from .joints import JointsFile, write_joints
from ..estimate.pipeline import run_consistency, run_optimise, to_joints_file
from ..estimate.settings import EstimateSettings


def flip_in_result(path: Path, player: str, frame: int, arms: bool = False, legs: bool = False) -> Path:
    """The one-click fix on a result file: swap arms and/or legs of one player from ``frame`` to its segment's end.

    Applies to the reported (top-level) joints and to the latest stored stage.
    The file before the fix is kept beside it (``<name>.before-flip-<n>.json``).
    """
    import shutil

    from ..estimate.consistency import flip_from
    from .joints import read_joints

    if not (arms or legs):
        raise SpacetimeError("choose the arms, the legs or both to flip")
    joints = read_joints(path)
    track = joints.players.get(str(player))
    if track is None:
        raise SpacetimeError(f"{path} has no player {player} (it has {', '.join(joints.players) or 'none'})")
    try:
        track.positions = flip_from(track.frames, track.positions, frame, arms, legs)
    except ValueError as exc:
        raise SpacetimeError(f"{path}: player {player}: {exc}") from None
    stage = joints.extra.get("stage")
    stages = joints.extra.get("stages")
    stored = stages.get(stage) if isinstance(stages, dict) and isinstance(stage, str) else None
    stored = stored.get(str(player)) if isinstance(stored, dict) else None
    if isinstance(stored, dict):
        stored["positions"] = track.positions.round(6).tolist()
    fixes = track.extra.get("fixes")
    if not isinstance(fixes, list):
        fixes = track.extra["fixes"] = []
    fixes.append({"frame": int(frame), "arms": bool(arms), "legs": bool(legs)})
    n = 1
    while (backup := path.with_name(f"{path.stem}.before-flip-{n}{path.suffix}")).exists():
        n += 1
    shutil.copy2(path, backup)
    write_joints(path, joints)
    return backup


def _stored_hypothesis_lengths(cams: dict, camera_names: list[str], entries: np.ndarray) -> np.ndarray | None:
    """(F, C, 15) the lengths the cameras' hypotheses implied (InitialResult.hypothesis_lengths), as result.json
    keeps them (-1: camera not used); None when the result has none, or they do not fit its entries (then eq. 4
    starts from the triangulated lengths)."""
    import numpy as np

    try:
        stored = np.stack([np.asarray(cams[n]["hypothesis_lengths"], dtype=np.float64) for n in camera_names], axis=1)
    except (KeyError, TypeError, ValueError, OverflowError):
        return None
    used = entries >= 0
    if stored.shape != entries.shape + (15,) or not np.all(np.isfinite(stored)) \
            or not np.all((stored[used][:, 1:] > 0) & (stored[used][:, 1:] < 5.0)):  # 0: the root's own
        return None
    stored[~used] = np.nan
    return stored


def initial_from_result(joints: JointsFile, player: str, camera_names: list[str]) -> InitialResult:
    """The initial stage of one player as a result file stored it (to rerun later stages without matching again)."""
    import numpy as np

    from ..skeleton import FIT_SKELETON

    stages = joints.extra.get("stages")
    stored = stages.get("initial") if isinstance(stages, dict) else None
    stored = stored.get(str(player)) if isinstance(stored, dict) else None
    info = joints.players[str(player)].extra.get("initial") if str(player) in joints.players else None
    if not isinstance(stored, dict) or not isinstance(info, dict) or not isinstance(info.get("cameras"), dict):
        raise SpacetimeError(f"the result has no stored initial stage for player {player}: run all stages")
    try:
        frames = np.asarray(stored["frames"], dtype=np.int64)
        positions = np.asarray(stored["positions"], dtype=np.float64)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise SpacetimeError(f"the result's stored initial stage of player {player} is damaged ({exc}): run all stages") from None
    if not np.array_equal(frames, joints.players[str(player)].frames):
        raise SpacetimeError(f"player {player}: the result's frames differ from its stored initial stage's "
                             f"(edited by hand?): run all stages")
    cams = info["cameras"]
    if not all(isinstance(cams[n], dict) for n in cams):
        raise SpacetimeError(f"the result's stored initial stage of player {player} is damaged: run all stages")
    missing = [n for n in camera_names if n not in cams]
    if missing:
        raise SpacetimeError(f"the result was fitted without camera(s) {', '.join(missing)} of this capture")
    F, C = len(frames), len(camera_names)
    try:
        entries = np.stack([np.asarray(cams[n]["entries"], dtype=np.int64) for n in camera_names], axis=1)
        shifts = np.stack([np.asarray(cams[n]["shifts"], dtype=np.float64) for n in camera_names], axis=1)
        joints2d = np.stack([np.asarray(cams[n]["joints2d"], dtype=np.float64) for n in camera_names], axis=1)
        error = np.asarray(info["E_t"], dtype=np.float64)
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise SpacetimeError(f"the result's stored initial stage of player {player} is damaged ({exc}): run all stages") from None
    shapes = {"positions": (positions.shape, (F, 15, 3)), "entries": (entries.shape, (F, C)), "shifts": (shifts.shape, (F, C, 2)),
              "joints2d": (joints2d.shape, (F, C, 15, 2)), "E_t": (error.shape, (F,))}
    bad = [k for k, (have, want) in shapes.items() if have != want]
    if not bad and (entries.max(initial=-1) >= 2 ** 40 or np.abs(shifts).max(initial=0.0) > 1e4):
        bad = ["entries or shifts out of range"]
    if bad or not all(np.all(np.isfinite(a)) for a in (positions, shifts, error)):
        raise SpacetimeError(f"the result's stored initial stage of player {player} is inconsistent "
                             f"({', '.join(bad) or 'numbers that are not finite'}): run all stages")
    result = InitialResult(str(player), frames, positions, FIT_SKELETON.inverse(positions), error,
                           list(camera_names), entries, shifts, joints2d)
    result.hypothesis_lengths = _stored_hypothesis_lengths(cams, camera_names, entries)
    stored_cands = info.get("candidates")
    if isinstance(stored_cands, dict):
        try:
            cand = np.asarray(stored_cands["positions"], dtype=np.float64)
            cand_err = np.asarray(stored_cands["E_t"], dtype=np.float64)
            cand_shifts = np.asarray(stored_cands["shifts"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            cand = None
        if cand is not None and cand.ndim == 4 and cand.shape[0] == F and cand.shape[2:] == (15, 3) \
                and cand_err.shape == cand.shape[:2] and cand_shifts.shape == cand.shape[:2] + (len(cams), 2):
            order = [list(cams).index(n) for n in camera_names]
            cand_err = np.where(cand_err < 0, np.inf, cand_err)
            cand[~np.isfinite(cand_err)] = np.nan
            result.candidates, result.candidate_error = cand, cand_err
            result.candidate_shifts = cand_shifts[:, :, order]
    return result


def _with_stored_width(settings, width):
    """A segment rerun keeps the sequence's measured girth, as it keeps its bone lengths (one body for the
    armature); a stored value that is not a girth is ignored and the segment measures its own."""
    from dataclasses import replace

    from ..estimate.optimise import MAX_BODY_WIDTH, MIN_BODY_WIDTH

    valid = isinstance(width, (int, float)) and not isinstance(width, bool) and MIN_BODY_WIDTH <= width <= MAX_BODY_WIDTH
    return replace(settings, body_width=float(width)) if settings.body_width == 0 and valid else settings


def _stored_per_frame(joints: JointsFile, pid: str, key: str, fallback):
    """A per-frame array of the previous result's final stage, or ``fallback`` where it has none of that shape."""
    import numpy as np

    fallback = np.array(fallback, dtype=np.float64)
    final = joints.players[pid].extra.get("final")
    if isinstance(final, dict):
        try:
            stored = np.asarray(final.get(key), dtype=np.float64)
        except (TypeError, ValueError):
            return fallback
        if stored.shape == fallback.shape and np.all(np.isfinite(stored) | np.isnan(fallback)):
            return stored
    return fallback


def resume(capture_path: Path, previous: Path, out: Path, database: Path, settings: EstimateSettings | None = None,
           frames_of: dict | None = None) -> JointsFile:
    """Rerun the later stages of ``settings.stages`` from a stored result: consistency and/or optimisation, without
    matching again (the initial stage is the result's; default settings: the optimisation alone).

    The optimisation starts from the result's reported joints (so a flip fix is kept). ``frames_of`` limits
    it to some frames per player (the segment around a fix); the other frames keep their poses.
    """
    import numpy as np

    from .joints import read_joints

    settings = (settings or EstimateSettings(stages=("optimise",))).validate()
    stages = [s for s in settings.stages if s != "initial"]
    started = time.perf_counter()
    capture = Capture.open(capture_path)
    db = PoseDatabase.load(database)
    joints = read_joints(previous)
    ids = [str(p) for p in (settings.players or list(joints.players))]
    if not ids:
        raise SpacetimeError(f"{previous} holds no player to resume")
    results = {}
    for pid in ids:
        if pid not in joints.players:
            raise SpacetimeError(f"{previous} has no player {pid} (it has {', '.join(joints.players) or 'none'})")
        init = initial_from_result(joints, pid, capture.camera_names)
        if init.entries.max(initial=-1) >= db.n_entries:
            raise SpacetimeError(f"{previous}: player {pid}'s stored database entries are not of {database}: "
                                 f"resume with the database it was fitted with, or run all stages")
        by_stage = {"initial": init}
        start = joints.players[pid].positions
        if "consistency" in stages:
            from ..estimate.consistency import PosePrior
            from ..database.template import template_from_database

            cons = run_consistency(capture, init, settings, template_from_database(db), PosePrior.from_database(db))
            by_stage["consistency"] = cons
            start = cons.positions
        if "optimise" in stages:
            keep = np.ones(len(init.frames), bool)
            if frames_of and pid in frames_of:
                keep = np.isin(init.frames, frames_of[pid])
            sub = InitialResult(pid, init.frames[keep], init.positions[keep], init.angles[keep], init.error[keep],
                                init.cameras, init.entries[keep], init.shifts[keep], init.joints2d[keep])
            stored = joints.players[pid].extra.get("final", {})
            segment = bool(frames_of and pid in frames_of)
            part = run_optimise(capture, db, int(pid), sub, start[keep],
                                _with_stored_width(settings, stored.get("body_width")) if segment else settings,
                                stored.get("bone_lengths") if segment else None)
            merged = start.copy()
            merged[keep] = part.positions
            # per-frame quantities of the rerun frames go into full-length arrays: the frames not rerun keep what
            # the previous result stored (its final shifts and E_s), or the initial stage's shifts
            shifts = _stored_per_frame(joints, pid, "shifts", init.shifts)
            shifts[keep] = part.shifts
            e_s = _stored_per_frame(joints, pid, "E_s", np.full(len(init.frames), np.nan))
            e_s[keep] = part.silhouette_error
            part.frames, part.positions, part.shifts, part.silhouette_error = init.frames, merged, shifts, e_s
            by_stage["optimise"] = part
        results[pid] = by_stage
    fresh = to_joints_file(results, settings, database, time.perf_counter() - started, capture.fps)
    if "settings" in joints.extra:  # the initial stage is the stored one: so are the settings it was fitted with
        fresh.extra["settings"] = joints.extra["settings"]
    for pid, track in joints.players.items():  # players not rerun are kept as they were
        if pid not in fresh.players:
            fresh.players[pid] = track
    write_joints(out, fresh)
    return fresh
