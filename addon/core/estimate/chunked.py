"""A whole match in chunks: tasks over time windows, resumable, on a Dask cluster.

Four kinds of task, each writing its part atomically under ``RESULT.parts/`` keyed by a hash of its inputs and
settings, so that a rerun skips what is done and a task retried on another worker (its worker died) writes the
same file again, never a second copy:

1. **initial** (window of ``initial_frames``, every player): eq. 1 and the triangulation on the window's frames,
   each mask decoded once for all the players (as in one process), one part per player. The window is read with a
   halo of eq. 1's half window on both sides, so that every reported frame sees exactly the masks it sees in one
   process: the merged initial stage equals the single-process one. Each part keeps the decoded silhouettes of its
   frames too (each camera-frame's bit-packed crop and grid fit, :func:`pack_views`, a few hundred bytes for a
   broadcast player), from which the optimisation makes its views: no mask is decoded twice.
2. **sequence** (player): the sequence-level decisions, once per player over the whole track, from the initial
   parts: the global left/right labelling (the consistency stage's Viterbi over every candidate, as in one process)
   and the player's robust bone lengths (:func:`.optimise.robust_lengths` over the consistent poses). Cheap: no masks.
3. **lengths** (a few windows per player, :func:`lengths_windows`): eq. 4 on up to ``lengths_frames`` of the
   player's frames refines his bone lengths, as one process refines them over the whole sequence.
4. **optimise** (player x window of ``chunk_frames``): eq. 4 on the window plus ``overlap`` frames on both sides with the lengths fixed
   to the lengths windows' frame-weighted mean, so that every window fits the same skeleton. A frame's pose comes
   from the window it lies deepest in. A player whose track is one window is fitted in one pass with the lengths
   refined, which is the one-process optimisation itself.

Each worker opens the database once (memory-mapped) and makes its matcher, pose prior and template once, for all
the tasks it runs (:func:`_database`, keyed by the database's path).

The merge writes ``result.json`` as the single-process run does, and names the frames a failed task left out
(``missing``) with the reason. Nothing here imports Dask: :func:`run_chunked` takes any executor-like ``submit``,
and :mod:`addon.cli` makes a ``dask.distributed`` client only when ``--scheduler`` is given.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import time
import zlib
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .. import atomic
from ..capture.format import Capture
from ..errors import SpacetimeError
from .settings import EstimateSettings

PART_FORMAT = "spacetime-part/1"


@dataclass(frozen=True)
class Window:
    player: int
    start: int  # first frame it reports
    end: int  # last frame it reports


def plan_windows(capture: Capture, players: list[int], chunk_frames: int) -> list[Window]:
    """Every player's frames cut into windows of ``chunk_frames`` (the last one takes the remainder)."""
    if chunk_frames < 10:
        raise SpacetimeError(f"--chunk-frames must be at least 10 frames, not {chunk_frames}")
    out = []
    for pid in players:
        for start in range(capture.frame_start, capture.frame_end + 1, chunk_frames):
            out.append(Window(pid, start, min(start + chunk_frames - 1, capture.frame_end)))
    return out


def capture_fingerprint(capture: Capture, frames: range) -> str:
    """What a task's result depends on in the capture: its metadata and the masks of its frames (size, mtime)."""
    h = hashlib.sha256((capture.root / "capture.json").read_bytes())
    for cam in capture.cameras:
        for frame in frames:
            path = capture.mask_path(cam.name, frame)
            try:
                st = path.stat()
                h.update(f"{cam.name}/{frame}:{st.st_size}:{st.st_mtime_ns};".encode())
            except OSError:
                h.update(f"{cam.name}/{frame}:missing;".encode())
    return h.hexdigest()


def database_fingerprint(database: Path) -> str:
    header = json.loads((Path(database) / "header.json").read_text())
    return hashlib.sha256(json.dumps(header.get("arrays", {}), sort_keys=True).encode()).hexdigest()


def _key(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:24]


# -- parts on disk ---------------------------------------------------------------------------------------------- #
def save_part(path: Path, arrays: dict, meta: dict) -> None:
    """One npz (no pickles), written atomically; ``meta`` travels as JSON inside it with a checksum."""
    text = json.dumps({"format": PART_FORMAT, **meta})
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload["__meta__"] = np.frombuffer(text.encode(), dtype=np.uint8)
    payload["__crc__"] = np.array([zlib.crc32(text.encode())], dtype=np.int64)
    buffer = io.BytesIO()
    np.savez(buffer, **payload)
    atomic.write_bytes(path, buffer.getvalue())


def load_part(path: Path, fields=None) -> tuple[dict, dict] | None:
    """(arrays, meta), or None for a part that is missing or damaged (it is then computed again). ``fields``: read
    only the arrays it names (an npz reads each array on its own), e.g. no silhouette crops for the sequence task."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files
                      if fields is None or k in fields or k in ("__meta__", "__crc__")}
    except (OSError, ValueError, EOFError, zlib.error, KeyError):
        return None
    try:
        text = arrays.pop("__meta__").tobytes().decode()
        if int(arrays.pop("__crc__")[0]) != zlib.crc32(text.encode()):
            return None
        meta = json.loads(text)
    except (KeyError, ValueError, UnicodeDecodeError):
        return None
    return (arrays, meta) if meta.get("format") == PART_FORMAT else None


def _peak_rss_mb() -> float:
    try:
        import resource  # not on Windows: no peak memory there
    except ImportError:
        return 0.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kilobytes on Linux


# -- the tasks ---------------------------------------------------------------------------------------------------- #
# candidate_prior: E_DB of every candidate under every labelling, which the initial stage computes for its choice and
# the consistency stage needs again (kept, as one process keeps it: the sequence task does not compute it again)
_INITIAL_FIELDS = ("frames", "positions", "error", "entries", "shifts", "joints2d", "candidates", "candidate_error",
                   "candidate_shifts", "candidate_entries", "flips", "candidate_prior")
# what the optimisation's views need of each camera-frame, kept in the initial part (``view<c>_<field>``) so that no
# mask is decoded twice: the silhouette's crop (SilhouetteCrop, bit-packed) and its grid fit
_VIEW_FIELDS = ("frames", "grid", "valid", "fit", "box", "bits", "offsets")


def pack_views(observations: dict, player: int, cameras, frames) -> dict:
    """The initial stage's decoded silhouettes of ``player`` (:func:`.initial.observe`'s Observations, with their
    crops) over ``frames``, as arrays for its part: a few hundred bytes per broadcast camera-frame."""
    out = {}
    for c, cam in enumerate(cameras):
        obs = observations[player, cam.name]
        keep = [k for k in np.flatnonzero(np.isin(obs.frames, frames))
                if obs.crops is not None and obs.crops[k] is not None]
        crops = [obs.crops[k] for k in keep]
        n = len(keep)
        grid_bytes = (obs.query.grids.shape[1] * obs.query.grids.shape[2] + 7) // 8
        out[f"view{c}_frames"] = obs.frames[keep].astype(np.int64)
        out[f"view{c}_grid"] = (np.packbits(obs.query.grids[keep].reshape(n, -1), axis=1) if n
                                else np.zeros((0, grid_bytes), np.uint8))
        out[f"view{c}_valid"] = (np.packbits(obs.query.valid[keep].reshape(n, -1), axis=1) if n
                                 else np.zeros((0, grid_bytes), np.uint8))
        out[f"view{c}_fit"] = np.array([np.concatenate([obs.fits[k].origin, obs.fits[k].scale]) for k in keep],
                                       dtype=np.float64).reshape(n, 4)
        out[f"view{c}_box"] = np.array([tuple(x.bbox) + tuple(x.origin) + tuple(x.shape) + tuple(x.part) for x in crops],
                                       dtype=np.int64).reshape(n, 12)
        out[f"view{c}_bits"] = (np.concatenate([x.packed for x in crops]) if n else np.zeros(0, np.uint8)).astype(np.uint8)
        out[f"view{c}_offsets"] = np.concatenate([[0], np.cumsum([len(x.packed) for x in crops])]).astype(np.int64)
    return out


def unpack_views(parts: list[dict], player: int, cameras) -> dict:
    """{(player, camera): Observations} from the arrays of :func:`pack_views` of some initial parts: what
    :func:`.optimise.prepare_views` makes its views from (the same views as from the masks)."""
    from ..database.silhouette import GRID_H, GRID_W, GridFit
    from .initial import Observations
    from .matching import Query
    from .optimise import SilhouetteCrop

    out = {}
    for c, cam in enumerate(cameras):
        frames, grids, valid, fits, crops = [], [], [], [], []
        for a in parts:
            if f"view{c}_frames" not in a:
                continue
            n = len(a[f"view{c}_frames"])
            frames.append(a[f"view{c}_frames"])
            grids.append(np.unpackbits(a[f"view{c}_grid"], axis=1, count=GRID_H * GRID_W).reshape(n, GRID_H, GRID_W)
                         .astype(bool))
            valid.append(np.unpackbits(a[f"view{c}_valid"], axis=1, count=GRID_H * GRID_W).reshape(n, GRID_H, GRID_W)
                         .astype(bool))
            off = a[f"view{c}_offsets"]
            for k in range(n):
                fit, box = a[f"view{c}_fit"][k], [int(v) for v in a[f"view{c}_box"][k]]
                fits.append(GridFit(fit[:2].copy(), fit[2:].copy()))
                crops.append(SilhouetteCrop(tuple(box[0:4]), tuple(box[4:6]), tuple(box[6:8]), tuple(box[8:12]),
                                            a[f"view{c}_bits"][off[k]:off[k + 1]]))
        if not frames:
            continue
        g = np.concatenate(grids)
        v = np.concatenate(valid)
        out[player, cam.name] = Observations(cam, np.concatenate(frames), Query(g, v, v.any(axis=(1, 2))), fits,
                                             np.zeros(len(fits)), crops)
    return out


def initial_task(capture_path: str, database: str, windows: list[Window], settings: EstimateSettings,
                 parts: list[str]) -> dict:
    """Task 1: the initial stage of some players (``windows``, one per player, all over the same frames) on one
    time window, its halo read, not reported; each player's part at its path in ``parts``. The masks are decoded
    once for all of them, as one process decodes them; each part keeps the player's decoded silhouettes of its
    fitted frames too, for the optimisation (:func:`pack_views`)."""
    from .initial import database_fps, observe
    from .matching import frame_ratio, window_offsets
    from .pipeline import run_initial

    todo = [(w, p) for w, p in zip(windows, parts) if load_part(Path(p), fields=()) is None]
    if not todo:
        return {"parts": parts, "kind": "initial", "skipped": True}
    started = time.perf_counter()
    start, end = todo[0][0].start, todo[0][0].end
    players = [w.player for w, _p in todo]
    try:
        capture = Capture.open(capture_path, check=False)  # a missing mask fails this window, not the match
        db = _database(database)
        ratio = frame_ratio(capture.fps, database_fps(db), settings.window)
        halo = int(np.abs(window_offsets(settings.window, ratio)).max())
        lo, hi = max(capture.frame_start, start - halo), min(capture.frame_end, end + halo)
        view = Capture(capture.root, capture.fps, lo, hi, capture.cameras, capture.players, capture.extra)
        observations = observe(view, players)
    except SpacetimeError as exc:
        return {"parts": parts, "kind": "initial", "errors": [f"player {p} frames {start}-{end}: {exc}" for p in players]}
    shared = (time.perf_counter() - started) / len(todo)  # the masks' decode, shared by the players
    frames, errors = 0, []
    for window, part in todo:
        begun = time.perf_counter()
        try:
            init = run_initial(view, db, window.player, settings, observations, matcher=_matcher(db), prior=_prior(db))
        except SpacetimeError as exc:
            errors.append(f"player {window.player} frames {start}-{end}: {exc}")
            continue
        keep = (init.frames >= start) & (init.frames <= end)
        arrays = {}
        for name in _INITIAL_FIELDS:
            value = getattr(init, name)
            if value is not None:
                arrays[name] = np.asarray(value)[keep]
        arrays.update(pack_views(observations, window.player, view.cameras, init.frames[keep]))
        save_part(Path(part), arrays, {"kind": "initial", "window": asdict(window), "cameras": init.cameras,
                                       "seconds": round(shared + time.perf_counter() - begun, 3)})
        frames += int(keep.sum())
    return {"parts": parts, "kind": "initial", "seconds": time.perf_counter() - started, "frames": frames,
            "read_frames": (hi - lo + 1) * len(todo), "errors": errors, **_memory()}


def merged_initial(parts: list[str], player: int, views: bool = False):
    """The InitialResult of a whole track from its window parts (in frame order); with ``views``, (that result,
    the parts' arrays) for :func:`unpack_views`."""
    from .initial import InitialResult
    from ..skeleton import FIT_SKELETON

    fields = None if views else _INITIAL_FIELDS
    loaded = [load_part(Path(p), fields=fields) for p in parts]
    loaded = [x for x in loaded if x is not None and len(x[0].get("frames", []))]
    if not loaded:
        return (None, []) if views else None
    loaded.sort(key=lambda x: int(x[0]["frames"][0]))
    cat = {name: np.concatenate([a[name] for a, _m in loaded]) for name in _INITIAL_FIELDS if name in loaded[0][0]}
    init = InitialResult(str(player), cat["frames"], cat["positions"], FIT_SKELETON.inverse(cat["positions"]),
                         cat["error"], list(loaded[0][1]["cameras"]), cat["entries"], cat["shifts"], cat["joints2d"])
    for name in ("candidates", "candidate_error", "candidate_shifts", "candidate_entries", "flips", "candidate_prior"):
        if name in cat:
            setattr(init, name, cat[name])
    init.timings = {"initial_s": sum(m.get("seconds", 0.0) for _a, m in loaded)}
    return (init, [a for a, _m in loaded]) if views else init


def sequence_task(capture_path: str, database: str, player: int, initial_parts: list[str],
                  settings: EstimateSettings, part: str) -> dict:
    """Task 2: the player's global labelling (consistency over the whole track) and bone lengths."""
    from .optimise import robust_lengths
    from .pipeline import chosen_errors, chosen_shifts, run_consistency

    path = Path(part)
    if load_part(path, fields=()) is not None:
        return {"part": part, "kind": "sequence", "skipped": True}
    started = time.perf_counter()
    init = merged_initial(initial_parts, player)
    if init is None:
        return {"part": part, "kind": "sequence",
                "error": f"player {player} is not seen by two cameras in any frame: not fitted"}
    capture = Capture.open(capture_path, check=False)
    db = _database(database)
    cons = run_consistency(capture, init, settings, _template(db), _prior(db))
    errors = chosen_errors(init, cons)
    lengths = robust_lengths(cons.positions, errors)
    save_part(path, {"frames": cons.frames, "positions": cons.positions, "flips": cons.flips,
                     "chosen": cons.chosen if cons.chosen is not None else np.zeros(len(cons.frames), np.int64),
                     "shifts": chosen_shifts(init, cons), "errors": errors, "lengths": lengths},
              {"kind": "sequence", "player": player, "criterion": cons.criterion, "energies": cons.energies,
               "seconds": round(time.perf_counter() - started, 3)})
    return {"part": part, "kind": "sequence", "seconds": time.perf_counter() - started, "frames": len(cons.frames),
            **_memory()}


def optimise_task(capture_path: str, database: str, window: Window, overlap: int, initial_parts: list[str],
                  sequence_part: str, settings: EstimateSettings, part: str,
                  lengths_parts: list[str] | None = None, kind: str = "optimise") -> dict:
    """Task 3: eq. 4 over one window of the player's consistent track, plus ``overlap`` frames each side, its
    views made from the silhouettes its initial parts kept (no mask decoded again).

    The bone lengths: ``lengths_parts`` None refines them in the window (a player's only window, as one process
    does over the whole sequence, or a window of the lengths pass); a list fixes them to the frame-weighted mean
    of those parts' (the lengths pass), so that every window fits the same skeleton and the seams meet; an empty
    list fixes them to the sequence task's robust lengths (eq. 4's start in one process)."""
    from .pipeline import run_optimise

    path = Path(part)
    if load_part(path, fields=()) is not None:
        return {"part": part, "kind": kind, "skipped": True}
    started = time.perf_counter()
    seq = load_part(Path(sequence_part))
    if seq is None:
        return {"part": part, "kind": kind,
                "error": f"player {window.player} frames {window.start}-{window.end}: no sequence part"}
    init, init_arrays = merged_initial(initial_parts, window.player, views=True)
    arrays, _meta = seq
    frames = arrays["frames"]
    sel = (frames >= window.start - overlap) & (frames <= window.end + overlap)
    if init is None or not sel.any():  # nothing fitted within reach (its initial window failed: reported there)
        save_part(path, {"frames": np.zeros(0, np.int64)}, {"kind": kind, "window": asdict(window)})
        return {"part": part, "kind": kind, "frames": 0}
    from .initial import InitialResult

    # the initial parts given are only those the window reaches (its own and its neighbours'): select by frame
    isel = (init.frames >= window.start - overlap) & (init.frames <= window.end + overlap)
    if not np.array_equal(init.frames[isel], frames[sel]):
        return {"part": part, "kind": kind,
                "error": f"player {window.player} frames {window.start}-{window.end}: the initial "
                         f"parts and the sequence part disagree on the fitted frames"}
    sub = InitialResult(init.player, init.frames[isel], init.positions[isel], init.angles[isel], init.error[isel],
                        init.cameras, init.entries[isel], init.shifts[isel], init.joints2d[isel])
    capture = Capture.open(capture_path, check=False)
    db = _database(database)
    lengths = None
    if lengths_parts is not None and not lengths_parts:
        lengths = arrays["lengths"]
    elif lengths_parts is not None:
        first = [load_part(Path(p), fields=("frames", "lengths")) for p in lengths_parts]
        first = [a for a, _m in (x for x in first if x is not None) if "lengths" in a and len(a["frames"])]
        if not first:
            return {"part": part, "kind": kind, "error": f"player {window.player} frames {window.start}-{window.end}: "
                                                         f"no window of the lengths pass was fitted"}
        weights = np.array([len(a["frames"]) for a in first], dtype=np.float64)
        lengths = (np.stack([a["lengths"] for a in first]) * weights[:, None]).sum(axis=0) / weights.sum()
    observations = unpack_views(init_arrays, window.player, capture.cameras)
    del init_arrays
    try:
        result = run_optimise(capture, db, window.player, sub, arrays["positions"][sel], settings, lengths=lengths,
                              shifts=arrays["shifts"][sel], errors=arrays["errors"][sel], observations=observations)
    except SpacetimeError as exc:
        return {"part": part, "kind": kind, "error": f"player {window.player} frames {window.start}-{window.end}: {exc}"}
    save_part(path, {"frames": result.frames, "positions": result.positions, "E_s": result.silhouette_error,
                     "shifts": result.shifts, "lengths": result.lengths},
              {"kind": kind, "window": asdict(window), "overlap": overlap, "energy_after": result.energy_after,
               "seconds": round(time.perf_counter() - started, 3)})
    return {"part": part, "kind": kind, "seconds": time.perf_counter() - started, "frames": int(sel.sum()),
            **_memory()}


def _memory() -> dict:
    """The worker's process id and peak resident memory (MB; the database's pages it touched included)."""
    return {"pid": os.getpid(), "rss_mb": _peak_rss_mb()}


# per worker process: the database (memory-mapped), its matcher, prior and template are made once, not per task
_CACHE: dict = {}


def _database(path: str):
    from ..database.format import PoseDatabase

    key = ("db", str(path))
    if key not in _CACHE:
        _CACHE.clear()  # another database: the last one's matcher and prior go with it
        _CACHE[key] = PoseDatabase.load(path, verify=False)
    return _CACHE[key]


def _cached(kind: str, db, make):
    key = (kind, str(db.path))
    if key not in _CACHE:
        _CACHE[key] = make(db)
    return _CACHE[key]


def _matcher(db):
    from .matching import Matcher

    return _cached("matcher", db, Matcher)


def _prior(db):
    from .consistency import PosePrior

    return _cached("prior", db, PosePrior.from_database)


def _template(db):
    from ..database.template import template_from_database

    return _cached("template", db, template_from_database)


# -- the driver ---------------------------------------------------------------------------------------------------- #
# The optimisation in windows of 1000 frames (40 s at 25 fps) reaching 10 frames into each neighbour: the overlap
# costs 2 %, and a 90-minute match still makes some 3,000 tasks for 512 cores. The bone lengths are refined on 5000
# of a player's frames (5 windows spread over his track: 4 % of a match's optimisation; on the benchmark one window of
# three left the fit 1-3 mm less accurate than all three), then fixed in every window. The initial stage in windows
# of 100 frames with every player (1,350 tasks for a match; eq. 1's halo of 2 frames each side costs 4 %).
DEFAULT_CHUNK_FRAMES = 1000
DEFAULT_OVERLAP = 10
DEFAULT_LENGTHS_FRAMES = 5000
DEFAULT_INITIAL_FRAMES = 100


def lengths_windows(windows: list[Window], lengths_frames: int) -> list[Window]:
    """The windows of one player's track on which the lengths pass refines the bone lengths: as many as
    ``lengths_frames`` holds (at least one), spread evenly over the track; none for a track of one window (its
    only optimisation refines them, as one process does) or for ``lengths_frames`` 0 (the sequence's robust
    lengths are kept)."""
    if len(windows) <= 1 or lengths_frames <= 0:
        return []
    size = max(w.end - w.start + 1 for w in windows)
    n = max(1, min(len(windows), lengths_frames // size))
    picks = np.unique(np.round((np.arange(n) + 0.5) * len(windows) / n - 0.5).astype(int))
    return [windows[k] for k in picks]


def run_chunked(capture_path: Path, out: Path, database: Path, client, settings: EstimateSettings | None = None,
                chunk_frames: int = DEFAULT_CHUNK_FRAMES, overlap: int = DEFAULT_OVERLAP, progress=None,
                lengths_frames: int = DEFAULT_LENGTHS_FRAMES, initial_frames: int = DEFAULT_INITIAL_FRAMES) -> dict:
    """Fit the capture's players (``settings.players``; default: all) with every stage in tasks on a Dask client
    (or anything with ``submit`` and ``gather``).

    Returns a summary (tasks done and skipped, seconds, seconds and frames per kind of task, peak memory per
    worker, missing frames). Writes ``out`` like :func:`.pipeline.run` and keeps the parts under ``<out>.parts/``
    for a rerun. ``chunk_frames`` and ``overlap``: the optimisation's windows (per player). ``lengths_frames``: how
    many of a player's frames the lengths pass refines the bone lengths on (:func:`lengths_windows`).
    ``initial_frames``: the initial stage's windows (one task for all the players over that many frames, each mask
    decoded once, as in one process), shorter than the optimisation's so that a match still makes enough tasks for
    every core.
    """
    started = time.perf_counter()
    settings = (settings or EstimateSettings()).validate()
    capture = Capture.open(capture_path, check=False)  # each task finds its own missing masks
    if len(capture.cameras) < 2:
        raise SpacetimeError(f"{capture.root} has {len(capture.cameras)} camera: a 3D pose needs at least two")
    ids = list(settings.players or [p.id for p in capture.players])
    for pid in ids:
        capture.player(pid)
    if not ids:
        raise SpacetimeError(f"{capture.root} lists no players; pass --players")
    windows = plan_windows(capture, ids, chunk_frames)
    parts = Path(str(out) + ".parts")
    parts.mkdir(parents=True, exist_ok=True)
    db_print = database_fingerprint(database)
    # each part's key holds the settings of its own stage, so that changing another stage's keeps it
    sdict, cw, odict = (asdict(settings.initial_settings()), asdict(settings.consistency_weights()),
                        asdict(settings.optimise_settings()))
    halo = settings.window  # generous: the fingerprint covers the masks the halo reads
    init_parts, init_windows, futures, groups = {}, {}, [], {}
    for w in plan_windows(capture, ids, initial_frames):  # the initial stage: one task per time window, all players
        frames = range(max(capture.frame_start, w.start - halo), min(capture.frame_end, w.end + halo) + 1)
        key = _key("initial", asdict(w), sdict, db_print, capture_fingerprint(capture, frames), PART_FORMAT, "views",
                   "prior")
        path = str(parts / f"initial-p{w.player}-f{w.start}-{key}.npz")
        init_parts.setdefault(w.player, []).append(path)
        init_windows.setdefault(w.player, []).append((w, path))
        groups.setdefault((w.start, w.end), []).append((w, path))
    for (start, _end), group in groups.items():
        key = _key("initial-task", [Path(p).name for _w, p in group])
        futures.append(client.submit(initial_task, str(capture_path), str(database), [w for w, _p in group], settings,
                                     [p for _w, p in group], pure=False, key=f"initial-f{start}-{key}"))
    seq_futures, seq_parts = {}, {}
    for pid in ids:
        key = _key("sequence", pid, [Path(p).name for p in init_parts[pid]], settings.evidence, cw)
        path = str(parts / f"sequence-p{pid}-{key}.npz")
        seq_parts[pid] = path
        seq_futures[pid] = client.submit(_after(sequence_task), futures, str(capture_path), str(database), pid,
                                         init_parts[pid], settings, path, pure=False, key=f"sequence-{key}")

    def near(w: Window, reach: int) -> list[str]:
        """The initial parts a window's optimisation reads: its own and those its overlap reaches into (never the
        whole track: a match's track does not fit in a worker)."""
        return [p for v, p in init_windows[w.player] if v.end >= w.start - reach and v.start <= w.end + reach]

    lengths_futures, lengths_parts = {}, {}
    for pid in ids:  # the lengths pass: a few windows per player refine the bone lengths
        own = [w for w in windows if w.player == pid]
        for w in lengths_windows(own, lengths_frames):
            key = _key("lengths", asdict(w), Path(seq_parts[pid]).name, odict)
            path = str(parts / f"lengths-p{pid}-f{w.start}-{key}.npz")
            lengths_parts.setdefault(pid, []).append(path)
            lengths_futures.setdefault(pid, []).append(
                client.submit(_after(optimise_task), [seq_futures[pid]], str(capture_path), str(database), w, 0,
                              near(w, 0), seq_parts[pid], settings, path, None, "lengths", pure=False,
                              key=f"lengths-{key}"))
    opt_futures, opt_parts = [], {}
    for w in windows:  # eq. 4 in every window: one skeleton per player, windows overlapping
        alone = sum(v.player == w.player for v in windows) == 1
        fixed = None if alone else lengths_parts.get(w.player, [])
        key = _key("optimise", asdict(w), overlap, Path(seq_parts[w.player]).name, odict,
                   "alone" if alone else [Path(p).name for p in fixed])
        path = str(parts / f"optimise-p{w.player}-f{w.start}-{key}.npz")
        opt_parts.setdefault(w.player, []).append((w, path))
        deps = lengths_futures.get(w.player) or [seq_futures[w.player]]
        opt_futures.append(client.submit(_after(optimise_task), deps, str(capture_path), str(database), w, overlap,
                                         near(w, overlap), seq_parts[w.player], settings, path, fixed, "optimise",
                                         pure=False, key=f"optimise-{key}"))
    everything = (futures + list(seq_futures.values()) + [f for fs in lengths_futures.values() for f in fs]
                  + opt_futures)
    summaries = _wait(client, everything, progress)
    merging = time.perf_counter()
    errors = [s["error"] for s in summaries if s and s.get("error")] + [e for s in summaries if s for e in s.get("errors", [])]
    joints, missing = merge(capture, ids, init_parts, seq_parts, opt_parts, overlap, settings, database, errors)
    for pid in ids:  # initial windows that failed (a missing or damaged mask) are not in any track
        for w, path in init_windows[pid]:
            if load_part(Path(path), fields=()) is None:
                reason = next((e for e in errors if e.startswith(f"player {pid} frames {w.start}-")), "task failed")
                missing.append({"player": str(pid), "frames": [w.start, w.end], "reason": reason})
    if not joints.players:
        raise SpacetimeError(f"{capture.root}: no player could be fitted: " + "; ".join(errors[:3]))
    seconds = time.perf_counter() - started
    joints.extra["timings"] = {"total_s": round(seconds, 3)}
    joints.extra["chunks"] = {"windows": len(windows), "chunk_frames": chunk_frames, "overlap": overlap,
                              "lengths_frames": lengths_frames, "initial_frames": initial_frames, "parts": str(parts)}
    if missing:
        joints.extra["missing"] = missing
    from ..results.joints import write_joints

    write_joints(out, joints)
    done = [s for s in summaries if s and not s.get("skipped") and not s.get("error") and "seconds" in s]
    stages = {}
    for s in done:
        row = stages.setdefault(s.get("kind", "?"), {"tasks": 0, "seconds": 0.0, "frames": 0, "read_frames": 0})
        row["tasks"] += 1
        row["seconds"] += s.get("seconds", 0.0)
        row["frames"] += s.get("frames", 0)
        row["read_frames"] += s.get("read_frames", s.get("frames", 0))
    workers = {}
    for s in done:
        if "pid" in s:
            workers[s["pid"]] = max(workers.get(s["pid"], 0.0), s.get("rss_mb", 0.0))
    return {"tasks": len(everything), "computed": len(done), "skipped": sum(bool(s and s.get("skipped")) for s in summaries),
            "failed": errors, "seconds": seconds, "task_seconds": sum(s.get("seconds", 0.0) for s in done),
            "stages": stages, "merge_seconds": time.perf_counter() - merging,
            "peak_rss_mb": max([s.get("rss_mb", 0.0) for s in done] + [0.0]), "worker_peak_rss_mb": workers,
            "joints": joints, "missing": missing}


def _after(function):
    """``function`` as a task that first waits for (and ignores) the results of its dependencies."""
    return _Then(function)


class _Then:
    def __init__(self, function):
        self.function = function

    def __call__(self, _dependencies, *args):
        return self.function(*args)


def _wait(client, futures, progress) -> list:
    try:
        from distributed import as_completed
    except ImportError:  # a plain executor in tests
        return [f.result() for f in futures]
    results = {}
    for k, future in enumerate(as_completed(futures), 1):
        results[future.key] = future.result()
        if progress:
            progress(k, len(futures))
    return [results[f.key] for f in futures]


def merge(capture: Capture, ids, init_parts, seq_parts, opt_parts, overlap, settings, database, errors):
    """result.json's content from the parts: each frame's final pose from the window it lies deepest in.
    ``settings`` (EstimateSettings) are recorded as the single-process run records them."""
    from ..results.joints import JointsFile, PlayerTrack

    players, stages, missing = {}, {"initial": {}, "consistent": {}, "final": {}}, []
    for pid in ids:
        init = merged_initial(init_parts[pid], pid)
        seq = load_part(Path(seq_parts[pid]))
        if init is None or seq is None:
            missing.append({"player": str(pid), "frames": [capture.frame_start, capture.frame_end],
                            "reason": next((e for e in errors if f"player {pid}" in e), "not fitted")})
            continue
        arrays, meta = seq
        frames = arrays["frames"]
        final = np.full(arrays["positions"].shape, np.nan)
        depth = np.full(len(frames), -1)
        e_s = np.full(len(frames), np.nan)
        lengths = arrays["lengths"]
        for w, path in opt_parts[pid]:
            part = load_part(Path(path))
            if part is None or not len(part[0].get("frames", [])):
                lost = frames[(frames >= w.start) & (frames <= w.end)]
                if len(lost):
                    missing.append({"player": str(pid), "frames": [int(lost[0]), int(lost[-1])],
                                    "reason": next((e for e in errors if f"frames {w.start}-" in e), "task failed")})
                continue
            a, _m = part
            lengths = a["lengths"]  # the second pass's: the same fixed lengths in every window
            idx = np.searchsorted(frames, a["frames"])
            d = np.minimum(a["frames"] - (w.start - overlap), (w.end + overlap) - a["frames"])
            better = d > depth[idx]
            final[idx[better]] = a["positions"][better]
            e_s[idx[better]] = a["E_s"][better]
            depth[idx[better]] = d[better]
        fitted = np.isfinite(final).all(axis=(1, 2))
        lost = ~fitted
        extra = {"initial": init.extra(), "consistent": {"flips_vs_initial": arrays["flips"].astype(int).tolist(),
                                                         "criterion": meta.get("criterion"), "global": meta.get("energies")},
                 "final": {"bone_lengths": np.round(lengths, 4).tolist(),
                           "E_s": np.round(np.where(fitted, e_s, -1.0), 6).tolist()}}
        players[str(pid)] = PlayerTrack(frames[fitted], final[fitted], extra=extra)
        stages["initial"][str(pid)] = {"frames": init.frames.tolist(), "positions": init.positions.round(6).tolist()}
        stages["consistent"][str(pid)] = {"frames": frames.tolist(), "positions": arrays["positions"].round(6).tolist()}
        stages["final"][str(pid)] = {"frames": frames[fitted].tolist(), "positions": final[fitted].round(6).tolist()}
        if lost.any():
            missing.append({"player": str(pid), "frames": [int(f) for f in frames[lost]][:1000],
                            "reason": "its optimisation window failed"})
    joints = JointsFile(players, extra={"fps": capture.fps, "stage": "final", "stages": stages,
                                        "settings": {"initial": asdict(settings.initial_settings())},
                                        "database": str(database)})
    return joints, missing


def quiet_workers() -> None:
    """Worker settings for these tasks: no statistical profiler (it samples every thread every 10 ms, which slows
    Python-heavy numpy code such as eq. 4's Jacobians by a measurable share) and one BLAS thread per worker.
    A LocalCluster's workers inherit this configuration; remote workers take it from the environment
    (DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False, OPENBLAS_NUM_THREADS=1)."""
    import dask

    dask.config.set({"distributed.worker.profile.enabled": False})
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def parse_scheduler(spec: str) -> tuple[str, int | str]:
    """``("local", N)`` for ``local:N`` or ``("address", spec)`` for ``tcp://HOST:PORT`` (``tls://``), checked before
    anything starts; a clear one-line error for another spec, and when Dask (an optional extra) is missing."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        raise SpacetimeError("--scheduler needs Dask: pip install 'dask[distributed]' (the add-on itself never does)") from None
    if spec.startswith("local:"):
        n = spec.split(":", 1)[1]
        if not n.isdigit() or not 1 <= int(n) <= 512:
            raise SpacetimeError(f"--scheduler local:N takes 1 to 512 workers, not {spec!r}")
        return "local", int(n)
    if spec.startswith(("tcp://", "tls://")):
        return "address", spec
    raise SpacetimeError(f"--scheduler takes local:N or tcp://HOST:PORT, not {spec!r}")


def local_client(spec: str, quiet_logs: bool = False):
    """A dask.distributed Client for ``local:N`` (a LocalCluster of N single-threaded worker processes) or a
    scheduler address (``tcp://HOST:PORT``). Dask is an optional extra: a clear message when it is missing.
    ``quiet_logs``: a LocalCluster logs nothing to stderr (the caller reports its tasks' errors itself, and its
    workers stopped at Ctrl-C or a cancel would log their cancelled tasks)."""
    import logging

    kind, value = parse_scheduler(spec)
    from distributed import Client, LocalCluster

    quiet_workers()
    if kind == "local":
        cluster = LocalCluster(n_workers=value, threads_per_worker=1, processes=True, dashboard_address=":0",
                               silence_logs=logging.CRITICAL if quiet_logs else logging.WARN)
        return Client(cluster)
    try:
        return Client(value, timeout="20s")
    except OSError as exc:
        raise SpacetimeError(f"cannot reach the Dask scheduler at {spec}: {exc}") from None


def close_client(client) -> None:
    """Close a client of :func:`local_client` and, for ``local:N``, its LocalCluster: its worker processes stop
    within half a second, a busy one killed (Dask would give it 4 s; what its task did is lost, and a resumable
    run does it again)."""
    import asyncio

    cluster = getattr(client, "cluster", None)
    client.close()
    if cluster is None:
        return

    async def stop(nannies):
        await asyncio.gather(*(n.close(timeout=0.5) for n in nannies), return_exceptions=True)

    try:
        cluster.sync(stop, list(cluster.workers.values()))
    except Exception:  # noqa: BLE001 - the cluster's own close below still stops them, only slower
        pass
    cluster.close()
