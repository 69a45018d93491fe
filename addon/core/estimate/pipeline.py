"""Running the estimation stages over a capture and writing ``result.json``.

The stages: "initial" (section IV-B), "consistency" (IV-C, its joints
stored as stage "consistent") and "optimise" (V, stored as "final"). Each stage's joints are kept under
``stages`` in the result; the top-level ``players`` hold the latest stage, as
the spec's readers expect.

:func:`estimate_steps` runs the stages as a generator that yields its progress: :func:`estimate` and :func:`run`
(the command line) drive it to the end, the Blender operator a slice per timer tick. Each stage is one function
(:func:`run_initial`, :func:`run_consistency`, :func:`run_optimise`), which ``resume`` and the chunked run call too.
"""
from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from ..capture.format import Capture
from ..database.format import PoseDatabase
from ..errors import SpacetimeError
from .camera_check import camera_warnings, check_in_front
from .initial import InitialResult, estimate_initial, observe
from ..results.joints import JointsFile, PlayerTrack, write_joints
from .matching import Matcher
from .settings import STAGES, EstimateSettings

STORED_AS = {"initial": "initial", "consistency": "consistent", "optimise": "final"}


def check_stages(stages: list[str]) -> list[str]:
    """The stages, if each has the stages it starts from (their names are checked with the settings)."""
    if "consistency" in stages and "initial" not in stages:
        raise SpacetimeError("the consistency stage needs the initial stage: --stages initial,consistency")
    if "optimise" in stages and "initial" not in stages:
        raise SpacetimeError("the optimisation needs the initial stage: --stages initial,consistency,optimise")
    return stages


def estimate_steps(capture: Capture, db: PoseDatabase, settings: EstimateSettings | None = None, *,
                   matcher: Matcher | None = None, warnings: list | None = None, results: dict | None = None,
                   within: Callable[[int, int, str], None] | None = None):
    """The stages over the chosen players (``settings.players``; default: every listed player), as a generator.

    It yields (done, total, note) after each unit of work: reading the masks, then per player the initial stage,
    the consistency stage and the optimisation, whose iterations are one unit each. Those iterations run inside
    one call, which a generator cannot yield from: ``within(done, total, note)`` hears of them. It returns
    {player id: {stage: result}}; ``results``, when given, is that dict, filled with each player once all its
    stages are done (so a run stopped early keeps the players it finished). A player no two cameras see in any
    frame is left out and named in ``warnings``.
    """
    settings = (settings or EstimateSettings()).validate()
    stages = check_stages(list(settings.stages))
    ids = list(settings.players or [p.id for p in capture.players])
    for pid in ids:
        capture.player(pid)  # a clear error for an unknown player
    if not ids:
        raise SpacetimeError(f"{capture.root} lists no players; pass --players")
    if len(capture.cameras) < 2:
        raise SpacetimeError(f"{capture.root} has {len(capture.cameras)} camera: a 3D pose needs at least two")
    warnings = warnings if warnings is not None else []
    results = results if results is not None else {}
    matcher = matcher or Matcher(db)
    # progress in units of work, so that a long fit says how far each player is, terminal or not: reading the
    # masks, then per player the initial stage, the consistency stage and each optimisation iteration
    iterations = settings.iterations if "optimise" in stages else 0
    per_player = 1 + ("consistency" in stages) + iterations
    total = 1 + per_player * len(ids)
    done = 0
    yield done, total, f"reading the masks of {len(ids)} player(s) in {len(capture.cameras)} cameras"
    started = time.perf_counter()
    observations = observe(capture, ids)
    observe_each = (time.perf_counter() - started) / len(ids)  # the masks are read once for all players
    from .consistency import PosePrior

    template = None
    prior = PosePrior.from_database(db)
    if "consistency" in stages:
        from ..database.template import template_from_database

        template = template_from_database(db)
    done += 1
    yield done, total, f"player {ids[0]}: initial poses"
    # a player goes into the results with its last stage, before that stage's step is yielded: a run closed at
    # that step (Esc, Ctrl-C) has finished the player
    last = [s for s in STAGES if s in stages][-1]
    for k, pid in enumerate(ids):
        who = f"player {pid} ({k + 1} of {len(ids)})"
        init = run_initial(capture, db, pid, settings, observations, matcher, prior)
        init.timings["observe_s"] = observe_each
        done += 1
        if len(init.frames) == 0:
            yield done, total, f"{who}: initial poses of 0 frames done"
            warnings.append(f"player {pid} is not seen by two cameras in any frame of {capture.root}: not fitted")
            done += per_player - 1
            yield done, total, f"{who}: not fitted"
            continue
        check_in_front(capture, init)
        warnings.extend(camera_warnings(capture, init))  # a camera that disagrees with the others is named
        fitted = {"initial": init}
        if last == "initial":
            results[str(pid)] = fitted
        yield done, total, f"{who}: initial poses of {len(init.frames)} frames done"
        if "consistency" in stages:
            fitted["consistency"] = run_consistency(capture, init, settings, template, prior)
            done += 1
            if last == "consistency":
                results[str(pid)] = fitted
            yield done, total, f"{who}: consistency done"
        if "optimise" in stages:
            start = fitted.get("consistency", init)
            ran = 0

            def on_iteration(i: int, before: int = done, who: str = who) -> None:
                nonlocal ran
                ran = i
                if within and i < iterations:  # the last possible iteration is yielded below, once the call is over
                    within(before + i, total, f"{who}: optimisation iteration {i} of {iterations}")

            fitted["optimise"] = run_optimise(capture, db, pid, init, start.positions, settings,
                                              shifts=chosen_shifts(init, start), errors=chosen_errors(init, start),
                                              on_iteration=on_iteration, observations=observations)
            results[str(pid)] = fitted
            if iterations:
                done += iterations  # a converged optimisation stops early: the rest of its units at once
                yield done, total, (f"{who}: optimisation iteration {ran} of {iterations}" if ran == iterations
                                    else f"{who}: optimised after {ran} iterations")
    return results


def estimate(capture: Capture, db: PoseDatabase, settings: EstimateSettings | None = None,
             progress: Callable[[int, int, str], None] | None = None, *, matcher: Matcher | None = None,
             warnings: list | None = None) -> dict:
    """:func:`estimate_steps` to the end: {player id: {stage: result}}. ``progress(done, total, note)`` (e.g. a
    TextProgress) hears of every stage and optimisation iteration."""
    steps = estimate_steps(capture, db, settings, matcher=matcher, warnings=warnings, within=progress)
    while True:
        try:
            done, total, note = next(steps)
        except StopIteration as finished:
            return finished.value
        if progress:
            progress(done, total, note)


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


def run_initial(capture: Capture, db: PoseDatabase, player: int, settings: EstimateSettings, observations=None,
                matcher: Matcher | None = None, prior=None) -> InitialResult:
    """The initial stage of one player (section IV-B): eq. 1 per camera, then the lift to 3D."""
    return estimate_initial(capture, db, player, settings.initial_settings(), observations, matcher, prior)


def run_optimise(capture: Capture, db: PoseDatabase, player: int, init: InitialResult, positions,
                 settings: EstimateSettings, lengths=None, shifts=None, errors=None, on_iteration=None,
                 observations=None):
    """The optimisation of one player (section V, eq. 4) from ``positions``; ``lengths`` fixes the bone lengths
    (a segment of a fitted sequence keeps the sequence's, so that one armature fits all). ``observations`` (the
    initial stage's) spare the masks a second decode."""
    import numpy as np

    from .optimise import optimise, prepare_views

    if len(init.frames) == 0:
        raise SpacetimeError(f"player {player} was not fitted in any frame: nothing to optimise")
    optimise_settings = settings.optimise_settings()
    if lengths is not None:
        from dataclasses import replace

        optimise_settings = replace(optimise_settings, lengths=False)
    views = prepare_views(capture, player, init.frames, init.entries >= 0, optimise_settings.cell_stride,
                          observations)
    return optimise(init.frames, positions, init.shifts if shifts is None else shifts, views,
                    np.asarray(db.pose_swing)[:, 1:], optimise_settings, lengths, errors=errors, fps=capture.fps,
                    on_iteration=on_iteration, hypothesis_lengths=init.hypothesis_lengths)


def run_consistency(capture: Capture, init: InitialResult, settings: EstimateSettings, template, prior):
    """The consistency stage of one player (section IV-C): one labelling and combination per frame over the
    sequence, with the capture's footage as evidence when it has some."""
    from .consistency import make_consistent

    started = time.perf_counter()
    has_footage = any(capture.footage_kind(name) for name in init.cameras)
    footage = (lambda c, frame: capture.read_footage(init.cameras[c], frame)) if has_footage else None
    result = make_consistent(init.frames, init.positions, init.error, [capture.camera(n) for n in init.cameras],
                             init.shifts, init.entries >= 0, template, prior, footage, evidence=settings.evidence,
                             candidates=init.candidates, candidate_error=init.candidate_error,
                             weights=settings.consistency_weights(), fps=capture.fps,
                             candidate_prior=init.candidate_prior)
    result.energies["seconds"] = round(time.perf_counter() - started, 3)
    return result


def to_joints_file(results: dict, settings: EstimateSettings, database: Path, seconds: float,
                   fps: float | None = None) -> JointsFile:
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
    return JointsFile(players, extra={"fps": fps, "stage": STORED_AS[latest_name], "stages": stages,
                                      "settings": {"initial": asdict(settings.initial_settings())},
                                      "database": str(database), "timings": {"total_s": round(seconds, 3), "players": timings}})


def _one_player(task: tuple) -> tuple:
    capture_path, database, settings = task
    warnings = []
    fitted = estimate(Capture.open(capture_path), PoseDatabase.load(database, verify=False), settings,
                      warnings=warnings)
    return fitted, warnings


def run(capture_path: Path, out: Path, database: Path, settings: EstimateSettings | None = None, progress=None,
        jobs: int = 1, warn: Callable[[str], None] | None = None) -> JointsFile:
    """Fit the players and write result.json (atomically). ``jobs`` > 1 fits players in that many processes
    (players are independent; the paper ran one thread per player). Players that cannot be fitted are named through
    ``warn`` and in the result's ``warnings``; when no player can be, nothing is written and SpacetimeError says why."""
    from dataclasses import replace

    started = time.perf_counter()
    settings = (settings or EstimateSettings()).validate()
    check_stages(list(settings.stages))
    capture = Capture.open(capture_path)
    db = PoseDatabase.load(database)
    ids = list(settings.players or [p.id for p in capture.players])
    if jobs > 1 and len(ids) > 1:
        from concurrent.futures import ProcessPoolExecutor

        for pid in ids:
            capture.player(pid)  # clear errors before any process starts
        results, warnings = {}, []
        tasks = [(capture_path, database, replace(settings, players=(pid,))) for pid in ids]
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
        results = estimate(capture, db, settings, progress, warnings=warnings)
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
