"""Running the estimation stages over a capture and writing ``result.json``.

The stages: "initial" (section IV-B), "consistency" (IV-C, its joints
stored as stage "consistent") and "optimise" (V, stored as "final"). Each stage's joints are kept under
``stages`` in the result; the top-level ``players`` hold the latest stage, as
the spec's readers expect.
"""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from ..capture.format import Capture
from ..database.format import PoseDatabase
from ..errors import SpacetimeError
from .initial import InitialResult, InitialSettings, estimate_initial, observe
from ..results.joints import JointsFile, PlayerTrack, write_joints
from .matching import Matcher

STAGES = ("initial", "consistency", "optimise")
STORED_AS = {"initial": "initial", "consistency": "consistent", "optimise": "final"}


def check_stages(stages: list[str]) -> list[str]:
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise SpacetimeError(f"unknown stage(s) {', '.join(unknown)}: choose from {', '.join(STAGES)}")
    if "consistency" in stages and "initial" not in stages:
        raise SpacetimeError("the consistency stage needs the initial stage: --stages initial,consistency")
    if "optimise" in stages and "initial" not in stages:
        raise SpacetimeError("the optimisation needs the initial stage: --stages initial,consistency,optimise")
    return stages


def estimate(capture: Capture, db: PoseDatabase, players: list[int] | None = None, stages=("initial",),
             initial: InitialSettings | None = None, progress: Callable[[int, int, str], None] | None = None,
             evidence: str = "temporal", optimise_settings=None, lambdas=None, consistency_weights=None,
             matcher: Matcher | None = None, warnings: list | None = None) -> dict:
    """{player id: {stage: result}} for the chosen players (default: every listed player).

    A player no two cameras see in any frame is left out of the result and named in ``warnings``.
    ``progress(done, total, note)`` (e.g. a TextProgress) hears of every stage and optimisation iteration.
    """
    check_stages(list(stages))
    ids = players or [p.id for p in capture.players]
    for pid in ids:
        capture.player(pid)  # a clear error for an unknown player
    if not ids:
        raise SpacetimeError(f"{capture.root} lists no players; pass --players")
    if len(capture.cameras) < 2:
        raise SpacetimeError(f"{capture.root} has {len(capture.cameras)} camera: a 3D pose needs at least two")
    warnings = warnings if warnings is not None else []
    matcher = matcher or Matcher(db)
    # progress in units of work, so that a long fit says how far each player is, terminal or not: reading the
    # masks, then per player the initial stage, the consistency stage and each optimisation iteration
    iterations = (optimise_settings.iterations if optimise_settings is not None else _default_optimise().iterations) \
        if "optimise" in stages else 0
    per_player = 1 + ("consistency" in stages) + iterations
    total = 1 + per_player * len(ids)
    done = 0

    def report(units: int, note: str) -> None:
        nonlocal done
        done += units
        if progress:
            progress(done, total, note)

    report(0, f"reading the masks of {len(ids)} player(s) in {len(capture.cameras)} cameras")
    started = time.perf_counter()
    observations = observe(capture, ids)
    observe_each = (time.perf_counter() - started) / len(ids)  # the masks are read once for all players
    from .consistency import PosePrior

    template = None
    prior = PosePrior.from_database(db)
    if "consistency" in stages:
        from ..database.template import template_from_database

        template = template_from_database(db)
    report(1, f"player {ids[0]}: initial poses")
    out = {}
    for k, pid in enumerate(ids):
        who = f"player {pid} ({k + 1} of {len(ids)})"
        init = estimate_initial(capture, db, pid, initial, observations, matcher, prior)
        init.timings["observe_s"] = observe_each
        report(1, f"{who}: initial poses of {len(init.frames)} frames done")
        if len(init.frames) == 0:
            warnings.append(f"player {pid} is not seen by two cameras in any frame of {capture.root}: not fitted")
            report(per_player - 1, f"{who}: not fitted")
            continue
        check_in_front(capture, init)
        out[str(pid)] = {"initial": init}
        if "consistency" in stages:
            out[str(pid)]["consistency"] = run_consistency(capture, init, template, prior, evidence, lambdas,
                                                           consistency_weights)
            report(1, f"{who}: consistency done")
        if "optimise" in stages:
            start = out[str(pid)].get("consistency", init)
            ran = 0

            def on_iteration(i: int) -> None:
                nonlocal ran
                ran = i
                report(1, f"{who}: optimisation iteration {i} of {iterations}")

            out[str(pid)]["optimise"] = run_optimise(capture, db, pid, init, start.positions, optimise_settings,
                                                     shifts=chosen_shifts(init, start), errors=chosen_errors(init, start),
                                                     on_iteration=on_iteration)
            if ran < iterations:  # a converged optimisation stops early: the rest of its units at once
                report(iterations - ran, f"{who}: optimised after {ran} iterations")
    return out


def check_in_front(capture: Capture, init: InitialResult) -> None:
    """A calibration that puts the fitted player behind a camera that sees it is wrong (a flipped R, a sign of t)."""
    import numpy as np

    pelvis = init.positions[:, 0]
    for c, name in enumerate(init.cameras):
        seen = init.entries[:, c] >= 0
        if not seen.any():
            continue
        _uv, depth = capture.camera(name).project_with_depth(pelvis[seen])
        if np.median(depth) <= 0:
            raise SpacetimeError(f"camera {name!r} of {capture.root}: player {init.player} lies behind it, so its "
                                 f"R and t cannot be right (R maps world to camera, x right, y down, z forward)")


def chosen_shifts(init: InitialResult, consistent=None):
    """The camera shifts of the combination each frame ended with (the consistency stage may pick another one)."""
    import numpy as np

    chosen = getattr(consistent, "chosen", None)
    if chosen is None or init.candidate_shifts is None or len(chosen) != len(init.frames):
        return init.shifts
    return init.candidate_shifts[np.arange(len(chosen)), chosen]


def chosen_errors(init: InitialResult, consistent=None):
    """E_t of the combination each frame ended with."""
    import numpy as np

    chosen = getattr(consistent, "chosen", None)
    if chosen is None or init.candidate_error is None or len(chosen) != len(init.frames):
        return init.error
    return init.candidate_error[np.arange(len(chosen)), chosen]


def run_optimise(capture: Capture, db: PoseDatabase, player: int, init: InitialResult, positions, settings=None,
                 lengths=None, shifts=None, errors=None, on_iteration=None):
    import numpy as np

    from .optimise import optimise, prepare_views

    if len(init.frames) == 0:
        raise SpacetimeError(f"player {player} was not fitted in any frame: nothing to optimise")
    settings = settings or _default_optimise()
    if lengths is not None:  # a segment of a fitted sequence keeps the sequence's lengths (one armature fits all)
        from dataclasses import replace

        settings = replace(settings, lengths=False)
    views = prepare_views(capture, player, init.frames, init.entries >= 0, settings.cell_stride)
    return optimise(init.frames, positions, init.shifts if shifts is None else shifts, views,
                    np.asarray(db.pose_swing)[:, 1:], settings, lengths, errors=errors, fps=capture.fps,
                    on_iteration=on_iteration)


def _default_optimise():
    from .optimise import OptimiseSettings

    return OptimiseSettings()


def run_consistency(capture: Capture, init: InitialResult, template, prior, evidence: str = "temporal", lambdas=None,
                    weights=None):
    from .consistency import make_consistent

    started = time.perf_counter()
    has_footage = any(capture.footage_kind(name) for name in init.cameras)
    footage = (lambda c, frame: capture.read_footage(init.cameras[c], frame)) if has_footage else None
    result = make_consistent(init.frames, init.positions, init.error, [capture.camera(n) for n in init.cameras],
                             init.shifts, init.entries >= 0, template, prior, footage, evidence=evidence,
                             candidates=init.candidates, candidate_error=init.candidate_error, weights=weights,
                             fps=capture.fps, **({"lambda_db": lambdas[0], "lambda_t": lambdas[1]} if lambdas else {}))
    result.energies["seconds"] = round(time.perf_counter() - started, 3)
    return result


def to_joints_file(results: dict, settings: InitialSettings, database: Path, seconds: float, fps: float | None = None) -> JointsFile:
    import numpy as np

    players, stages = {}, {}
    latest_name = "initial"
    for pid, by_stage in results.items():
        latest_name = [s for s in STAGES if s in by_stage][-1]
        latest = by_stage[latest_name]
        for name, res in by_stage.items():
            if not np.all(np.isfinite(res.positions)) or np.abs(res.positions).max(initial=0.0) > 1e5:
                raise SpacetimeError(f"player {pid}: the {name} stage diverged (joints not finite or km away): "
                                     f"check the capture's calibration; nothing was written")
        extra = {STORED_AS[name]: res.extra() for name, res in by_stage.items()}
        players[pid] = PlayerTrack(latest.frames, latest.positions, extra=extra)
        for name, res in by_stage.items():
            stages.setdefault(STORED_AS[name], {})[pid] = {"frames": res.frames.tolist(),
                                                           "positions": res.positions.round(6).tolist()}
    timings = {pid: by_stage["initial"].timings for pid, by_stage in results.items()}
    return JointsFile(players, extra={"fps": fps, "stage": STORED_AS[latest_name], "stages": stages, "settings": {"initial": asdict(settings)},
                                      "database": str(database), "timings": {"total_s": round(seconds, 3), "players": timings}})


def _one_player(args):
    capture_path, database, pid, stages, settings, evidence, optimise_settings, consistency_weights = args
    capture = Capture.open(capture_path)
    warnings = []
    fitted = estimate(capture, PoseDatabase.load(database, verify=False), [pid], stages, settings, None, evidence,
                      optimise_settings, consistency_weights=consistency_weights, warnings=warnings)
    return fitted, warnings


def run(capture_path: Path, out: Path, database: Path, players=None, stages=("initial",),
        settings: InitialSettings | None = None, progress=None, evidence: str = "temporal",
        optimise_settings=None, jobs: int = 1, consistency_weights=None, warn: Callable[[str], None] | None = None) -> JointsFile:
    """Fit the players and write result.json (atomically). ``jobs`` > 1 fits players in that many processes
    (players are independent; the paper ran one thread per player). Players that cannot be fitted are named through
    ``warn`` and in the result's ``warnings``; when no player can be, nothing is written and SpacetimeError says why."""
    started = time.perf_counter()
    settings = settings or InitialSettings()
    check_stages(list(stages))
    capture = Capture.open(capture_path)
    db = PoseDatabase.load(database)
    if evidence not in ("flow", "temporal"):
        raise SpacetimeError(f"--evidence must be flow or temporal, not {evidence!r}")
    ids = players or [p.id for p in capture.players]
    if jobs > 1 and len(ids) > 1:
        from concurrent.futures import ProcessPoolExecutor

        for pid in ids:
            capture.player(pid)  # clear errors before any process starts
        results, warnings = {}, []
        tasks = [(capture_path, database, pid, tuple(stages), settings, evidence, optimise_settings, consistency_weights)
                 for pid in ids]
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(ids)))
        try:
            for k, (part, part_warnings) in enumerate(pool.map(_one_player, tasks)):
                results.update(part)
                warnings += part_warnings
                if progress:
                    progress(k + 1, len(ids), f"{k + 1} of {len(ids)} players fitted")
        except BaseException:
            # Ctrl-C (or a failed player) stops the workers now: leaving the pool's block normally would wait
            # for every running fit to finish first
            for process in list(getattr(pool, "_processes", {}).values()):
                process.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    else:
        warnings = []
        results = estimate(capture, db, players, stages, settings, progress, evidence, optimise_settings,
                           consistency_weights=consistency_weights, warnings=warnings)
    if not results:
        raise SpacetimeError(f"{capture.root}: no player is seen by two cameras in any frame, so nothing can be fitted "
                             f"and {out} was not written (`check --deep` lists where each player appears)")
    for line in warnings:
        if warn:
            warn(line)
    joints = to_joints_file(results, settings, database, time.perf_counter() - started, capture.fps)
    if warnings:
        joints.extra["warnings"] = warnings
    write_joints(out, joints)
    return joints
