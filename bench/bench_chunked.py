"""Benchmark: a match in chunks on Dask (addon/core/estimate/chunked.py) against one process (issue 23, item 5).

    flock /tmp/cpu.lock .venv/bin/python -m bench.bench_chunked [--database DB] [--players 4] [--frames 300]
        [--chunk-frames 100] [--overlap 10] [--lengths-frames 100] [--initial-frames 100] [--out bench/out/chunked]
    flock /tmp/cpu.lock .venv/bin/python -m bench.bench_chunked --from-report DIR [--out OUT] [--no-copy]

Generates (once, cached under OUT) a capture of N players over F frames with the add-on's synthesiser, then fits it
three times, each in freshly started single-threaded worker processes of a LocalCluster (imports warm, Dask's
profiler off, one BLAS thread, as on a cluster that keeps running):

1. **one process**: :func:`addon.core.estimate.pipeline.run` as one task on a 1-worker cluster (the baseline);
2. **chunked, 1 worker** and 3. **chunked, 2 workers**: :func:`run_chunked` from empty parts.

Reports the per-core cost of the chunked run against one process (wall seconds of the 1-worker run over the one
process's), the seconds of each kind of task per player-frame, how far each stage lands from the one-process fit
(mean joint distance per frame, at and away from the window seams) and from the truth (pelvis-relative MPJPE), the
peak memory of every worker (ru_maxrss, the database's memory-mapped pages it touched included, and the private
share of it), and the wall time of a 90-minute, 22-player match at 25 fps on 64 and 512 cores projected from the
measured rates and overheads with the run_chunked defaults' window plan, twice: with stages in barrier waves
(:func:`project`, the wave model) and on the task graph run_chunked submits for the match, recorded from
run_chunked itself and run on a list scheduler (:func:`simulated_projection`), the simulator checked against the
bench's own 1- and 2-worker runs (:func:`simulation_check`). Writes OUT/report.md and OUT/report.json
(bench/out/chunked.md is a copy of the report).

``--from-report DIR`` measures nothing: it recomputes both projections from DIR/report.json (and the simulator's
check from the parts of its runs under DIR) into OUT, DIR/report.md with its projection replaced.

``--module`` measures another version of chunked.py (a module name importable by the workers too, e.g. the
version before a change, on PYTHONPATH) against the same baseline.
"""
from __future__ import annotations

import argparse
import importlib
import json
import math
import re
import os
import shutil
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
from addon.blender_env import use_private_blender_config  # noqa: E402

use_private_blender_config()  # before anything imports bpy

# CMU clips of 12 s or more; 02_* and 09_* are held out of bench/out/speed/heldout.stpdb (the default database here)
CLIPS = ["data/mocap/cmu_mb/02_05.bvh", "data/mocap/cmu_mb/02_10.bvh", "data/mocap/cmu_mb/01_01.bvh",
         "data/mocap/cmu_mb/03_03.bvh"]
STARTS = [(-14.0, -15.0), (-10.0, -19.0), (-17.0, -12.0), (-11.0, -12.0)]
# players 5-8 (--players over 4): other clips of the same subjects (02_* held out, 01 and 03 not, as above), started
# 3 m and 4 m off the first four's spots and turned 45 degrees more; with CLIPS[k % 4] alone player k + 4 would be
# player k again, in the same place (the first four stay as they were)
MORE_CLIPS = ["data/mocap/cmu_mb/02_06.bvh", "data/mocap/cmu_mb/02_07.bvh", "data/mocap/cmu_mb/01_07.bvh",
              "data/mocap/cmu_mb/03_04.bvh"]
MORE_OFFSET = (3.0, 4.0)
MATCH_PLAYERS, MATCH_FRAMES = 22, 90 * 60 * 25  # a 90-minute match at 25 fps: 2,970,000 player-frames
MATCH_PLAYER_FRAMES = MATCH_PLAYERS * MATCH_FRAMES
SEAM_REACH = 10  # frames either side of a seam counted as "at the seam"
HEADER = re.compile(r"^[0-9a-f]+-[0-9a-f]+$")  # a mapping's first line in /proc/PID/smaps


def _noop(i):
    return i


def _warm():
    import addon.core.estimate.pipeline  # noqa: F401
    return os.getpid()


def _memory_now(database: str) -> dict:
    """This worker's memory: peak RSS (VmHWM), and of today's RSS the private part and the database's mapped pages."""
    status = Path("/proc/self/status").read_text()
    hwm = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmHWM:")) / 1024.0
    rss = private = db_rss = 0.0
    current = None
    root = str(Path(database).resolve())
    for line in Path("/proc/self/smaps").read_text().splitlines():
        fields = line.split()
        if fields and HEADER.match(fields[0]):
            current = fields[5] if len(fields) >= 6 else ""
        elif line.startswith("Rss:"):
            rss += int(fields[1]) / 1024.0
            if current and current.startswith(root):
                db_rss += int(fields[1]) / 1024.0
        elif line.startswith(("Private_Clean:", "Private_Dirty:")):
            private += int(fields[1]) / 1024.0
    return {"peak_mb": round(hwm), "rss_mb": round(rss), "private_mb": round(private), "database_mapped_mb": round(db_rss)}


def _one_process(capture: str, out: str, database: str) -> dict:
    """The baseline as a task: pipeline.run with default settings, timed inside the worker."""
    import resource

    from addon.core.estimate.pipeline import run

    started = time.perf_counter()
    run(Path(capture), Path(out), Path(database))
    return {"seconds": time.perf_counter() - started,
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}


def _setup_seconds(module: str, database: str) -> float:
    """What a worker pays once: the database opened (memory-mapped), its matcher, prior and template."""
    mod = importlib.import_module(module)
    mod._CACHE.clear()
    started = time.perf_counter()
    db = mod._database(database)
    mod._matcher(db)
    mod._prior(db)
    if hasattr(mod, "_template"):
        mod._template(db)
    return time.perf_counter() - started


def _tile(module: str, parts: list, frames: int, out: str) -> list:
    """One player's initial parts of the bench capture repeated one after the other (frame numbers moved on) into a
    track of at least ``frames`` frames, written under ``out``: [(first frame, last frame, path)] in frame order."""
    mod = importlib.import_module(module)
    loaded = [mod.load_part(Path(p)) for p in parts]
    loaded = sorted((x for x in loaded if x is not None), key=lambda x: int(x[0]["frames"][0]))
    span = int(loaded[-1][0]["frames"][-1]) - int(loaded[0][0]["frames"][0]) + 1
    tiled, k = [], 0
    while sum(len(a["frames"]) for a, _m in loaded) * k < frames:
        for n, (arrays, meta) in enumerate(loaded):
            moved = dict(arrays, frames=arrays["frames"] + k * span)
            path = Path(out) / f"tile-{k}-{n}.npz"
            mod.save_part(path, moved, meta)
            tiled.append((int(moved["frames"][0]), int(moved["frames"][-1]), str(path)))
        k += 1
    return tiled


def _long_sequence(module: str, capture: str, database: str, tiled: list, out: str, block=None,
                   overlap: int = 0) -> dict:
    """The sequence task of one player over his tiled track (:func:`_tile`), whole (``block`` None) or over one
    block of it, in this worker: its seconds, the worker's peak RSS after it, and its part's path."""
    import resource

    from addon.core.estimate.settings import EstimateSettings

    mod = importlib.import_module(module)
    lo, hi = (block if block is not None else (tiled[0][0], tiled[-1][1]))
    reads = [p for a, b, p in tiled if b >= lo - overlap and a <= hi + overlap]
    player = int(mod.load_part(Path(tiled[0][2]), fields=())[1]["window"]["player"])
    seq = Path(out) / (f"sequence-{lo}.npz" if block is not None else "sequence.npz")
    started = time.perf_counter()
    if block is None:
        done = mod.sequence_task(capture, database, player, reads, EstimateSettings(), str(seq))
    else:
        done = mod.sequence_task(capture, database, player, reads, EstimateSettings(), str(seq), tuple(block), overlap)
    seconds = time.perf_counter() - started
    n = len(mod.load_part(seq)[0]["frames"])
    return {"frames": n, "read_frames": done.get("read_frames", n), "seconds": seconds, "error": done.get("error"),
            "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, "part": str(seq)}


def _agreement(module: str, whole: str, blocks: list) -> dict:
    """The blocks' sequence against the whole track's: frames whose combination and labelling differ, and the
    largest joint distance (mm)."""
    mod = importlib.import_module(module)
    a = mod.load_part(Path(whole))[0]
    b = mod.load_sequence(blocks)[0]
    same_frames = bool(np.array_equal(a["frames"], b["frames"]))
    if not same_frames:
        return {"same_frames": False}
    differ = (a["chosen"] != b["chosen"]) | (a["flips"] != b["flips"]).any(axis=1)
    return {"same_frames": True, "frames": int(len(a["frames"])), "differing_frames": int(differ.sum()),
            "max_mm": round(float(np.linalg.norm(a["positions"] - b["positions"], axis=-1).max() * 1e3), 3),
            "lengths_mm": round(float(np.abs(mod.sequence_lengths(a) - mod.sequence_lengths(b)).max() * 1e3), 3)}


def _cluster(workers: int):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    client.run(_warm)
    return cluster, client


def _stage(joints, stage: str) -> dict:
    return {pid: (np.asarray(s["frames"]), np.asarray(s["positions"])) for pid, s in joints.extra["stages"][stage].items()}


def _distances(a, b, stage: str) -> dict:
    """{player: (common frames, mean joint distance per frame in mm)} between two results' stage."""
    out = {}
    sa, sb = _stage(a, stage), _stage(b, stage)
    for pid, (fa, pa) in sa.items():
        fb, pb = sb.get(pid, (np.zeros(0, int), None))
        common = np.intersect1d(fa, fb)
        out[pid] = (common, np.linalg.norm(pa[np.isin(fa, common)] - pb[np.isin(fb, common)], axis=-1).mean(axis=1) * 1e3)
    return out


def _mpjpe(result, truth, stage: str) -> dict:
    """{player: pelvis-relative MPJPE (mm)} of a result's stage against the truth."""
    from bench.devset import pelvis_relative_distances

    out = {}
    for pid, (frames, positions) in _stage(result, stage).items():
        gt = np.stack([truth.players[pid].at(int(f)) for f in frames])
        out[pid] = float(pelvis_relative_distances(positions, gt).mean() * 1e3)
    return out


def player_spec(PlayerSpec, k: int):
    """The bench capture's player k (0-based): the first four as always, the next four on MORE_CLIPS (see there)."""
    if k < 4:
        return PlayerSpec(k + 1, CLIPS[k], start_xy=STARTS[k], heading_deg=90.0 * k)
    if k < 8:
        x, y = STARTS[k % 4]
        return PlayerSpec(k + 1, MORE_CLIPS[k % 4], start_xy=(x + MORE_OFFSET[0], y + MORE_OFFSET[1]),
                          heading_deg=90.0 * k + 45.0)
    raise SystemExit("error: the bench capture has at most 8 distinct players")


def _own_shifts(parts: Path, pid: str, frames):
    """The chunked fit's camera shifts on ``frames``, each frame's from the window that owns it (the merge's choice:
    the optimise parts' own frames, their overlap left out)."""
    from addon.core.estimate.chunked import load_part

    shifts = None
    for path in sorted(parts.glob(f"optimise-p{pid}-*.npz")):
        a, meta = load_part(path)
        w = meta["window"]
        own = (a["frames"] >= w["start"]) & (a["frames"] <= w["end"]) & np.isin(a["frames"], frames)
        if shifts is None:
            shifts = np.full((len(frames),) + a["shifts"].shape[1:], np.nan)
        shifts[np.searchsorted(frames, a["frames"][own])] = a["shifts"][own]
    return shifts


def track_energies(single, joints, parts: Path, capture_path: Path, database: Path) -> dict:
    """{player: (eq. 4 per frame of one process's final fit, of the chunked fit)} over the player's whole track,
    each with its own bone lengths, girth and camera shifts (the chunked fit's: the windows' shared lengths and
    girth, each frame's shifts from its window) and the same views (the chunked run's initial parts, as
    bench.bench_chunked_energy). Whether the fit that is nearer the truth is also the lower of eq. 4 says whether
    a difference in accuracy is the optimiser's (a worse minimum) or the energy's (equal minima, different poses);
    the merged chunked track is scored across its seams too, which the per-window comparison leaves out."""
    from addon.core.capture.format import Capture
    from addon.core.database.format import PoseDatabase
    from addon.core.estimate import chunked
    from addon.core.estimate.optimise import prepare_views, sequence_energy
    from addon.core.estimate.settings import EstimateSettings

    capture = Capture.open(capture_path, check=False)
    db = PoseDatabase.load(database, verify=False)
    swings = np.asarray(db.pose_swing)[:, 1:]
    settings = EstimateSettings().optimise_settings()
    out = {}
    for pid, track in single.players.items():
        mine = joints.players.get(pid)
        if mine is None:
            continue
        init, arrays = chunked.merged_initial([str(p) for p in sorted(parts.glob(f"initial-p{pid}-*.npz"))],
                                              int(pid), views=True)
        observations = chunked.unpack_views(arrays, int(pid), capture.cameras)
        energies = []
        for fit, shifts in ((track, np.asarray(track.extra["final"]["shifts"])),
                            (mine, _own_shifts(parts, pid, np.asarray(mine.frames)))):
            frames = np.asarray(fit.frames)
            views = prepare_views(capture, int(pid), frames, init.entries[np.isin(init.frames, frames)] >= 0,
                                  settings.cell_stride, observations)
            final = fit.extra["final"]
            width = final.get("body_width")  # None: as optimise would choose it for these poses
            energies.append(float(sequence_energy(frames, np.asarray(fit.positions), shifts, views, swings, settings,
                                                  np.asarray(final["bone_lengths"]), capture.fps,
                                                  None if width is None else float(width))[0]))
        out[pid] = tuple(energies)
    return out


def paired(single, joints, truth, starts) -> dict:
    """The paired comparison against the truth (issue 23, item 5: "equal accuracy against the truth"): per player
    and per window (``starts``: the windows' first frames) the final stage's pelvis-relative MPJPE of one process
    and of the chunked fit on the same frames, their difference (chunked minus one process) and the distance
    between the two fits; the players' differences' mean, standard deviation and 95 % interval (Student's t), so
    that the difference is read against its spread over players rather than as one mean against another."""
    from scipy import stats

    from bench.devset import pelvis_relative_distances

    def mpjpe(positions, gt):
        return pelvis_relative_distances(positions, gt).mean(axis=1) * 1e3

    sa, sb = _stage(single, "final"), _stage(joints, "final")
    players, windows = {}, []
    for pid, (fa, pa) in sa.items():
        if pid not in sb:
            continue
        fb, pb = sb[pid]
        common = np.intersect1d(fa, fb)
        a, b = pa[np.isin(fa, common)], pb[np.isin(fb, common)]
        gt = np.stack([truth.players[pid].at(int(f)) for f in common])
        ea, eb = mpjpe(a, gt), mpjpe(b, gt)
        apart = np.linalg.norm(a - b, axis=-1).mean(axis=1) * 1e3
        players[pid] = {"frames": int(len(common)), "one_process_mm": round(float(ea.mean()), 2),
                        "chunked_mm": round(float(eb.mean()), 2), "difference_mm": round(float((eb - ea).mean()), 2),
                        "apart_mm": round(float(apart.mean()), 2)}
        edges = list(starts) + [int(common[-1]) + 1]
        for lo, hi in zip(edges[:-1], edges[1:]):
            k = (common >= lo) & (common < hi)
            if k.any():
                windows.append({"player": pid, "window": int(lo), "one_process_mm": round(float(ea[k].mean()), 2),
                                "chunked_mm": round(float(eb[k].mean()), 2),
                                "difference_mm": round(float((eb[k] - ea[k]).mean()), 2),
                                "apart_mm": round(float(apart[k].mean()), 2)})

    def summary(diffs):
        d = np.asarray(diffs, dtype=float)
        out = {"n": int(len(d)), "mean_mm": round(float(d.mean()), 2), "chunked_better": int((d < 0).sum())}
        if len(d) > 1:
            sd = float(d.std(ddof=1))
            half = float(stats.t.ppf(0.975, len(d) - 1) * sd / math.sqrt(len(d)))
            out.update(sd_mm=round(sd, 2), ci95_mm=[round(out["mean_mm"] - half, 2), round(out["mean_mm"] + half, 2)])
        return out

    return {"players": players, "windows": windows,
            "players_summary": summary([r["difference_mm"] for r in players.values()]),
            "windows_summary": summary([r["difference_mm"] for r in windows])}


def stages_from_parts(parts: Path, frame_start: int, frame_end: int, halo: int) -> dict:
    """{kind: {tasks, seconds, frames, read_frames}} from the parts a run wrote (each records its task's seconds;
    its kind is its name's first word): the same accounting for any version of chunked.py."""
    from addon.core.estimate.chunked import load_part

    out = {}
    for path in sorted(parts.glob("*.npz")):
        loaded = load_part(path)
        if loaded is None or "seconds" not in loaded[1]:
            continue
        arrays, meta = loaded
        kind = path.name.split("-")[0] + ("_warm" if meta.get("warm_start") else "")
        row = out.setdefault(kind, {"tasks": 0, "seconds": 0.0, "frames": 0, "read_frames": 0})
        n = len(arrays.get("frames", []))
        row["tasks"] += 1
        row["seconds"] += float(meta["seconds"])
        row["frames"] += n
        if "optimise_s" in meta:  # eq. 4's optimiser itself, and its iterations x frames (the rest: views, parts)
            row["optimise_s"] = row.get("optimise_s", 0.0) + float(meta["optimise_s"])
            row["iteration_frames"] = row.get("iteration_frames", 0) + int(meta["iterations"]) * n
        w = meta.get("window")
        row["read_frames"] += (min(frame_end, w["end"] + halo) - max(frame_start, w["start"] - halo) + 1
                               if kind == "initial" and w else int(meta.get("read_frames", n)))
    return out


def one_process_stages(joints, seconds: float) -> dict:
    """One process's seconds by stage from its result.json: the masks decoded (observe), eq. 1 and the lift
    (initial), the consistency stage and eq. 4's optimiser (its iterations x frames too); ``other_s`` is the rest
    of its run (the database opened and verified, its matcher, prior and template, the views made from the
    decoded silhouettes, result.json written)."""
    timings = joints.extra["timings"]["players"].values()
    finals = [t.extra["final"] for t in joints.players.values()]
    out = {"observe_s": sum(t.get("observe_s", 0.0) for t in timings),
           "initial_s": sum(t.get("match_s", 0.0) + t.get("lift_s", 0.0) for t in timings),
           "consistency_s": sum(float((t.extra["consistent"].get("global") or {}).get("seconds", 0.0))
                                for t in joints.players.values()),
           "optimise_s": sum(float(f["seconds"]) for f in finals),
           "frames": sum(len(t.frames) for t in joints.players.values()),
           "iterations": [int(f["iterations"]) for f in finals],
           "iteration_frames": sum(int(f["iterations"]) * len(t.frames) for f, t in zip(finals, joints.players.values()))}
    out["other_s"] = seconds - out["observe_s"] - out["initial_s"] - out["consistency_s"] - out["optimise_s"]
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}


def project(rates: dict, settings: dict, cores: int) -> dict:
    """Wall seconds of the match on ``cores`` single-threaded workers from the measured ``rates``.

    Per stage (they follow one another; a player's sequence task waits for all his initial windows): its tasks
    run in ceil(tasks / cores) waves of one task's time (each task's seconds = its rate x its frames, the
    overhead the bench's own tasks carried included), at the 1-worker rate (``total_s``: cores of their own) and
    slowed by the 2-worker efficiency measured here (``total_at_measured_efficiency_s``); the scheduler hands out
    every task one after the other at the measured round trip per trivial task; every worker opens the database
    once; the client merges the parts and writes result.json at the measured rate per player-frame."""
    C, O, L, halo = settings["chunk_frames"], settings["overlap"], settings["lengths_frames"], settings["halo"]
    windows = math.ceil(MATCH_FRAMES / C)
    lengths_windows = 0 if windows <= 1 or L <= 0 else max(1, min(windows, L // C))
    eff = rates["efficiency"]
    if settings.get("initial_frames"):  # one task per time window for every player (each mask decoded once)
        initial = (math.ceil(MATCH_FRAMES / settings["initial_frames"]),
                   rates["initial"] * MATCH_PLAYERS * (settings["initial_frames"] + 2 * halo))
    else:  # one task per player and window
        initial = (MATCH_PLAYERS * windows, rates["initial"] * (C + 2 * halo))
    stages = {
        "initial": initial,
        "sequence": ((MATCH_PLAYERS * math.ceil(MATCH_FRAMES / settings["sequence_frames"]), rates["sequence_block_s"])
                     if settings.get("sequence_frames") and rates.get("sequence_block_s") else
                     (MATCH_PLAYERS, rates.get("sequence_match_s") or rates["sequence"] * MATCH_FRAMES)),
        "lengths": (MATCH_PLAYERS * lengths_windows, rates["lengths"] * C),
        "optimise": (MATCH_PLAYERS * windows, rates["optimise"] * (C + 2 * O)),
    }
    # the windows the lengths pass fitted start from those fits (chunked.optimise_task), at their own measured rate
    warm = MATCH_PLAYERS * lengths_windows if rates.get("optimise_warm") else 0
    core_each = dict(stages, optimise=(MATCH_PLAYERS * windows - warm, rates["optimise"] * (C + 2 * O)),
                     optimise_warm=(warm, rates.get("optimise_warm", 0.0) * (C + 2 * O)))
    out = {"setup_s": rates["setup_s"]}
    for name, (tasks, each) in stages.items():  # a stage's waves last as long as its slowest kind of task
        out[name + "_s"] = math.ceil(tasks / cores) * each if tasks else 0.0
    n_tasks = sum(t for t, _e in stages.values())
    out["scheduling_s"] = n_tasks * rates["overhead_s_per_task"]
    out["merge_s"] = rates["merge"] * MATCH_PLAYER_FRAMES
    out["total_s"] = sum(out.values())
    computing = sum(out[name + "_s"] for name in stages)
    out["total_at_measured_efficiency_s"] = out["total_s"] + computing * (1.0 / eff - 1.0)
    out["core_seconds"] = sum(t * e for t, e in core_each.values()) + cores * rates["setup_s"]
    out["tasks"] = n_tasks
    out["sequence_frames"] = MATCH_FRAMES
    return {k: round(v, 2) if isinstance(v, float) else v for k, v in out.items()}


# -- the projection on run_chunked's own task graph ----------------------------------------------------------------- #
# The wave model above charges every stage whole waves one after the other; Dask runs any ready task on a free worker
# (the highest priority first, run_chunked's upward ranks; earlier submissions first among equals), so that the
# stages of different players overlap. These simulate that: the graph is the one run_chunked itself submits
# (recorded from it with a client that runs nothing), each task lasts what the wave model gives one of its kind (or
# what the bench's own run recorded in its part), on a list scheduler.
class _Planned(Exception):
    """Raised where run_chunked would wait for its tasks: the graph is recorded, nothing runs."""


class _Recorded:
    """A future of :class:`_Recorder`: its task's index in submission order."""

    def __init__(self, index: int, key):
        self.index, self.key = index, key


class _Recorder:
    """A client for run_chunked that runs nothing: each task it submits is kept, in submission order, with its
    function, its arguments bound to their names, the tasks it depends on (run_chunked passes those as the first
    argument of a task wrapped in ``chunked._after``) and its Dask ``priority`` (0 when none is given, as Dask's)."""

    def __init__(self):
        self.tasks = []
        self.first = None  # perf_counter() at the first submission

    def submit(self, function, *args, key=None, priority=0, **_options):
        import inspect

        if self.first is None:
            self.first = time.perf_counter()
        deps = []
        if hasattr(function, "function") and args and isinstance(args[0], list) and all(
                isinstance(d, _Recorded) for d in args[0]):
            function, deps, args = function.function, args[0], args[1:]
        call = dict(inspect.signature(function).bind(*args).arguments)
        self.tasks.append({"function": function.__name__, "call": call, "deps": sorted({d.index for d in deps}),
                           "key": key, "priority": priority})
        return _Recorded(len(self.tasks) - 1, key)


def record_graph(module: str, capture_path, database, fingerprints: bool = True, timing: dict | None = None,
                 **kwargs) -> list[dict]:
    """The tasks run_chunked submits for the capture at ``capture_path`` with ``kwargs``, in submission order
    ([{function, call, deps, key, priority}]): run_chunked itself with a :class:`_Recorder` for its client,
    stopped where it would wait for them, so its own plan, dependency rules and priorities, not a copy of them
    (``_wait`` is swapped for the call, and with ``fingerprints`` False ``capture_fingerprint`` too: the masks are
    then not looked at, and a task's key differs from a real run's; a match's 1,350 initial windows stat 1,350 x
    104 frames x its cameras' mask files).
    Nothing is written but the parts' folder in a temporary directory. ``timing`` (a dict) gets the seconds
    run_chunked took to its first submission (``first_task_s``: nothing runs before) and to its last
    (``all_tasks_s``), with this client's nearly free submissions."""
    import tempfile

    mod = importlib.import_module(module)
    saved = mod._wait, mod.capture_fingerprint

    def stop(_client, _futures, _progress):
        raise _Planned

    recorder = _Recorder()
    known = mod.run_chunked.__code__.co_varnames
    kwargs = {k: v for k, v in kwargs.items() if k in known and v is not None}
    if "read_back" in known:
        kwargs["read_back"] = False
    mod._wait = stop
    if not fingerprints:
        mod.capture_fingerprint = lambda _capture, _frames: "not fingerprinted"
    try:
        with tempfile.TemporaryDirectory(prefix="bench-chunked-plan-") as tmp:
            started = time.perf_counter()
            try:
                mod.run_chunked(Path(capture_path), Path(tmp) / "result.json", Path(database), recorder, **kwargs)
            except _Planned:
                if timing is not None:
                    timing.update(first_task_s=(recorder.first or started) - started,
                                  all_tasks_s=time.perf_counter() - started)
            else:
                raise RuntimeError(f"{module}.run_chunked did not wait for its tasks through _wait")
    finally:
        mod._wait, mod.capture_fingerprint = saved
    return recorder.tasks


def graph_of(recorded: list[dict], frame_start: int, frame_end: int, halo: int) -> list[dict]:
    """Each recorded task as the simulation sees it: its kind (initial, sequence, lengths, optimise), players, the
    frames it reports and reads (``read``: first and last, its halo, reach or overlap included, within the track),
    its parts' file names, its dependencies, its Dask priority as run_chunked gave it (``priority``), and for an
    optimise window ``warm``: it starts from the lengths pass's fit of it (chunked.optimise_task: a window the
    lengths pass fitted, its lengths fixed to that pass's)."""
    def clip(lo, hi):
        return max(frame_start, lo), min(frame_end, hi)

    fitted = {(t["call"]["window"].player, t["call"]["window"].start, t["call"]["window"].end)
              for t in recorded if t["function"] == "optimise_task" and t["call"].get("kind") == "lengths"}
    out = []
    for t in recorded:
        c = t["call"]
        task = {"deps": list(t["deps"]), "key": t["key"], "block": None, "warm": False,
                "priority": t.get("priority") or 0}
        if t["function"] == "initial_task":
            w = c["windows"][0]
            task.update(kind="initial", players=len(c["windows"]), start=w.start, end=w.end,
                        read=clip(w.start - halo, w.end + halo), parts=[Path(p).name for p in c["parts"]])
        elif t["function"] == "sequence_task":
            block, reach = c.get("block"), c.get("overlap", 0)
            lo, hi = block if block is not None else (frame_start, frame_end)
            task.update(kind="sequence", players=1, start=lo, end=hi, read=clip(lo - reach, hi + reach),
                        parts=[Path(c["part"]).name], block=block)
        elif t["function"] == "optimise_task":
            w, kind = c["window"], c.get("kind", "optimise")
            task.update(kind=kind, players=1, start=w.start, end=w.end,
                        read=clip(w.start - c["overlap"], w.end + c["overlap"]), parts=[Path(c["part"]).name],
                        warm=kind == "optimise" and bool(c.get("lengths_parts"))
                        and (w.player, w.start, w.end) in fitted)
        else:
            raise ValueError(f"run_chunked submitted an unknown task {t['function']}")
        out.append(task)
    return out


def task_seconds(task: dict, rates: dict, match: bool = False) -> float:
    """A task's seconds from the measured rates per frame read (:func:`project`'s, per task: an initial task
    ``initial`` x its players x its frames with the halo, a lengths window ``lengths`` x its frames, an optimise
    window ``optimise`` or ``optimise_warm`` x its frames with the overlap; the first and last window of a track
    read one halo or overlap fewer). A sequence task: ``sequence`` x its frames, or with ``match`` (a match's
    tracks) a block as long as the longest measured (``sequence_block_s``) and a whole track
    ``sequence_match_s``, as :func:`project` takes them."""
    frames = task["read"][1] - task["read"][0] + 1
    kind = task["kind"]
    if kind == "initial":
        return rates["initial"] * task["players"] * frames
    if kind == "sequence":
        if match and task["block"] is not None and rates.get("sequence_block_s"):
            return rates["sequence_block_s"]
        if match and task["block"] is None and rates.get("sequence_match_s"):
            return rates["sequence_match_s"]
        return rates["sequence"] * frames
    if kind == "lengths":
        return rates["lengths"] * frames
    return rates["optimise_warm" if task["warm"] and rates.get("optimise_warm") else "optimise"] * frames


def recorded_seconds(graph: list[dict], parts: Path, module: str) -> list[float] | None:
    """Each task's seconds as a run recorded them in its parts under ``parts`` (an initial task: the sum of its
    players' parts, the masks' shared decode included), or None when a part is missing or has no seconds."""
    mod = importlib.import_module(module)
    out = []
    for task in graph:
        seconds = 0.0
        for name in task["parts"]:
            loaded = mod.load_part(Path(parts) / name, fields=())
            if loaded is None or "seconds" not in loaded[1]:
                return None
            seconds += float(loaded[1]["seconds"])
        out.append(seconds)
    return out


def simulate(seconds: list[float], deps: list[list[int]], cores: int, overhead: float = 0.0, setup: float = 0.0,
             merge: float = 0.0, order: str = "submission", priorities=None) -> dict:
    """A discrete-event list schedule of a task graph on ``cores`` single-threaded workers: a task is ready when
    the tasks it depends on (``deps[i]``: indices of tasks submitted before it) have finished; whenever a worker is
    free and tasks are ready, the one of highest ``priorities`` (all equal when None), then the one submitted first,
    starts on it (Dask's order: higher priority first, earlier submissions first among equals; no barrier between
    stages, no worker idle while a task is ready). The scheduler hands out one task at a time at ``overhead``
    seconds each (its round trip, serialised: a task starts once the scheduler is done with it and with those
    handed out before); a worker's first task pays its ``setup`` first; ``merge`` seconds at the client after the
    last task. ``order`` "ready": the task that became ready first goes first instead (ties by submission), as
    a Dask worker runs tasks of equal priority (Dask gives tasks submitted within 100 ms of one another, its
    ``fifo_timeout``, one priority). ``priorities``: one number per task, as run_chunked passes them to Dask's
    submit; the order among equal ones is ``order``'s.

    Returns {"start", "finish": per task; "tasks_s": the last finish; "total_s": with the merge; "busy_core_s": the
    tasks' and set-ups' seconds; "cores_busy": their share of cores x tasks_s; "critical_path_s": the longest chain
    of dependencies (its tasks' seconds and round trips); "lower_bound_s": the larger of that and busy_core_s /
    cores, plus the merge}."""
    import heapq

    n = len(seconds)
    if cores < 1:
        raise ValueError("at least one core")
    children = [[] for _ in range(n)]
    waiting = [0] * n
    for i, ds in enumerate(deps):
        for j in set(ds):
            if not 0 <= j < i:
                raise ValueError(f"task {i} depends on task {j}, not one submitted before it")
            children[j].append(i)
            waiting[i] += 1
    if order not in ("submission", "ready"):
        raise ValueError(f"order is 'submission' or 'ready', not {order!r}")
    by_ready = order == "ready"
    prio = [0.0] * n if priorities is None else [-float(p) for p in priorities]  # a min-heap: highest first
    if len(prio) != n:
        raise ValueError(f"{len(prio)} priorities for {n} tasks")
    ready = [((prio[i], 0.0, i) if by_ready else (prio[i], i)) for i in range(n) if not waiting[i]]
    heapq.heapify(ready)
    free = list(range(cores))  # workers' ids, all free at 0
    started = [False] * cores
    running = []  # (finish, task, worker)
    start, finish = [0.0] * n, [0.0] * n
    now = dispatch = 0.0  # dispatch: when the scheduler is next free
    done = setups = 0
    while done < n:
        while ready and free:
            i, w = heapq.heappop(ready)[-1], heapq.heappop(free)
            dispatch = max(dispatch, now) + overhead
            start[i] = dispatch
            end = dispatch + seconds[i] + (0.0 if started[w] else setup)
            setups += not started[w]
            started[w] = True
            heapq.heappush(running, (end, i, w))
        if not running:
            raise ValueError("the graph has a cycle")
        now = running[0][0]
        while running and running[0][0] == now:  # every task that ends now, before the next ones are handed out
            _end, i, w = heapq.heappop(running)
            finish[i] = now
            done += 1
            heapq.heappush(free, w)
            for c in children[i]:
                waiting[c] -= 1
                if not waiting[c]:
                    heapq.heappush(ready, (prio[c], now, c) if by_ready else (prio[c], c))
    path = [0.0] * n
    for i in range(n):
        path[i] = max((path[j] for j in deps[i]), default=0.0) + seconds[i] + overhead
    tasks_s = max(finish, default=0.0)
    busy = sum(seconds) + setups * setup
    critical = max(path, default=0.0) + setup
    return {"start": start, "finish": finish, "tasks_s": tasks_s, "total_s": tasks_s + merge, "merge_s": merge,
            "busy_core_s": busy, "cores_busy": busy / (cores * tasks_s) if tasks_s else 0.0,
            "critical_path_s": critical, "lower_bound_s": max(critical, busy / cores) + merge}


def _by_kind(graph: list[dict], sim: dict) -> dict:
    """{kind: {tasks, first start, last finish}} of a simulated graph (optimise_warm counted under optimise)."""
    out = {}
    for task, s, f in zip(graph, sim["start"], sim["finish"]):
        row = out.setdefault(task["kind"], {"tasks": 0, "first_start_s": s, "last_end_s": f})
        row["tasks"] += 1
        row["first_start_s"] = round(min(row["first_start_s"], s), 2)
        row["last_end_s"] = round(max(row["last_end_s"], f), 2)
    return out


def _summary(graph: list[dict], sim: dict) -> dict:
    out = {k: round(sim[k], 3 if k == "cores_busy" else 2)
           for k in ("tasks_s", "merge_s", "total_s", "busy_core_s", "cores_busy", "critical_path_s", "lower_bound_s")}
    out["stages"] = _by_kind(graph, sim)
    return out


def match_capture(root: Path, like: Path | None = None) -> Path:
    """A capture.json of the match (MATCH_PLAYERS players over MATCH_FRAMES frames at 25 fps, no masks) under
    ``root``, its cameras those of the capture ``like`` (default: the sample capture of the tests): what
    run_chunked plans from."""
    like = Path(like) if like is not None else REPO / "tests" / "data" / "s02_walk_3cam"
    data = json.loads((like / "capture.json").read_text())
    data.update(fps=25.0, frame_start=1, frame_end=MATCH_FRAMES,
                players=[{"id": k, "name": f"player_{k}"} for k in range(1, MATCH_PLAYERS + 1)])
    root.mkdir(parents=True, exist_ok=True)
    (root / "capture.json").write_text(json.dumps(data))
    return root


def simulated_projection(rates: dict, plan: dict, module: str, cores_list=(64, 512), like: Path | None = None,
                         planning: bool = True) -> dict:
    """The match (:func:`match_capture`) planned by run_chunked with ``plan``'s windows and simulated
    (:func:`simulate`) on each of ``cores_list``: each task's seconds as :func:`task_seconds` gives them, the round
    trip per task, one set-up per worker and the merge at their measured rates, the ready task of highest priority
    first (the priorities run_chunked gave Dask's submit; ties by submission); ``total_without_priorities_s`` in
    submission order alone (what Dask does without them); ``total_at_measured_efficiency_s`` with every task slowed
    by the measured 2-worker efficiency (as the wave model's); ``total_in_ready_order_s`` with ties by
    ``order="ready"``. With the graph's size and its tasks' seconds by kind, and with ``planning`` the client's own
    time before its first task (run_chunked plans the whole graph, the masks' fingerprints among it, before it
    submits, for the priorities; on this machine with the match's masks absent: each stat fails at once) measured,
    and ``total_with_planning_s`` (neither model's total holds it)."""
    import tempfile

    kwargs = {k: plan.get(k) for k in ("chunk_frames", "overlap", "lengths_frames", "initial_frames",
                                       "sequence_frames", "sequence_overlap")}
    with tempfile.TemporaryDirectory(prefix="bench-chunked-match-") as tmp:
        capture = match_capture(Path(tmp) / "match", like)
        header = Path(tmp) / "database"
        header.mkdir()
        (header / "header.json").write_text(json.dumps({"arrays": {}}))  # its fingerprint is all a plan reads
        timing = {}
        recorded = record_graph(module, capture, header, fingerprints=planning, timing=timing, **kwargs)
    graph = graph_of(recorded, 1, MATCH_FRAMES, plan["halo"])
    seconds = [task_seconds(t, rates, match=True) for t in graph]
    deps = [t["deps"] for t in graph]
    priorities = [t["priority"] for t in graph]
    eff = rates.get("efficiency") or 1.0
    kinds = {}
    for t, s in zip(graph, seconds):
        name = t["kind"] + ("_warm" if t["warm"] else "")
        row = kinds.setdefault(name, {"tasks": 0, "seconds_each": set()})
        row["tasks"] += 1
        row["seconds_each"].add(round(s, 2))
    out = {"tasks": len(graph), "dependencies": sum(len(d) for d in deps),
           "kinds": {k: {"tasks": v["tasks"], "seconds_each": sorted(v["seconds_each"])} for k, v in kinds.items()},
           "priorities": len(set(priorities)), "cores": {}}
    if planning:
        out["planning"] = {k: round(v, 2) for k, v in timing.items()}
    merge = rates["merge"] * MATCH_PLAYER_FRAMES
    for cores in cores_list:
        times = (cores, rates["overhead_s_per_task"], rates["setup_s"], merge)
        sim = simulate(seconds, deps, *times, priorities=priorities)
        slow = simulate([s / eff for s in seconds], deps, *times, priorities=priorities)
        plain = simulate(seconds, deps, *times)
        row = _summary(graph, sim)
        row["total_without_priorities_s"] = round(plain["total_s"], 2)
        row["first_optimise_without_priorities_s"] = _by_kind(graph, plain).get("optimise", {}).get("first_start_s")
        row["total_at_measured_efficiency_s"] = round(slow["total_s"], 2)
        row["total_in_ready_order_s"] = round(simulate(seconds, deps, *times, order="ready",
                                                       priorities=priorities)["total_s"], 2)
        if planning:
            row["total_with_planning_s"] = round(sim["total_s"] + timing["first_task_s"], 2)
        out["cores"][cores] = row
    return out


def simulation_check(report: dict, out: Path, module: str) -> dict:
    """The simulator against the bench's own runs: their graph recorded from run_chunked on the bench capture
    (the keys, so the parts' names, are those of the run), simulated on 1 and 2 workers with the seconds each run
    recorded in its parts (under ``out``/run-W; the set-ups are in its tasks' seconds) and with the rates of the
    1-worker run (:func:`task_seconds`), against the runs' measured wall seconds (run_chunked's whole call: planning,
    tasks, merge and result.json read back); the ready task of highest priority (run_chunked's) first, and
    ``recorded_without_priorities_s`` in submission order alone."""
    from addon.core.capture.format import Capture

    capture = Capture.open(report["capture"], check=False)
    recorded = record_graph(module, report["capture"], report["database"], **report["run_chunked"])
    graph = graph_of(recorded, capture.frame_start, capture.frame_end, report["match_plan"]["halo"])
    deps = [t["deps"] for t in graph]
    priorities = [t["priority"] for t in graph]
    rates = report["rates_s_per_frame"]
    runs = {int(k): v for k, v in report["runs"].items()}
    player_frames = runs[1]["player_frames"]
    result = {"tasks": len(graph), "runs": {}}
    for workers, run in sorted(runs.items()):
        row = {"measured_s": run["seconds"]}
        parts = Path(out) / f"run-{workers}" / "result.json.parts"
        seconds = recorded_seconds(graph, parts, module) if parts.is_dir() else None
        if seconds is not None:
            overhead = run["overhead_ms_per_task"] / 1000.0
            sim = simulate(seconds, deps, workers, overhead, 0.0, run["merge_seconds"], priorities=priorities)
            row["recorded"] = _summary(graph, sim)
            row["recorded_task_s"] = round(sum(seconds), 2)
            row["recorded_in_ready_order_s"] = round(simulate(seconds, deps, workers, overhead, 0.0,
                                                              run["merge_seconds"], order="ready",
                                                              priorities=priorities)["total_s"], 2)
            row["recorded_without_priorities_s"] = round(simulate(seconds, deps, workers, overhead, 0.0,
                                                                  run["merge_seconds"])["total_s"], 2)
        sim = simulate([task_seconds(t, rates) for t in graph], deps, workers, rates["overhead_s_per_task"],
                       rates["setup_s"], rates["merge"] * player_frames, priorities=priorities)
        row["rates"] = _summary(graph, sim)
        result["runs"][workers] = row
    return result


def projection_lines(report: dict) -> list[str]:
    """The report's projection of the match: the wave model's (:func:`project`) and, when the report has it, the
    simulated graph's (:func:`simulated_projection`) with the simulator's check against the bench's runs."""
    p = {int(k): v for k, v in report["projected_match"].items()}
    plan, rates = report["match_plan"], report["rates_s_per_frame"]
    lines = [f"Projected wall time of a 90-minute, 22-player match ({MATCH_PLAYER_FRAMES:,} player-frames) with "
             f"run_chunked's defaults (initial windows of {plan['initial_frames'] or plan['chunk_frames']} frames, "
             f"{'all players in one task' if plan['initial_frames'] else 'one task per player'}; optimisation "
             f"windows of {plan['chunk_frames']} frames, overlap {plan['overlap']}, lengths "
             f"refined on {plan['lengths_frames']} frames per player, eq. 1's halo {plan['halo']}), **wave model**: "
             f"**{p[64]['total_s'] / 3600:.2f} h on 64 cores, {p[512]['total_s'] / 60:.1f} min on 512 cores** "
             f"({p[512]['tasks']} tasks); at the 2-worker efficiency measured here ({rates['efficiency']:.2f}, "
             f"on 2 shared cores) {p[64]['total_at_measured_efficiency_s'] / 3600:.2f} h and "
             f"{p[512]['total_at_measured_efficiency_s'] / 60:.1f} min.", "",
             "| cores | set-up s | initial s | sequence s | lengths s | optimise s | scheduling s | merge s | total | "
             "at measured efficiency |", "|---|---|---|---|---|---|---|---|---|---|"]
    for cores, q in p.items():
        lines.append(f"| {cores} | {q['setup_s']} | {q['initial_s']} | {q['sequence_s']} | {q['lengths_s']} | "
                     f"{q['optimise_s']} | {q['scheduling_s']} | {q['merge_s']} | {q['total_s'] / 60:.1f} min | "
                     f"{q['total_at_measured_efficiency_s'] / 60:.1f} min |")
    lines += ["", "Wave model: each stage in ceil(tasks / cores) waves of one task (its rate measured on 1 worker x "
              "its frames), the stages one after the other; the scheduler's round trip per task, serialised; the "
              "merge at the client at its measured rate per player-frame; one set-up per worker. "
              + (f"The sequence stage: {math.ceil(MATCH_FRAMES / plan['sequence_frames'])} blocks per player, each "
                 f"as long as the longest block measured above ({rates['sequence_block_s']:.1f} s)."
                 if rates.get("sequence_block_s") and plan.get("sequence_frames") else
                 "The sequence task is one per player over his whole track (135,000 frames).")]
    s = report.get("simulated_match")
    if s and "cores" in s:
        q = {int(k): v for k, v in s["cores"].items()}
        kinds = ", ".join(f"{v['tasks']} {k.replace('_', ' ')} of "
                          f"{'/'.join(format(x, 'g') for x in v['seconds_each'])} s" for k, v in s["kinds"].items())
        plan_s = s.get("planning")
        lines += ["", f"**Simulated on the task graph** run_chunked submits for the match (recorded from "
                  f"run_chunked itself with a client that runs nothing: {s['tasks']} tasks, {s['dependencies']} "
                  f"dependencies; {kinds}), on a list scheduler: any ready task starts on a free worker, the one of "
                  f"highest priority first ({s.get('priorities', 1)} distinct priorities: run_chunked's, each task's "
                  f"estimated seconds and the longest chain of them after it), earlier submissions first among "
                  f"equals, no barrier between stages; the round trip per task serialised at the "
                  f"scheduler, one set-up per worker, the merge after the last task, as above: "
                  f"**{q[64]['total_s'] / 3600:.2f} h on 64 cores, {q[512]['total_s'] / 60:.1f} min on 512 cores** "
                  f"(wave model {p[64]['total_s'] / 3600:.2f} h and {p[512]['total_s'] / 60:.1f} min"
                  + (f"; without the priorities, in submission order, {q[64]['total_without_priorities_s'] / 3600:.2f} "
                     f"h and {q[512]['total_without_priorities_s'] / 60:.1f} min"
                     if "total_without_priorities_s" in q[512] else "")
                  + f"); at the measured efficiency {q[64]['total_at_measured_efficiency_s'] / 3600:.2f} h and "
                  f"{q[512]['total_at_measured_efficiency_s'] / 60:.1f} min. In ready order among equal priorities "
                  f"(the task ready first goes first) {q[64]['total_in_ready_order_s'] / 3600:.2f} h and "
                  f"{q[512]['total_in_ready_order_s'] / 60:.1f} min. Lower bound: the longer of the graph's critical "
                  f"path and its core seconds over the cores, plus the merge."
                  + (f" Neither model counts the client's planning before its first task (run_chunked plans the "
                     f"whole graph, the masks' fingerprints of every initial window among it, before it submits, for "
                     f"the priorities): {plan_s['first_task_s']} s here with the match's masks absent "
                     f"({plan_s['all_tasks_s']} s to its last submission)." if plan_s else ""), "",
                  "| cores | wave model | simulated graph | without priorities | first optimise starts s (without) | "
                  "in ready order | at measured efficiency | with the client's planning | last initial ends s | "
                  "last sequence ends s | last lengths ends s | last optimise ends s | merge s | cores busy | "
                  "critical path s | lower bound |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for cores, r in q.items():
            st = r["stages"]
            lines.append(f"| {cores} | {p[cores]['total_s'] / 60:.1f} min | {r['total_s'] / 60:.1f} min | "
                         + (f"{r['total_without_priorities_s'] / 60:.1f} min | " if "total_without_priorities_s" in r
                            else "- | ")
                         + f"{st.get('optimise', {}).get('first_start_s', '-')} "
                         f"({r.get('first_optimise_without_priorities_s', '-')}) | "
                         f"{r['total_in_ready_order_s'] / 60:.1f} min | "
                         f"{r['total_at_measured_efficiency_s'] / 60:.1f} min | "
                         + (f"{r['total_with_planning_s'] / 60:.1f} min | " if "total_with_planning_s" in r else "- | ")
                         + " | ".join(str(st.get(k, {}).get("last_end_s", "-"))
                                      for k in ("initial", "sequence", "lengths", "optimise"))
                         + f" | {r['merge_s']} | {100 * r['cores_busy']:.0f} % | {r['critical_path_s']} | "
                         f"{r['lower_bound_s'] / 60:.1f} min |")
    elif s and "error" in s:
        lines += ["", f"The simulated projection failed: {s['error']}"]
    c = report.get("simulation_check")
    if c and "runs" in c:
        runs = {int(k): v for k, v in c["runs"].items()}
        parts = []
        for w, r in sorted(runs.items()):
            rec = (f"{r['recorded']['total_s']:.1f} s with the task seconds it recorded ({r['recorded_task_s']:.1f} s "
                   f"of tasks; {r['recorded_in_ready_order_s']:.1f} s in ready order"
                   + (f", {r['recorded_without_priorities_s']:.1f} s without the priorities"
                      if "recorded_without_priorities_s" in r else "") + "), " if "recorded" in r else "")
            parts.append(f"{w} worker{'s' if w > 1 else ''}: measured {r['measured_s']} s, simulated {rec}"
                         f"{r['rates']['total_s']:.1f} s from the 1-worker rates")
        lines += ["", f"The simulator on the bench's own runs ({c['tasks']} tasks recorded from run_chunked on the "
                  f"bench capture, the parts' names those of the runs): " + "; ".join(parts) + ". The measured wall "
                  "time holds run_chunked's planning and the result read back too; on 2 shared cores the tasks ran "
                  "slower than on 1 worker (the measured efficiency), which the 1-worker rates leave out."]
    elif c and "error" in c:
        lines += ["", f"The simulator's check against the bench's runs failed: {c['error']}"]
    return lines


def add_simulation(report: dict, out: Path, module: str, like: Path | None = None) -> None:
    """``report``'s simulated projection (``simulated_match``) and the simulator's check against the bench's runs
    under ``out`` (``simulation_check``), each an {"error": ...} when it fails (a measured run is not lost)."""
    import traceback

    for name, make in (("simulated_match", lambda: simulated_projection(report["rates_s_per_frame"],
                                                                         report["match_plan"], module, like=like)),
                       ("simulation_check", lambda: simulation_check(report, out, module))):
        try:
            report[name] = make()
        except Exception as exc:  # noqa: BLE001 - reported, the rest of the report stands
            traceback.print_exc()
            report[name] = {"error": f"{type(exc).__name__}: {exc}"}


def reproject(source: Path, out: Path, copy: bool = True) -> int:
    """The projection recomputed from a finished bench's ``source``/report.json (its rates and plan; the parts of
    its runs for the simulator's check), written with that report's markdown, its projection replaced, to
    ``out``/report.json and report.md (and bench/out/chunked.md with ``copy``)."""
    report = json.loads((Path(source) / "report.json").read_text())
    module = report.get("module") or "addon.core.estimate.chunked"
    report["projected_match"] = {cores: project(report["rates_s_per_frame"], report["match_plan"], cores)
                                 for cores in (64, 512)}
    like = Path(report["capture"]) if (Path(report["capture"]) / "capture.json").is_file() else None
    add_simulation(report, Path(source), module, like)
    text = (Path(source) / "report.md").read_text().split("\n")
    at = next(k for k, line in enumerate(text) if line.startswith("Projected wall time of a 90-minute"))
    end = next((k for k in range(at, len(text)) if text[k].startswith("## ")), len(text))
    while end > at and not text[end - 1].strip():
        end -= 1
    lines = text[:at] + projection_lines(report) + text[end:]
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    (out / "report.md").write_text("\n".join(lines))
    if copy:
        (REPO / "bench" / "out" / "chunked.md").write_text("\n".join(lines))
    print("\n".join(projection_lines(report)))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    default_db = REPO / "bench" / "out" / "bench.stpdb"
    if not (default_db / "header.json").is_file():
        default_db = REPO / "bench" / "out" / "speed" / "heldout.stpdb"
    parser.add_argument("--database", type=Path, default=default_db)
    parser.add_argument("--players", type=int, default=4)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--chunk-frames", type=int, default=100)
    parser.add_argument("--overlap", type=int, default=10)
    parser.add_argument("--lengths-frames", type=int, default=100)
    parser.add_argument("--initial-frames", type=int, default=100)
    parser.add_argument("--module", default="addon.core.estimate.chunked")
    parser.add_argument("--repeat", type=int, default=2,
                        help="pairs of one process and chunked on 1 worker, run one after the other (the per-core "
                             "cost is their median ratio, reported with its spread)")
    parser.add_argument("--long-track", type=int, nargs="*", default=[2700, 13500],
                        help="also time the sequence task of one player over tracks of these many frames (his "
                             "initial parts repeated) for its rate and memory at a match's length (none: skip)")
    parser.add_argument("--out", type=Path, default=REPO / "bench" / "out" / "chunked")
    parser.add_argument("--no-copy", action="store_true", help="do not copy the report to bench/out/chunked.md")
    parser.add_argument("--no-energies", action="store_true",
                        help="skip eq. 4's comparison per window (bench.bench_chunked_energy)")
    parser.add_argument("--from-report", type=Path, metavar="DIR",
                        help="measure nothing: from DIR/report.json (and the parts of its runs under DIR) recompute "
                             "the projection, the wave model's and the simulated graph's, into OUT/report.json and "
                             "OUT/report.md (DIR/report.md with its projection replaced)")
    args = parser.parse_args(argv)
    global np
    import numpy as np

    if args.from_report:
        return reproject(args.from_report, args.out, copy=not args.no_copy)

    from addon.core.capture.format import Capture
    from addon.core.estimate.matching import frame_ratio, window_offsets
    from addon.core.estimate.settings import EstimateSettings
    from addon.core.results.joints import read_joints
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    chunked = importlib.import_module(args.module)
    if not (args.database / "header.json").is_file():
        print(f"error: no database at {args.database} (make bench builds one, or pass --database)", file=sys.stderr)
        return 2
    capture = args.out / f"capture-{args.players}x{args.frames}"
    if not (capture / "capture.json").is_file():
        players = [player_spec(PlayerSpec, k) for k in range(args.players)]
        generate_capture(CaptureSpec(players, n_frames=args.frames, n_cameras=2, seed=11, footage=None), capture)
    truth = read_joints(capture / "gt.json")
    opened = Capture.open(capture)
    halo = int(np.abs(window_offsets(EstimateSettings().window, frame_ratio(opened.fps, 25.0, EstimateSettings().window))).max())
    chunked.quiet_workers()
    database = str(args.database.resolve())

    kwargs = {"chunk_frames": args.chunk_frames, "overlap": args.overlap}
    if "lengths_frames" in chunked.run_chunked.__code__.co_varnames:
        kwargs["lengths_frames"] = args.lengths_frames
    if "initial_frames" in chunked.run_chunked.__code__.co_varnames:
        kwargs["initial_frames"] = args.initial_frames

    def one_process(name: str) -> tuple[dict, dict, Path]:
        """The baseline in a fresh 1-worker cluster: (its seconds and peak, its worker's memory, its result)."""
        out = args.out / name / "result.json"
        shutil.rmtree(out.parent, ignore_errors=True)
        out.parent.mkdir(parents=True)
        cluster, client = _cluster(1)
        try:
            done = client.submit(_one_process, str(capture), str(out), database, pure=False).result()
            memory = list(client.run(_memory_now, database).values())[0]
        finally:
            client.close()
            cluster.close()
        joints = read_joints(out)
        done["player_frames"] = sum(len(t.frames) for t in joints.players.values())
        done["s_per_player_frame"] = done["seconds"] / done["player_frames"]
        done["stages"] = one_process_stages(joints, done["seconds"])
        print(f"one process ({name}): {done['seconds']:.1f} s, {done['s_per_player_frame']:.4f} s per player-frame",
              file=sys.stderr)
        return done, memory, out

    def chunked_run(workers: int, name: str) -> tuple[dict, dict]:
        """run_chunked from empty parts in a fresh cluster of ``workers``: (its row, its summary)."""
        parts = args.out / name
        shutil.rmtree(parts, ignore_errors=True)
        parts.mkdir(parents=True)
        cluster, client = _cluster(workers)
        try:
            started = time.perf_counter()
            summary = chunked.run_chunked(capture, parts / "result.json", args.database, client, **kwargs)
            seconds = time.perf_counter() - started
            memory = list(client.run(_memory_now, database).values())
            n_trivial = 400
            t0 = time.perf_counter()
            client.gather(client.map(_noop, range(n_trivial), pure=False))
            overhead = (time.perf_counter() - t0) / n_trivial
            setup = max(client.run(_setup_seconds, args.module, database).values())
        finally:
            client.close()
            cluster.close()
        fitted = sum(len(t.frames) for t in summary["joints"].players.values())
        row = {"seconds": round(seconds, 1), "player_frames": fitted,
               "player_frames_per_s": round(fitted / seconds, 2), "tasks": summary["tasks"],
               "task_seconds": round(summary["task_seconds"], 1),
               "merge_seconds": round(summary.get("merge_seconds", float("nan")), 4),
               "overhead_ms_per_task": round(1000 * overhead, 2), "setup_s": round(setup, 2),
               "peak_rss_mb_per_worker": [m["peak_mb"] for m in memory],
               "private_mb_per_worker": [m["private_mb"] for m in memory],
               "database_mapped_mb_per_worker": [m["database_mapped_mb"] for m in memory],
               "stages": {k: {kk: round(vv, 3) if isinstance(vv, float) else vv for kk, vv in v.items()}
                          for k, v in stages_from_parts(Path(str(parts / "result.json") + ".parts"),
                                                        opened.frame_start, opened.frame_end, halo).items()}}
        print(f"{workers} worker(s) ({name}): {row}", file=sys.stderr)
        return row, summary

    # 1, 2. one process and chunked on 1 worker, one after the other --repeat times: on this shared machine one
    # process's own time swings by a fifth from run to run, so the per-core cost is taken per pair (each chunked
    # run against the one process just before it) and reported with its spread
    pairs, rows, summaries = [], {}, {}
    for k in range(args.repeat):
        tag = "" if k == 0 else f"-{k + 1}"  # the first pair stays where bench.bench_chunked_energy reads it
        done, memory, out = one_process("single" + tag)
        row, summary = chunked_run(1, "run-1" + tag)
        pairs.append((done, row))
        if k == 0:
            base, base_memory, single_out, summaries[1] = done, memory, out, summary
        else:  # only their times are kept
            shutil.rmtree(out.parent, ignore_errors=True)
            shutil.rmtree(args.out / ("run-1" + tag), ignore_errors=True)
    rows[1] = pairs[0][1]
    # 3. chunked on 2 workers
    rows[2], summaries[2] = chunked_run(2, "run-2")
    single = read_joints(single_out)
    player_frames = base["player_frames"]

    # the sequence task over long tracks: one player's track of a whole match is 135,000 frames; whole, and (the
    # longest track) in run_chunked's blocks, each block in the same fresh worker one after the other
    long_rows, block_rows, agreement = [], [], {}
    run1_parts = Path(str(args.out / "run-1" / "result.json") + ".parts")
    player_parts = sorted(str(p) for p in run1_parts.glob("initial-p1-*.npz"))
    has_blocks = hasattr(chunked, "sequence_blocks")
    for n in args.long_track:
        scratch = args.out / f"long-{n}"
        shutil.rmtree(scratch, ignore_errors=True)
        scratch.mkdir(parents=True)
        tiled = _tile(args.module, player_parts, n, str(scratch))
        cluster, client = _cluster(1)
        try:
            row = client.submit(_long_sequence, args.module, str(capture), database, tiled, str(scratch),
                                pure=False).result()
        finally:
            client.close()
            cluster.close()
        long_rows.append(row)
        print(f"sequence task over {row['frames']} frames: {row}", file=sys.stderr)
        if has_blocks and n == max(args.long_track):
            defaults = dict(zip(chunked.run_chunked.__code__.co_varnames[:chunked.run_chunked.__code__.co_argcount][
                -len(chunked.run_chunked.__defaults__):], chunked.run_chunked.__defaults__))
            blocks = chunked.sequence_blocks(tiled[0][0], tiled[-1][1], defaults["sequence_frames"],
                                             defaults["initial_frames"])
            cluster, client = _cluster(1)
            try:
                for block in blocks:
                    row = client.submit(_long_sequence, args.module, str(capture), database, tiled, str(scratch),
                                        block, defaults["sequence_overlap"], pure=False).result()
                    row["block"] = list(block)
                    block_rows.append(row)
                    print(f"sequence block {block}: {row}", file=sys.stderr)
            finally:
                client.close()
                cluster.close()
            agreement = _agreement(args.module, long_rows[-1]["part"], [r["part"] for r in block_rows])
            agreement.update({"sequence_frames": defaults["sequence_frames"],
                              "sequence_overlap": defaults["sequence_overlap"]})
            print(f"blocks against the whole track: {agreement}", file=sys.stderr)
        shutil.rmtree(scratch, ignore_errors=True)

    # accuracy: against one process and against the truth (the 1-worker run; both runs write the same parts)
    joints = summaries[1]["joints"]
    seams = np.arange(opened.frame_start, opened.frame_end + 1, args.chunk_frames)[1:]
    accuracy = {}
    for stage in ("initial", "consistent", "final"):
        d = _distances(single, joints, stage)
        row = {"mean_mm": round(float(np.mean(np.concatenate([v for _f, v in d.values()]))), 3),
               "max_mm": round(float(np.max(np.concatenate([v for _f, v in d.values()]))), 3),
               "per_player_mean_mm": {pid: round(float(v.mean()), 2) for pid, (_f, v) in d.items()}}
        if stage == "final" and len(seams):
            near = {pid: np.min(np.abs(f[:, None] - seams[None] + 0.5), axis=1) <= SEAM_REACH for pid, (f, _v) in d.items()}
            row["at_seams_mm"] = round(float(np.mean(np.concatenate([v[near[p]] for p, (_f, v) in d.items()]))), 2)
            row["away_from_seams_mm"] = round(float(np.mean(np.concatenate([v[~near[p]] for p, (_f, v) in d.items()]))), 2)
        one, many = _mpjpe(single, truth, stage), _mpjpe(joints, truth, stage)
        row["truth_one_process_mm"] = round(float(np.mean(list(one.values()))), 2)
        row["truth_chunked_mm"] = round(float(np.mean(list(many.values()))), 2)
        row["truth_per_player_mm"] = {pid: [round(one[pid], 1), round(many[pid], 1)] for pid in one}
        accuracy[stage] = row
    final_lengths = {pid: np.asarray(t.extra["final"]["bone_lengths"]) for pid, t in joints.players.items()}
    single_lengths = {pid: np.asarray(t.extra["final"]["bone_lengths"]) for pid, t in single.players.items()}
    accuracy["bone_lengths_mm"] = {pid: round(float(np.abs(final_lengths[pid] - single_lengths[pid]).max() * 1e3), 1)
                                   for pid in single_lengths if pid in final_lengths}
    # the paired comparison against the truth, with each fit's eq. 4 over the player's whole track
    pairing = paired(single, joints, truth, np.arange(opened.frame_start, opened.frame_end + 1, args.chunk_frames))
    if not args.no_energies:
        for pid, (e1, ec) in track_energies(single, joints, run1_parts, capture, args.database).items():
            pairing["players"][pid].update(energy_one_process=round(e1, 5), energy_chunked=round(ec, 5))
    accuracy["paired"] = pairing

    # the per-core cost and the projection
    one = rows[1]
    ratios = [r["seconds"] / b["seconds"] for b, r in pairs]
    ratio = float(np.median(ratios))
    speedup = rows[2]["player_frames_per_s"] / one["player_frames_per_s"]
    stages = one["stages"]
    defaults = chunked.run_chunked.__defaults__
    names = chunked.run_chunked.__code__.co_varnames[:chunked.run_chunked.__code__.co_argcount]
    given = dict(zip(names[-len(defaults):], defaults))
    plan = {"chunk_frames": given["chunk_frames"], "overlap": given["overlap"],
            "initial_frames": given.get("initial_frames"),
            "lengths_frames": given.get("lengths_frames", given["chunk_frames"] * math.ceil(MATCH_FRAMES / given["chunk_frames"])),
            "halo": halo, "sequence_frames": given.get("sequence_frames"),
            "sequence_overlap": given.get("sequence_overlap")}
    if "lengths_frames" not in given:  # the version before: every window refines the lengths (0 overlap), then the final pass
        plan["lengths_frames"] = MATCH_FRAMES

    def rates_of(run: dict) -> dict:
        """A 1-worker run's rates per frame of each kind of task, with what the projection takes from elsewhere."""
        st = run["stages"]

        def rate(kind: str) -> float:
            return st[kind]["seconds"] / max(st[kind]["frames"], 1) if kind in st else 0.0

        out = {"initial": (st["initial"]["seconds"] - run["setup_s"]) / max(st["initial"]["read_frames"], 1),
               "sequence": rate("sequence"), "lengths": rate("lengths"), "optimise": rate("optimise"),
               "optimise_warm": rate("optimise_warm"),
               "merge": (run["merge_seconds"] if math.isfinite(run["merge_seconds"]) else 0.0) / player_frames,
               "setup_s": run["setup_s"], "overhead_s_per_task": rows[2]["overhead_ms_per_task"] / 1000.0,
               "efficiency": min(1.0, speedup / 2)}
        if len(long_rows) >= 2:  # the sequence task's time and memory at a match's track, from two long tracks
            a, b = long_rows[-2], long_rows[-1]
            slope = (b["seconds"] - a["seconds"]) / (b["frames"] - a["frames"])
            out["sequence_match_s"] = b["seconds"] + slope * (MATCH_FRAMES - b["frames"])
            out["sequence_match_rss_mb"] = b["rss_mb"] + (b["rss_mb"] - a["rss_mb"]) / (b["frames"] - a["frames"]) * (
                MATCH_FRAMES - b["frames"])
        if block_rows:  # a match's blocks are as long as the longest measured here (each reads its overlap too)
            out["sequence_block_s"] = max(r["seconds"] for r in block_rows)
            out["sequence_block_rss_mb"] = max(r["rss_mb"] for r in block_rows)
        return out

    def projected_ratio_of(run: dict, baseline: dict, iterations_as_one_process: bool = False) -> float:
        """The match's core seconds at the default plan (set-ups left out) over one process's at its rate. With
        ``iterations_as_one_process``, the cold windows (lengths and optimise) take as many iterations per frame
        as one process took over its whole tracks, at the windows' measured seconds per iteration and frame: the
        bench's windows of about a hundred frames stop after fewer iterations than a track of 300, and a match's
        windows of 1000 frames may not."""
        rates = rates_of(run)
        if iterations_as_one_process:
            per_frame = baseline["stages"]["iteration_frames"] / baseline["stages"]["frames"]
            for kind in ("lengths", "optimise"):
                st = run["stages"].get(kind)
                if st and st.get("iteration_frames"):
                    rates[kind] = (st["optimise_s"] / st["iteration_frames"] * per_frame
                                   + (st["seconds"] - st["optimise_s"]) / st["frames"])
        core_s = project(rates, plan, 512)["core_seconds"] - 512 * run["setup_s"]
        return core_s / (MATCH_PLAYER_FRAMES * baseline["s_per_player_frame"])

    projection = {}
    if stages:
        rates = rates_of(one)
        for cores in (64, 512):
            projection[cores] = project(rates, plan, cores)
        projected_ratios = [projected_ratio_of(r, b) for b, r in pairs]
        projected_ratio = float(np.median(projected_ratios))
        same_iterations = [projected_ratio_of(r, b, True) for b, r in pairs]
    else:
        rates, projected_ratio, projected_ratios, same_iterations = {}, float("nan"), [], []
    report = {"capture": str(capture), "database": database, "players": args.players, "frames": args.frames,
              "module": args.module, "run_chunked": kwargs, "one_process": {k: round(v, 4) if isinstance(v, float) else v for k, v in base.items()},
              "one_process_memory": base_memory, "runs": rows, "per_core_cost_ratio": round(ratio, 3),
              "per_core_cost_ratios": [round(x, 3) for x in ratios],
              "pairs": [{"one_process_s": round(b["seconds"], 1), "chunked_1_worker_s": r["seconds"],
                         "one_process_stages": b["stages"], "chunked_stages": r["stages"]} for b, r in pairs],
              "speedup_2_workers": round(speedup, 2), "accuracy": accuracy, "rates_s_per_frame": rates,
              "match_plan": plan, "projected_match": projection, "long_tracks": long_rows,
              "sequence_blocks": block_rows, "blocks_against_whole": agreement,
              "projected_match_per_core_cost_ratio": round(projected_ratio, 3),
              "projected_match_per_core_cost_ratios": [round(x, 3) for x in projected_ratios],
              "projected_match_per_core_cost_ratios_at_one_process_iterations": [round(x, 3) for x in same_iterations],
              "load_average": os.getloadavg()}
    if projection:
        add_simulation(report, args.out, args.module, capture)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    f = accuracy["final"]
    lines = ["# Chunked estimation on Dask against one process (issue 23, item 5)", "",
             f"`flock /tmp/cpu.lock .venv/bin/python -m bench.bench_chunked --database {args.database} --players "
             f"{args.players} --frames {args.frames} --chunk-frames {args.chunk_frames} --overlap {args.overlap} "
             f"--lengths-frames {args.lengths_frames} --initial-frames {args.initial_frames}` (module `{args.module}`): {args.players} players x {args.frames} "
             f"frames, 2 cameras, default settings. Every run in fresh single-threaded worker processes; 1-minute "
             f"load average at the end {os.getloadavg()[0]:.2f} (2 cores, shared).", "",
             "| run | wall s | s per player-frame | tasks | task s (sum) | peak MB per worker | private MB | database pages MB |",
             "|---|---|---|---|---|---|---|---|",
             f"| one process | {base['seconds']:.1f} | {base['s_per_player_frame']:.4f} | 1 | {base['seconds']:.1f} | "
             f"{base_memory['peak_mb']} | {base_memory['private_mb']} | {base_memory['database_mapped_mb']} |"]
    for w, r in rows.items():
        lines.append(f"| chunked, {w} worker{'s' if w > 1 else ''} | {r['seconds']} | {r['seconds'] / r['player_frames'] * w:.4f} "
                     f"(per core) | {r['tasks']} | {r['task_seconds']} | {', '.join(map(str, r['peak_rss_mb_per_worker']))} | "
                     f"{', '.join(map(str, r['private_mb_per_worker']))} | {', '.join(map(str, r['database_mapped_mb_per_worker']))} |")

    def spread(xs: list) -> str:
        return f"{min(xs):.2f}-{max(xs):.2f}" if len(xs) > 1 else f"{xs[0]:.2f}"

    lines += ["", f"**Per-core cost: {ratio:.2f}x one process** (median of {len(ratios)} pairs, {spread(ratios)}: each "
              f"1-worker run's wall time over that of the one process run just before it; one process took "
              f"{', '.join(format(b['seconds'], '.1f') for b, _r in pairs)} s, chunked "
              f"{', '.join(str(r['seconds']) for _b, r in pairs)} s). **At the match's window plan below, projected "
              f"{projected_ratio:.2f}x** ({spread(projected_ratios) if projected_ratios else '-'}; "
              f"{spread(same_iterations) if same_iterations else '-'} if its cold windows took as many iterations "
              f"per frame as one process over its whole tracks). Speed-up on 2 workers: {speedup:.2f}x.", ""]
    if stages:
        lines += ["| task | tasks | seconds | frames | s per frame | optimiser s | iterations x frames |",
                  "|---|---|---|---|---|---|---|"]
        for kind, st in stages.items():
            lines.append(f"| {kind} | {st['tasks']} | {st['seconds']} | {st['frames']} | "
                         f"{st['seconds'] / max(st['frames'], 1):.4f} | {st.get('optimise_s', '-')} | "
                         f"{st.get('iteration_frames', '-')} |")
        lines += ["", f"Worker set-up (database memory-mapped, matcher, prior, template; once per worker): {one['setup_s']} s. "
                  f"Merge and result.json at the client: {one['merge_seconds']} s "
                  f"({1e6 * one['merge_seconds'] / player_frames:.0f} us per player-frame). Scheduling round trip per task: "
                  f"{rows[2]['overhead_ms_per_task']} ms. Wall time outside the tasks (planning, scheduling, merge): "
                  f"{one['seconds'] - sum(st['seconds'] for st in stages.values()):.1f} s.", "",
                  "The same seconds by stage in each pair (one process from its result.json: observe = the masks "
                  "decoded, initial = eq. 1 and the lift, other = the database opened and verified, matcher, prior, "
                  "template, views, result.json; chunked: each kind's task seconds, the initial tasks' decode "
                  "included, and its wall time outside the tasks):", "",
                  "| pair | run | wall s | observe + initial s | sequence / consistency s | lengths s | optimise s "
                  "| of which eq. 4's optimiser s | iterations x frames | other s |", "|---|---|---|---|---|---|---|---|---|---|"]
        for k, (b, r) in enumerate(pairs, 1):
            o, c = b["stages"], r["stages"]
            lines.append(f"| {k} | one process | {b['seconds']:.1f} | {o['observe_s'] + o['initial_s']:.1f} | "
                         f"{o['consistency_s']:.1f} | - | {o['optimise_s']:.1f} | {o['optimise_s']:.1f} | "
                         f"{o['iteration_frames']} | {o['other_s']:.1f} |")
            ln = c.get("lengths", {})
            opt = {k: sum(c.get(kind, {}).get(k, 0) for kind in ("optimise", "optimise_warm"))
                   for k in ("seconds", "optimise_s", "iteration_frames")}
            lines.append(f"| {k} | chunked, 1 worker | {r['seconds']} | {c['initial']['seconds']:.1f} | "
                         f"{c.get('sequence', {}).get('seconds', 0.0):.1f} | {ln.get('seconds', 0.0):.1f} | "
                         f"{opt.get('seconds', 0.0):.1f} | {ln.get('optimise_s', 0.0) + opt.get('optimise_s', 0.0):.1f} "
                         f"(lengths and optimise) | {ln.get('iteration_frames', 0) + opt.get('iteration_frames', 0)} | "
                         f"{r['seconds'] - sum(st['seconds'] for st in c.values()):.1f} |")
        lines.append("")
    lines += ["| stage | mean mm to one process | max mm | MPJPE one process | MPJPE chunked |", "|---|---|---|---|---|"]
    for stage in ("initial", "consistent", "final"):
        a = accuracy[stage]
        lines.append(f"| {stage} | {a['mean_mm']} | {a['max_mm']} | {a['truth_one_process_mm']} | {a['truth_chunked_mm']} |")
    lines += ["", f"Final stage to one process: {f.get('at_seams_mm', '-')} mm within {SEAM_REACH} frames of a seam, "
              f"{f.get('away_from_seams_mm', '-')} mm away from them; per player {f['per_player_mean_mm']}. Bone lengths "
              f"against one process's (largest difference, mm): {accuracy['bone_lengths_mm']}. Pelvis-relative MPJPE per "
              f"player (one process, chunked): {f['truth_per_player_mm']}.", ""]
    pr = accuracy["paired"]

    def summary_text(x: dict) -> str:
        return (f"mean {x['mean_mm']:+.2f} mm" + (f", sd {x['sd_mm']:.2f}, 95 % interval {x['ci95_mm'][0]:+.2f} to "
                                                  f"{x['ci95_mm'][1]:+.2f}" if "sd_mm" in x else "")
                + f"; chunked nearer the truth on {x['chunked_better']} of {x['n']}")

    lines += ["Paired against the truth (final stage, pelvis-relative MPJPE on the frames both fitted; difference = "
              "chunked - one process; eq. 4 per frame over the player's whole track, each fit with its own lengths, "
              "girth and shifts, the chunked fit across its seams):", "",
              "| player | frames | MPJPE one process | MPJPE chunked | difference | mm apart | eq. 4 one process | "
              "eq. 4 chunked |", "|---|---|---|---|---|---|---|---|"]
    for pid, r in pr["players"].items():
        lines.append(f"| {pid} | {r['frames']} | {r['one_process_mm']} | {r['chunked_mm']} | {r['difference_mm']:+.2f} | "
                     f"{r['apart_mm']} | {r.get('energy_one_process', '-')} | {r.get('energy_chunked', '-')} |")
    lines += ["", f"Over players: {summary_text(pr['players_summary'])}. Over player-windows of {args.chunk_frames} "
              f"frames: {summary_text(pr['windows_summary'])}; per window (player, first frame: one process, "
              f"chunked, difference): " + "; ".join(f"{w['player']}@{w['window']}: {w['one_process_mm']}, "
                                                   f"{w['chunked_mm']}, {w['difference_mm']:+.2f}"
                                                   for w in pr["windows"]) + ".", ""]
    if long_rows:
        lines += ["| sequence task over | seconds | peak MB of its worker |", "|---|---|---|"]
        for row in long_rows:
            lines.append(f"| {row['frames']} frames | {row['seconds']:.1f} | {row['rss_mb']:.0f} |")
        if "sequence_match_rss_mb" in rates:
            lines += ["", f"A whole match's track ({MATCH_FRAMES:,} frames) in one task, extrapolated linearly: "
                      f"{rates['sequence_match_s']:.0f} s and {rates['sequence_match_rss_mb']:.0f} MB."]
        lines.append("")
    if block_rows:
        ag = agreement
        lines += [f"The sequence stage in run_chunked's blocks of {ag['sequence_frames']} frames, each reading "
                  f"{ag['sequence_overlap']} frames into its neighbours, over the {long_rows[-1]['frames']}-frame "
                  f"track (the blocks one after the other in one fresh worker; its peak after each):", "",
                  "| block | frames read | seconds | peak MB of its worker |", "|---|---|---|---|"]
        for row in block_rows:
            lines.append(f"| {row['block'][0]}-{row['block'][1]} | {row['read_frames']} | {row['seconds']:.1f} | "
                         f"{row['rss_mb']:.0f} |")
        if ag.get("same_frames"):
            lines += ["", f"Against the whole track's choice: {ag['differing_frames']} of {ag['frames']} frames take "
                      f"another combination or labelling; largest joint difference {ag['max_mm']} mm; robust bone "
                      f"lengths differ by at most {ag['lengths_mm']} mm.", ""]
        else:
            lines += ["", "The blocks and the whole track report different frames.", ""]
    if projection:
        lines += projection_lines(report)
    if not args.no_energies:  # why the final stage is where it is: each window's eq. 4 against one process's poses
        from bench.bench_chunked_energy import compare

        rows_e, lines_e = compare(args.out / "run-1", single_out, capture, args.database)
        report["window_energies"] = rows_e
        (args.out / "report.json").write_text(json.dumps(report, indent=1, default=float))
        history = {pid: t.extra["final"].get("energy_history", [])[-3:] for pid, t in single.players.items()}
        lines += ["", "## Eq. 4 per window against one process (bench.bench_chunked_energy)", "",
                  "Each window's fit (its overlap included; its fixed lengths, girth and camera shifts) against one "
                  "process's final poses on the same frames (its own lengths, girth and shifts; then the window's):",
                  ""] + lines_e + ["", f"One process's energy per frame over its last three iterations (of "
                                      f"{EstimateSettings().iterations}): {history}."]
    (args.out / "report.md").write_text("\n".join(lines) + "\n")
    if not args.no_copy:
        (REPO / "bench" / "out" / "chunked.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
