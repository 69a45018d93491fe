"""Building pose databases with Blender: the build plan's motions skinned on the template, rendered from many views.

This is the add-on's own builder (the "Build Pose Database" operator and the
headless ``database_builder.build`` command both call it); what it renders is
decided in :mod:`..core.database.build_plan` and laid out as a database by
:mod:`..core.database.assemble`. The build is a generator, :func:`build_steps`,
that yields after every rendered frame, so a modal operator can run it in
slices and cancel it; :func:`build_database` runs it to the end. Every clip is
rendered into its own chunk under the work folder (:mod:`..core.database.chunks`):
an interrupted build keeps the finished chunks and continues from there. An
up-to-date database (same sources, settings and builder version) is left alone.
"""
from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.database.assemble import append_chunks, assemble, result_sequences
from ..core.database.build_plan import (BUILDS, ROOT, BuildConfig, Motion, ViewRig, appended_build,
                                        config_from_header, donor_lengths, fitted_motion, load_motion, mirrored_fit,
                                        plan_build, resolve_clip)
from ..core.database.bvh import file_checksum
from ..core.database.chunks import empty_chunk, lock_work_folder, make_chunk, pose_entries, read_chunk, write_chunk
from ..core.database.format import PoseDatabase
from ..core.database.template import load_template
from ..core.errors import DatabaseError, SpacetimeError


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


def motion_steps(engines: Engines, config: BuildConfig, motion: Motion, keep: np.ndarray, keep_mirror: np.ndarray,
                 progress=None):
    """Generator over one clip's rendered frames; returns its chunk: the kept poses and kept mirrored poses."""
    from .engine import opencv_to_gl_projection

    rig = ViewRig(config)
    mirror_of = config.mirror_views()
    engine = engines.get(motion.build)
    width = BUILDS[motion.build][0]
    rows = {k: [] for k in ("bits", "joints2d", "mirror_bits", "mirror_joints2d")}
    for f in np.flatnonzero(keep | keep_mirror):
        scales = None if motion.scales is None else motion.scales[f]
        vertices = engine.posed_vertices(motion.rotations[f], motion.heads[f], scales, width)
        pelvis = motion.fit[f, 0]
        masks = engine.renderer.render(vertices, engine.body_template.triangles,
                                       opencv_to_gl_projection(rig.K, rig.R, rig.translations(pelvis), rig.width, rig.height))
        uv = rig.project(motion.fit[f], pelvis)
        if keep[f]:
            bits, joints2d = pose_entries(masks, uv, rig.width, False)
            rows["bits"].append(bits)
            rows["joints2d"].append(joints2d)
        if keep_mirror[f]:
            bits, joints2d = pose_entries(masks[mirror_of], uv[mirror_of], rig.width, True)
            rows["mirror_bits"].append(bits)
            rows["mirror_joints2d"].append(joints2d)
        if progress:
            progress(1)
        yield
    return make_chunk(rows, len(rig.R), motion.fit, mirrored_fit(motion.fit), keep, keep_mirror)


def render_clip(engines: Engines, config: BuildConfig, clip_path: Path, progress=None) -> dict:
    """Every frame of one clip from every view (nothing pruned), on the config's first build."""
    motion = load_motion(config, Path(clip_path), config.builds[0], engines.template)
    everything = np.ones(len(motion.fit), bool)
    return run_to_end(motion_steps(engines, config, motion, everything, everything & config.mirror, progress))


def start_engine(config: BuildConfig | None = None) -> Engines:
    """Blender bodies of the template in a scene of their own, and an offscreen renderer."""
    return Engines(config or BuildConfig(clips=[]))


def render_chunks(job_path: Path) -> None:
    """A worker process of a parallel build: render the chunks listed in a job file (see :func:`_render_parallel`)."""
    job = json.loads(Path(job_path).read_text())
    config = BuildConfig.from_dict(job["config"])
    clips = [resolve_clip(c) for c in config.clips]
    donors = dict(donor_lengths(config, clips)) if any(t["donor"] for t in job["tasks"]) else {}
    engines = Engines(config)
    try:
        for task in job["tasks"]:
            donor = task["donor"]
            motion = load_motion(config, Path(task["clip"]), task["build"], engines.template,
                                 (donor, donors[donor]) if donor else None)
            keep, keep_mirror = np.array(task["keep"], bool), np.array(task["keep_mirror"], bool)
            write_chunk(Path(task["chunk"]), run_to_end(motion_steps(engines, config, motion, keep, keep_mirror)))
    finally:
        engines.close()


# A worker process of a build on Dask keeps its Blender bodies from task to task: the Engines of the build config
# it last rendered for (keyed by the config's digest), and renders one clip at a time (one bpy per process).
_WORKER_ENGINES: dict[str, Engines] = {}
_WORKER_LOCK = threading.Lock()


def render_task(config: dict, digest: str, clip: str, sha256: str, build: str, donor, keep: np.ndarray,
                keep_mirror: np.ndarray) -> dict:
    """A Dask task of a build on a cluster (see :func:`_render_on_dask`): one clip's chunk, rendered in this worker
    process and returned to the client, which writes it. ``config`` is :func:`dataclasses.asdict` of the build's
    config, ``digest`` its digest on the client, ``donor`` None or (name, segment lengths) as :func:`load_motion`
    takes it. A worker whose checkout renders otherwise (another template or builder version, another copy of the
    clip) refuses the task."""
    import socket

    config = BuildConfig.from_dict(config)
    path = resolve_clip(clip)
    with _WORKER_LOCK:
        engines = _WORKER_ENGINES.get(digest)
        if engines is None:
            if config.digest() != digest:
                raise DatabaseError(f"the checkout on {socket.gethostname()} differs from the client's (the template "
                                    f"or the builder version): it would render other silhouettes")
            for old in _WORKER_ENGINES.values():
                old.close()
            _WORKER_ENGINES.clear()
            engines = _WORKER_ENGINES[digest] = Engines(config)
        if not path.is_file():
            raise DatabaseError(f"no such clip on {socket.gethostname()}: {path} (workers need the same checkout)")
        if file_checksum(path) != sha256:
            raise DatabaseError(f"{path} on {socket.gethostname()} differs from the client's copy")
        motion = load_motion(config, path, build, engines.template, donor)
        return run_to_end(motion_steps(engines, config, motion, np.asarray(keep, bool), np.asarray(keep_mirror, bool)))


def build_steps(config: BuildConfig, out: Path, work: Path | None = None, force: bool = False,
                progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print,
                jobs: int = 1, scheduler: str | None = None):
    """The build as a generator: yields after every frame (after every clip with ``jobs`` > 1 or a ``scheduler``);
    returns the database.

    Closing the generator early (a cancelled operator, Ctrl-C) keeps the finished clips' chunks, so the next
    build continues from there. ``jobs`` > 1 renders clips in that many processes (headless builds); a
    ``scheduler`` (``local:N`` or ``tcp://HOST:PORT``) renders them as Dask tasks, one per clip, on a cluster.
    """
    config.check()
    if scheduler is not None:
        from ..core.estimate.chunked import parse_scheduler

        if jobs > 1:
            raise DatabaseError(f"a build runs on a Dask scheduler or in {jobs} worker processes (jobs), not both")
        try:
            parse_scheduler(scheduler)  # a bad spec or a missing Dask fails now, not after the planning
        except SpacetimeError as exc:
            raise DatabaseError(str(exc)) from None
    out = Path(out)
    clips = [resolve_clip(c) for c in config.clips]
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
    lock = lock_work_folder(work, out)
    for stale in work.glob("*.partial.npz"):  # a chunk a killed build was writing: never complete, never read
        stale.unlink(missing_ok=True)
    engines = None
    started = time.monotonic()
    try:
        plan = plan_build(config, clips, log)
        frames_of = [plan.frames(i) for i in range(len(clips))]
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
            chunks[i] = read_chunk(path)
            if chunks[i] is not None:
                step(frames_of[i])
            elif frames_of[i]:
                todo.append(i)
            else:
                chunks[i] = empty_chunk(len(config.views()))
        if scheduler is not None and todo:
            def finished(i, chunk):
                write_chunk(chunk_paths[i], chunk)
                chunks[i] = chunk
                step(frames_of[i])

            yield from _render_on_dask(config, digest, clips, plan, todo, frames_of, finished, scheduler, log)
        elif jobs > 1 and len(todo) > 1:
            yield from _render_parallel(config, clips, plan, todo, chunk_paths, frames_of, step, jobs, work)
            for i in todo:
                chunks[i] = read_chunk(chunk_paths[i])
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
                write_chunk(chunk_paths[i], chunk)
                chunks[i] = chunk
        seconds = time.monotonic() - started
        db = assemble(config, plan, chunks, out, digest)
        shutil.rmtree(work, ignore_errors=True)
    finally:
        if engines is not None:
            engines.close()
        lock.close()
    log(f"{out}: {db.n_entries} entries ({db.n_poses} poses x {db.n_views} views) in {seconds:.0f} s")
    return db


def worker_environment() -> dict:
    """The environment of a build worker process, one of several sharing the cores: one BLAS thread, and one
    thread for Mesa's software rasteriser besides the worker's own (measured on 2 cores, 2 workers: 65.6 s for
    the 05_* clips against 74.0 s with Mesa's default of a thread per core and 69.0 s with none). A value the
    user set is kept."""
    return {**os.environ, "OPENBLAS_NUM_THREADS": "1", "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "1")}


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
                                           stdout=log, stderr=subprocess.STDOUT, env=worker_environment()),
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


def _render_on_dask(config, digest, clips, plan, todo, frames_of, finished, scheduler: str, log):
    """Render the clips ``todo`` as Dask tasks on ``scheduler``, one per clip (:func:`render_task`), longest first.

    A task returns its chunk to this process, where ``finished(i, chunk)`` writes it: the workers need no shared
    file system, only the same checkout. Yields while it waits. On an error, a cancel or Ctrl-C the outstanding
    tasks are cancelled and the client closed (with a ``local:N`` cluster's worker processes); finished chunks stay.
    """
    import uuid
    from dataclasses import asdict

    from distributed import as_completed

    from ..blender_env import blender_layer_call
    from ..core.estimate.chunked import close_client, local_client

    donors = dict(donor_lengths(config, clips)) if any(plan.donors[i] for i in todo) else {}
    payload = asdict(config)
    if scheduler.startswith("local:"):  # the LocalCluster's workers inherit it: see worker_environment
        os.environ.setdefault("LP_NUM_THREADS", "1")
    client = local_client(scheduler, quiet_logs=True)  # a task's error comes back as one line, below
    futures = {}
    try:
        if scheduler.startswith(("tcp://", "tls://")) and client.dashboard_link:
            log(f"Dask dashboard: {client.dashboard_link}")
        for i in sorted(todo, key=lambda i: -frames_of[i]):  # the longest first: no long clip left for the end
            donor = plan.donors[i]
            future = client.submit(blender_layer_call, "database_build", "render_task", payload, digest,
                                   config.clips[i], config.sources[i]["sha256"], plan.builds[i],
                                   (donor, donors[donor]) if donor else None, plan.keep[i], plan.keep_mirror[i],
                                   pure=False, key=f"render-{clips[i].stem}-{uuid.uuid4().hex[:8]}")
            futures[future] = i
        pending = as_completed(list(futures))
        while not pending.is_empty():
            for future in pending.next_batch(block=False):
                i = futures.pop(future)
                if future.status != "finished":
                    exc = future.exception() if future.status == "error" else f"the task was {future.status}"
                    text = " ".join(str(exc).split()) or type(exc).__name__
                    if not isinstance(exc, (str, DatabaseError)):
                        text = f"{type(exc).__name__}: {text}"
                    raise DatabaseError(f"rendering {clips[i].name} on {scheduler} failed: {text}")
                finished(i, future.result())
                future.release()
                yield  # after every clip, even when several came back at once: a cancel then keeps exactly those
            if futures:
                time.sleep(0.2)
                yield
    finally:
        if futures:
            try:
                client.cancel(list(futures))
            except Exception:  # the scheduler is gone: nothing left to cancel
                pass
        close_client(client)


def run_to_end(steps):
    """Drive a build generator to its end and return its value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def build_database(config: BuildConfig, out: Path, work: Path | None = None, force: bool = False,
                   progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print,
                   jobs: int = 1, scheduler: str | None = None) -> PoseDatabase:
    return run_to_end(build_steps(config, out, work, force, progress, log, jobs, scheduler))


# --------------------------------------------------------------------------- #
# Growing a database from fits
# --------------------------------------------------------------------------- #
def append_steps(db_path: Path, sequences: list[tuple[str, np.ndarray]], source_sha256: str = "",
                 progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print):
    """Add fitted pose sequences (name, (F, 15, 3) capture-format joints) to a database, as new clips.

    The template is posed from each fit (:func:`~addon.core.database.template.pose_from_fit`) on the database's
    average build and rendered with the database's own views (:func:`~addon.core.database.assemble.append_chunks`).
    """
    config = config_from_header(PoseDatabase.load(db_path).header)
    build = appended_build(config)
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
            motion = fitted_motion(name, build, engines.template, fit)
            everything = np.ones(len(fit), bool)
            chunk = yield from motion_steps(engines, config, motion, everything, ~everything, step)
            new.append((name, chunk))
    finally:
        engines.close()
    return append_chunks(Path(db_path), new, source_sha256, log)


def append_result(db_path: Path, result_path: Path, players: list[str] | None = None,
                  progress: Callable[[int, int], None] | None = None, log: Callable[[str], None] = print) -> PoseDatabase:
    """Add the fitted players of a ``result.json`` to a database (one clip per run of consecutive frames)."""
    steps = append_steps(Path(db_path), result_sequences(result_path, players), file_checksum(result_path), progress, log)
    return run_to_end(steps)
