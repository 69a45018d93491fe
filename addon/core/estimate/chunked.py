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
2. **sequence** (player x block of ``sequence_frames``): the sequence-level decisions from the initial parts: the
   global left/right labelling (the consistency stage's Viterbi over every candidate, as in one process) on the
   block plus ``sequence_overlap`` frames each side, the block's own frames kept (a track no longer than one block
   is chosen whole). The Viterbi's best path forgets where it started within a few frames: on a 13,500-frame track
   the blocks chose what the whole track does in every frame (bench.bench_chunked), in bounded time and memory
   (a whole match's track in one task would take 7.7 GB). The player's robust bone lengths
   (:func:`.optimise.start_lengths` over the consistent poses) come from all his blocks (:func:`sequence_lengths`).
3. **lengths** (a few windows per player, :func:`lengths_windows`): eq. 4 on up to ``lengths_frames`` of the
   player's frames refines his bone lengths, as one process refines them over the whole sequence, and measures
   his girth (eq. 6's ``body_width``), as one process measures it once for the whole sequence.
4. **optimise** (player x window of ``chunk_frames``): eq. 4 on the window plus ``overlap`` frames on both sides with the lengths
   and the girth fixed to the lengths windows' frame-weighted mean, so that every window fits the same body. A frame's pose comes
   from the window it lies deepest in. A window the lengths pass fitted starts from that fit (its poses and camera
   shifts on its own frames), not from the consistent poses: on the benchmark it then took 31 iterations where it
   had taken 64 (4 windows), the chunked run's eq. 4 work 1.12x one process's instead of 1.33x. A player whose
   track is one window is fitted in one pass with the lengths refined, which is the one-process optimisation itself.

Each worker opens the database once (memory-mapped) and makes its matcher, pose prior and template once, for all
the tasks it runs (:func:`_database`, keyed by the database's path).

Every task also writes beside its part the JSON text of its own frames' share of result.json's per-frame lists
(:func:`save_text`, :func:`json_items`: what json.dumps writes of them). The merge
then only copies that text into ``result.json`` (streamed, written atomically: :func:`write_document`), about 30 us
per player-frame at the client where building and dumping the lists took 0.6 ms; a player with a failed window,
or parts without that text, is merged from the parts' arrays as before, to the same bytes. The result is the
single-process run's format (``spacetime-joints/1``, the same extra keys per stage: the final stage's measured
girth ``body_width`` included), and names the frames a failed task left out (``missing``) with the reason. Nothing here imports Dask: :func:`run_chunked` takes any executor-like ``submit``,
and :mod:`addon.cli` makes a ``dask.distributed`` client only when ``--scheduler`` is given.

:func:`run_chunked` plans the whole graph before it submits a task, so that each goes with its Dask ``priority``:
its upward rank (:func:`upward_ranks`: its estimated seconds and the longest chain of estimated seconds after it),
the longest chains first. On a match the lengths windows' initial windows and blocks then go first and the
optimisation starts at some 155 s where it waited for every initial window (240 s): 13.4 against 14.8 minutes on
512 cores, simulated on run_chunked's own graph (bench.bench_chunked).
"""
from __future__ import annotations

import bisect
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


# -- result.json's text, made by the tasks -------------------------------------------------------------------------- #
# Each task writes beside its part the JSON text of its frames' share of every per-frame list of result.json (a
# "sidecar", ``<part>.txt``), so that the client only copies text into result.json: the merge costs the client a
# file copy per part, not a json.dumps of every number of a match.
TEXT_FORMAT = "spacetime-text/1"


def json_items(values, decimals: int | None = None) -> bytes:
    """The JSON text of the items of ``values`` (its first axis), joined by ", ": what ``json.dumps`` writes for
    ``np.round(values, decimals).tolist()`` without its outer brackets (``decimals`` None: integers; booleans as 0
    and 1). It runs in the tasks, in parallel: a vectorised formatter measured 1.3x faster than json.dumps on 1000
    frames of candidates (0.12 against 0.16 s), under 0.1 % of a task's time, so json.dumps it is."""
    a = np.asarray(values)
    if a.ndim == 0:
        raise ValueError("json_items takes an array of items, not one number")
    items = a.astype(np.int64) if decimals is None else np.round(a.astype(np.float64), int(decimals))
    return json.dumps(items.tolist()).encode()[1:-1]


def json_strings(values) -> bytes:
    """The JSON text of a list of strings' items, joined by ", " (each distinct string dumped once)."""
    values = list(values)
    text = {v: json.dumps(v) for v in set(values)}
    return ", ".join(text[v] for v in values).encode()


def text_path(part: str | Path) -> Path:
    return Path(str(part)[:-4] + ".txt" if str(part).endswith(".npz") else str(part) + ".txt")


def save_text(part: str | Path, pieces: dict, meta: dict | None = None) -> None:
    """The sidecar of ``part``: a first line indexing the pieces ({key: [offset, length]}, offsets after that
    line) with ``meta`` (what the merge needs to know of the part: its frames' count...), then the pieces' text;
    written atomically, before its part (a part found means its sidecar is done)."""
    index, offset = {}, 0
    for key, text in pieces.items():
        index[key] = [offset, len(text)]
        offset += len(text)
    head = json.dumps({"format": TEXT_FORMAT, "bytes": offset, "keys": index, "meta": meta or {}}).encode() + b"\n"
    atomic.write_bytes(text_path(part), head + b"".join(pieces.values()))


class TextReader:
    """The pieces of parts' sidecars, each read with one pread when result.json is written (an index read once per
    sidecar); ``None`` for a sidecar that is missing, damaged or of another size than its index says."""

    def __init__(self):
        self._index = {}

    def index(self, part) -> dict | None:
        path = text_path(part)
        if path not in self._index:
            self._index[path] = self._read_index(path)
        return self._index[path]

    @staticmethod
    def _read_index(path: Path):
        try:
            with open(path, "rb") as f:
                head = f.readline(1 << 24)
                size = os.fstat(f.fileno()).st_size
            meta = json.loads(head)
        except (OSError, ValueError, UnicodeDecodeError):
            return None
        if not isinstance(meta, dict) or meta.get("format") != TEXT_FORMAT or size != len(head) + meta.get("bytes", -1):
            return None
        return {"start": len(head), "keys": meta["keys"], "meta": meta.get("meta", {})}

    def has(self, part, *keys) -> bool:
        index = self.index(part)
        return index is not None and all(k in index["keys"] for k in keys) and Path(part).is_file()

    def meta(self, part) -> dict:
        return self.index(part)["meta"]

    def piece(self, part, key) -> bytes:
        index = self.index(part)
        offset, length = index["keys"][key]
        if not length:
            return b""
        fd = os.open(text_path(part), os.O_RDONLY)
        try:
            return os.pread(fd, length, index["start"] + offset)
        finally:
            os.close(fd)


class Raw:
    """A list of result.json written from sidecar pieces: ``[`` + the non-empty pieces joined by ``, `` + ``]``."""

    def __init__(self, reader: TextReader, pieces: list):
        self.reader, self.pieces = reader, pieces  # [(part, key)]

    def write(self, f) -> None:
        f.write(b"[")
        first = True
        for part, key in self.pieces:
            text = self.reader.piece(part, key)
            if text:
                if not first:
                    f.write(b", ")
                f.write(text)
                first = False
        f.write(b"]")


def write_document(path: Path, document: dict) -> None:
    """``document`` (a dict whose lists may be :class:`Raw`) to ``path`` atomically, in json.dumps's format
    (``indent=None``, a final newline, as :func:`..results.joints.write_joints` writes): the small structure is
    dumped, each Raw list streamed from its sidecars in its place."""
    import re

    raws = []

    def mark(value):
        if isinstance(value, Raw):
            raws.append(value)
            return f"\x00{len(raws) - 1}\x00"
        if isinstance(value, dict):
            return {k: mark(v) for k, v in value.items()}
        return value

    text = json.dumps(mark(document)).encode()
    with atomic.atomic_path(path) as tmp:
        with open(tmp, "wb", buffering=1 << 20) as f:
            at = 0
            for m in re.finditer(rb'"\\u0000(\d+)\\u0000"', text):
                f.write(text[at:m.start()])
                raws[int(m.group(1))].write(f)
                at = m.end()
            f.write(text[at:] + b"\n")
            f.flush()
            os.fsync(f.fileno())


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
                   "candidate_shifts", "candidate_entries", "flips", "candidate_prior", "hypothesis_lengths")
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
        save_text(part, initial_text(arrays, len(init.cameras)), {"frames": int(keep.sum()), "cameras": init.cameras})
        save_part(Path(part), arrays, {"kind": "initial", "window": asdict(window), "cameras": init.cameras,
                                       "seconds": round(shared + time.perf_counter() - begun, 3)})
        frames += int(keep.sum())
    return {"parts": parts, "kind": "initial", "seconds": time.perf_counter() - started, "frames": frames,
            "read_frames": (hi - lo + 1) * len(todo), "errors": errors, **_memory()}


def initial_text(arrays: dict, n_cameras: int) -> dict:
    """An initial part's frames' share of result.json's per-frame lists (as InitialResult.extra writes them, and
    the initial stage's frames and positions)."""
    text = {"frames": json_items(arrays["frames"]), "positions": json_items(arrays["positions"], 6),
            "E_t": json_items(arrays["error"], 5)}
    for c in range(n_cameras):
        text[f"cam{c}_entries"] = json_items(arrays["entries"][:, c])
        text[f"cam{c}_shifts"] = json_items(arrays["shifts"][:, c], 3)
        text[f"cam{c}_joints2d"] = json_items(np.nan_to_num(arrays["joints2d"][:, c], nan=-1.0), 2)
        if "hypothesis_lengths" in arrays:
            text[f"cam{c}_hypothesis_lengths"] = json_items(np.nan_to_num(arrays["hypothesis_lengths"][:, c],
                                                                          nan=-1.0), 5)
    if "candidates" in arrays:
        finite = np.isfinite(arrays["candidate_error"])
        text["cand_positions"] = json_items(np.nan_to_num(arrays["candidates"], nan=0.0), 4)
        text["cand_E_t"] = json_items(np.where(finite, arrays["candidate_error"], -1.0), 6)
        text["cand_shifts"] = json_items(arrays["candidate_shifts"], 3)
    return text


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
    cat = {name: np.concatenate([a[name] for a, _m in loaded]) for name in _INITIAL_FIELDS
           if all(name in a for a, _m in loaded)}  # a part written before an array was kept lacks it
    init = InitialResult(str(player), cat["frames"], cat["positions"], FIT_SKELETON.inverse(cat["positions"]),
                         cat["error"], list(loaded[0][1]["cameras"]), cat["entries"], cat["shifts"], cat["joints2d"])
    for name in ("candidates", "candidate_error", "candidate_shifts", "candidate_entries", "flips", "candidate_prior",
                 "hypothesis_lengths"):
        if name in cat:
            setattr(init, name, cat[name])
    init.timings = {"initial_s": sum(m.get("seconds", 0.0) for _a, m in loaded)}
    return (init, [a for a, _m in loaded]) if views else init


def sequence_task(capture_path: str, database: str, player: int, initial_parts: list[str],
                  settings: EstimateSettings, part: str, block: tuple[int, int] | None = None,
                  overlap: int = 0) -> dict:
    """Task 2: the player's global labelling (the consistency stage's Viterbi) and bone lengths, over his whole
    track (``block`` None) or over one block of it (``block`` = its first and last reported frame): the Viterbi
    then runs on the block plus ``overlap`` frames each side (``initial_parts``: those that reach them) and the
    part keeps the block's frames, so that a match's track is cut into tasks of bounded time and memory. A
    Viterbi's best path forgets where it started within a few dozen frames (the seams are measured against the
    whole track's choice in bench.bench_chunked)."""
    from .consistency import segment_energies
    from .optimise import start_lengths
    from .pipeline import chosen_errors, chosen_shifts, run_consistency

    path = Path(part)
    if load_part(path, fields=()) is not None:
        return {"part": part, "kind": "sequence", "skipped": True}
    started = time.perf_counter()
    init = merged_initial(initial_parts, player)
    if init is not None and block is not None:
        sel = (init.frames >= block[0] - overlap) & (init.frames <= block[1] + overlap)
        init = _initial_subset(init, sel) if sel.any() else None
    if init is None:
        if block is not None:  # the player is not seen in this block: an empty part
            save_text(part, {}, {"frames": 0})
            save_part(path, {"frames": np.zeros(0, np.int64)}, {"kind": "sequence", "player": player,
                                                                "block": list(block), "criterion": [],
                                                                "energies": {}})
            return {"part": part, "kind": "sequence", "frames": 0}
        return {"part": part, "kind": "sequence",
                "error": f"player {player} is not seen by two cameras in any frame: not fitted"}
    capture = Capture.open(capture_path, check=False)
    db = _database(database)
    prior = _prior(db)
    cons = run_consistency(capture, init, settings, _template(db), prior)
    errors = chosen_errors(init, cons)
    shifts = chosen_shifts(init, cons)
    chosen = cons.chosen if cons.chosen is not None else np.zeros(len(cons.frames), np.int64)
    keep = np.ones(len(cons.frames), bool)
    energies, criterion = cons.energies, cons.criterion
    if block is not None:
        keep = (cons.frames >= block[0]) & (cons.frames <= block[1])
        criterion = [c for c, k in zip(cons.criterion, keep) if k]
        # as make_consistent reports them, over the block's own runs of frames
        energies = segment_energies(cons.frames[keep], cons.positions[keep], errors[keep], prior)
        energies["seconds"] = cons.energies.get("seconds", 0.0)
    frames, positions, flips = cons.frames[keep], cons.positions[keep], cons.flips[keep]
    implied = init.hypothesis_lengths
    implied = implied[keep] if implied is not None and len(implied) == len(cons.frames) else None
    lengths = (start_lengths(positions, errors[keep], implied, settings.optimise_settings().length_start)
               if keep.any() else np.zeros(15))
    save_text(part, {"frames": json_items(frames), "positions": json_items(positions, 6),
                     "flips": json_items(flips.astype(np.int64)), "criterion": json_strings(criterion),
                     "candidate": json_items(chosen[keep])},
              {"frames": len(frames)})
    save_part(path, {"frames": frames, "positions": positions, "flips": flips, "chosen": chosen[keep],
                     "shifts": shifts[keep], "errors": errors[keep], "lengths": lengths,
                     **({"hypothesis_lengths": implied} if implied is not None else {})},
              {"kind": "sequence", "player": player, "criterion": criterion, "energies": energies,
               "block": list(block) if block is not None else None, "overlap": overlap,
               "read_frames": len(cons.frames), "seconds": round(time.perf_counter() - started, 3)})
    return {"part": part, "kind": "sequence", "seconds": time.perf_counter() - started, "frames": int(keep.sum()),
            "read_frames": len(cons.frames), **_memory()}


def _initial_subset(init, sel):
    """An InitialResult's frames ``sel`` (the candidates with them)."""
    from .initial import InitialResult

    sub = InitialResult(init.player, init.frames[sel], init.positions[sel], init.angles[sel], init.error[sel],
                        init.cameras, init.entries[sel], init.shifts[sel], init.joints2d[sel])
    for name in ("candidates", "candidate_error", "candidate_shifts", "candidate_entries", "flips", "candidate_prior",
                 "hypothesis_lengths"):
        value = getattr(init, name, None)
        if value is not None:
            setattr(sub, name, value[sel])
    sub.timings = getattr(init, "timings", {})
    return sub


def load_sequence(parts, lo: int | None = None, hi: int | None = None, fields=None):
    """(arrays, meta) of a player's sequence over ``lo``..``hi`` from his sequence parts (one for the whole track,
    or blocks): the blocks' arrays concatenated in frame order, their criteria too, their energies merged (the
    seconds summed); None when a part is missing or damaged."""
    if isinstance(parts, (str, Path)):
        parts = [parts]
    loaded = []
    for p in parts:
        x = load_part(Path(p), fields=fields)
        if x is None:
            return None
        loaded.append(x)
    loaded = [x for x in loaded if len(x[0].get("frames", []))]
    if not loaded:
        return None
    loaded.sort(key=lambda x: int(x[0]["frames"][0]))
    # the arrays every block has (a block written before an array was kept lacks it: then none has it)
    names = [k for k in loaded[0][0] if k != "lengths" and all(k in x for x, _m in loaded)]
    arrays = {k: np.concatenate([a[k] for a, _m in loaded]) for k in names}
    criterion = [c for _a, m in loaded for c in m.get("criterion", [])]
    energies, seconds = {}, 0.0
    for _a, m in loaded:
        for k, v in (m.get("energies") or {}).items():
            if k == "seconds":
                seconds += float(v)
            else:
                energies[k] = v
    if len(loaded) == 1:
        energies = loaded[0][1].get("energies")
        if "lengths" in loaded[0][0]:
            arrays["lengths"] = loaded[0][0]["lengths"]
    else:
        energies["seconds"] = round(seconds, 3)
    meta = {"criterion": criterion, "energies": energies}
    if lo is not None or hi is not None:
        f = arrays["frames"]
        sel = (f >= (lo if lo is not None else f.min())) & (f <= (hi if hi is not None else f.max()))
        arrays = {k: (v[sel] if k != "lengths" else v) for k, v in arrays.items()}
        meta["criterion"] = [c for c, s in zip(criterion, sel) if s] if len(criterion) == len(sel) else criterion
    return arrays, meta


def sequence_lengths(arrays: dict, how: str = "median") -> np.ndarray:
    """The starting bone lengths of a whole track (its sequence's arrays, all blocks): one process's eq. 4 start
    (``how``: ``OptimiseSettings.length_start``)."""
    from .optimise import start_lengths

    if "lengths" in arrays:
        return arrays["lengths"]
    # every block's hypotheses' lengths or none (parts written before they were kept): one rule for the track
    return start_lengths(arrays["positions"], arrays["errors"], arrays.get("hypothesis_lengths"), how)


def optimise_task(capture_path: str, database: str, window: Window, overlap: int, initial_parts: list[str],
                  sequence_part, settings: EstimateSettings, part: str,
                  lengths_parts: list[str] | None = None, kind: str = "optimise") -> dict:
    """Task 3: eq. 4 over one window of the player's consistent track, plus ``overlap`` frames each side, its
    views made from the silhouettes its initial parts kept (no mask decoded again). ``sequence_part``: the
    player's sequence part, or the blocks of it the window reaches (all of them when ``lengths_parts`` is []).

    The bone lengths: ``lengths_parts`` None refines them in the window (a player's only window, as one process
    does over the whole sequence, or a window of the lengths pass); a list fixes them to the frame-weighted mean
    of those parts' (the lengths pass), so that every window fits the same skeleton and the seams meet; an empty
    list fixes them to the sequence's robust lengths (eq. 4's start in one process). The body's girth likewise:
    with the lengths pass's, every window fits their frame-weighted mean (``settings.body_width`` 0: measured),
    as one process measures one girth for the whole sequence. A window of the lengths pass starts from that
    pass's fit of it. The part's sidecar holds the window's own frames' share of result.json's final lists; its
    metadata the optimiser's iterations and seconds (``iterations``, ``optimise_s``), ``warm_start`` and eq. 4
    per frame before the first iteration (``energy_before``)."""
    from dataclasses import replace

    from .pipeline import run_optimise

    path = Path(part)
    if load_part(path, fields=()) is not None:
        return {"part": part, "kind": kind, "skipped": True}
    started = time.perf_counter()
    whole = lengths_parts is not None and not lengths_parts
    seq = load_sequence(sequence_part, None if whole else window.start - overlap,
                        None if whole else window.end + overlap)
    if seq is None and sequence_part and all(load_part(Path(p), fields=()) is not None for p in
                                             ([sequence_part] if isinstance(sequence_part, (str, Path)) else sequence_part)):
        seq = ({"frames": np.zeros(0, np.int64)}, {})  # the player is not seen in these blocks
    if seq is None:
        return {"part": part, "kind": kind,
                "error": f"player {window.player} frames {window.start}-{window.end}: no sequence part"}
    init, init_arrays = merged_initial(initial_parts, window.player, views=True)
    arrays, _meta = seq
    frames = arrays["frames"]
    sel = (frames >= window.start - overlap) & (frames <= window.end + overlap)
    if init is None or not sel.any():  # nothing fitted within reach (its initial window failed: reported there)
        save_text(part, {"frames": b"", "positions": b"", "E_s": b""}, {"frames": 0, "own_frames": 0})
        save_part(path, {"frames": np.zeros(0, np.int64)}, {"kind": kind, "window": asdict(window)})
        return {"part": part, "kind": kind, "frames": 0}
    # the initial parts given are only those the window reaches (its own and its neighbours'): select by frame
    isel = (init.frames >= window.start - overlap) & (init.frames <= window.end + overlap)
    if not np.array_equal(init.frames[isel], frames[sel]):
        return {"part": part, "kind": kind,
                "error": f"player {window.player} frames {window.start}-{window.end}: the initial "
                         f"parts and the sequence part disagree on the fitted frames"}
    sub = _initial_subset(init, isel)
    capture = Capture.open(capture_path, check=False)
    db = _database(database)
    lengths = None
    positions, shifts, warm = arrays["positions"][sel], arrays["shifts"][sel], False
    if whole:
        lengths = sequence_lengths(arrays, settings.optimise_settings().length_start)
    elif lengths_parts is not None:
        first = [load_part(Path(p), fields=("frames", "lengths", "body_width", "positions", "shifts"))
                 for p in lengths_parts]
        first = [x for x in first if x is not None and "lengths" in x[0] and len(x[0]["frames"])]
        if not first:
            return {"part": part, "kind": kind, "error": f"player {window.player} frames {window.start}-{window.end}: "
                                                         f"no window of the lengths pass was fitted"}
        weights = np.array([len(a["frames"]) for a, _m in first], dtype=np.float64)
        lengths = (np.stack([a["lengths"] for a, _m in first]) * weights[:, None]).sum(axis=0) / weights.sum()
        if settings.body_width == 0 and all("body_width" in a for a, _m in first):
            width = float((np.array([float(a["body_width"]) for a, _m in first]) * weights).sum() / weights.sum())
            settings = replace(settings, body_width=width)
        # A window the lengths pass fitted starts from that fit (its poses and camera shifts on its own frames),
        # not from the consistent poses again: eq. 4 then only follows the lengths and girth from that window's
        # to the mean, and stops within a few iterations where it would repeat the whole descent.
        mine = [a for a, m in first if m.get("window") == asdict(window)]
        if mine and kind == "optimise":
            at = np.searchsorted(frames[sel], mine[0]["frames"])
            if np.array_equal(frames[sel][np.minimum(at, sel.sum() - 1)], mine[0]["frames"]):
                positions, shifts = positions.copy(), shifts.copy()
                positions[at] = mine[0]["positions"]
                shifts[at] = mine[0]["shifts"]
                warm = True
    observations = unpack_views(init_arrays, window.player, capture.cameras)
    del init_arrays
    try:
        result = run_optimise(capture, db, window.player, sub, positions, settings, lengths=lengths,
                              shifts=shifts, errors=arrays["errors"][sel], observations=observations)
    except SpacetimeError as exc:
        return {"part": part, "kind": kind, "error": f"player {window.player} frames {window.start}-{window.end}: {exc}"}
    own = (result.frames >= window.start) & (result.frames <= window.end)
    pieces = {}
    if kind == "optimise" and np.isfinite(result.positions[own]).all() and np.isfinite(result.silhouette_error[own]).all():
        pieces = {"frames": json_items(result.frames[own]), "positions": json_items(result.positions[own], 6),
                  "E_s": json_items(result.silhouette_error[own], 6)}
    save_text(part, pieces, {"frames": len(result.frames), "own_frames": int(own.sum())})
    save_part(path, {"frames": result.frames, "positions": result.positions, "E_s": result.silhouette_error,
                     "shifts": result.shifts, "lengths": result.lengths, "body_width": np.array(result.body_width)},
              {"kind": kind, "window": asdict(window), "overlap": overlap, "energy_after": result.energy_after,
               "body_width": result.body_width, "iterations": result.iterations, "warm_start": warm,
               "energy_before": result.energy_before,
               "optimise_s": round(result.seconds, 3), "seconds": round(time.perf_counter() - started, 3)})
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
# of 100 frames with every player (1,350 tasks for a match; eq. 1's halo of 2 frames each side costs 4 %). The
# sequence stage in blocks of 5000 frames reaching 200 frames into each neighbour (a match's track of 135,000 frames
# makes 27 blocks; one block's task takes some 0.6 GB and 15 s where the whole track would take 7.7 GB and 220 s).
DEFAULT_CHUNK_FRAMES = 1000
DEFAULT_OVERLAP = 10
DEFAULT_LENGTHS_FRAMES = 5000
DEFAULT_INITIAL_FRAMES = 100
DEFAULT_SEQUENCE_FRAMES = 5000
DEFAULT_SEQUENCE_OVERLAP = 200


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


def sequence_blocks(frame_start: int, frame_end: int, sequence_frames: int, initial_frames: int) -> list[tuple[int, int]]:
    """The blocks (first, last frame reported) of the sequence stage: ``sequence_frames`` rounded up to whole
    initial windows (so that a block reads whole initial parts); one block for a track no longer than that."""
    size = max(initial_frames, -(-max(sequence_frames, 1) // initial_frames) * initial_frames)
    return [(s, min(s + size - 1, frame_end)) for s in range(frame_start, frame_end + 1, size)]


# -- the tasks' order: the critical path first ----------------------------------------------------------------------- #
# Dask runs, among the ready tasks, those of higher ``priority`` first (earlier submissions first among equals).
# run_chunked gives each task its upward rank (:func:`upward_ranks`: its estimated seconds plus the longest chain of
# estimated seconds after it to the end of the graph), so that the longest chains start first: a match's 270
# initial windows that the lengths windows' sequence blocks read (every one of a player's optimise windows waits for
# all his lengths windows) before the 1,080 others (in submission order every initial window goes first).
# The estimates, in seconds per frame a task reads, are the rates bench.bench_chunked measured on one worker (the
# held-out database; the sequence's from a match-sized block: 23.8 s for 5,400 frames read). Only their ratios
# matter: a priority orders the tasks and nothing waits for it to be right.
ESTIMATED_S_PER_FRAME = {"initial": 0.0186,  # per player-frame: every player of the window, eq. 1's halo read
                         "sequence": 0.0044, "lengths": 0.088, "optimise": 0.087,
                         "optimise_warm": 0.050}  # a window the lengths pass fitted starts from that fit


def _estimate(kind: str, frames: int, players: int = 1, warm: bool = False) -> float:
    """A task's estimated seconds (:data:`ESTIMATED_S_PER_FRAME`) for the ``frames`` it reads."""
    return ESTIMATED_S_PER_FRAME["optimise_warm" if warm else kind] * max(frames, 0) * players


def upward_ranks(seconds, deps) -> list[float]:
    """Each task's upward rank: its ``seconds`` plus the longest chain of seconds after it (the tasks that wait for
    it, those that wait for them...) to the end of the graph. ``deps[i]``: the indices of the tasks task ``i``
    waits for, each submitted before it (as run_chunked submits them)."""
    n = len(seconds)
    after, rank = [0.0] * n, [0.0] * n
    for i in range(n - 1, -1, -1):  # a task's followers come after it: theirs are done when it is reached
        rank[i] = float(seconds[i]) + after[i]
        for j in deps[i]:
            if not 0 <= j < i:
                raise ValueError(f"task {i} waits for task {j}, not one submitted before it")
            after[j] = max(after[j], rank[i])
    return rank


def _takes_priority(client) -> bool:
    """Whether ``client.submit`` takes a ``priority`` (Dask's Client does; an executor-like client may not)."""
    import inspect

    try:
        return "priority" in inspect.signature(client.submit).parameters
    except (AttributeError, TypeError, ValueError):
        return False


def _submit(client, plan: list) -> list:
    """The futures of run_chunked's ``plan`` ([(function, arguments, the indices of the tasks it waits for or None,
    key, estimated seconds)]) submitted in its order, each with its upward rank (milliseconds, an integer) for its
    ``priority`` when the client's submit takes one: a client without gets the same tasks in the same order."""
    ranks = upward_ranks([t[4] for t in plan], [t[2] or [] for t in plan])
    prioritise = _takes_priority(client)
    futures = []
    for (function, args, deps, key, _seconds), rank in zip(plan, ranks):
        options = {"priority": int(round(rank * 1000))} if prioritise else {}
        if deps is None:
            futures.append(client.submit(function, *args, pure=False, key=key, **options))
        else:
            futures.append(client.submit(_after(function), [futures[d] for d in deps], *args, pure=False, key=key,
                                         **options))
    return futures


def run_chunked(capture_path: Path, out: Path, database: Path, client, settings: EstimateSettings | None = None,
                chunk_frames: int = DEFAULT_CHUNK_FRAMES, overlap: int = DEFAULT_OVERLAP, progress=None,
                lengths_frames: int = DEFAULT_LENGTHS_FRAMES, initial_frames: int = DEFAULT_INITIAL_FRAMES,
                sequence_frames: int = DEFAULT_SEQUENCE_FRAMES, sequence_overlap: int = DEFAULT_SEQUENCE_OVERLAP,
                read_back: bool = True) -> dict:
    """Fit the capture's players (``settings.players``; default: all) with every stage in tasks on a Dask client
    (or anything with ``submit`` and ``gather``; each task goes with its ``priority``, :func:`_submit`, when the
    client's submit takes one).

    Returns a summary (tasks done and skipped, seconds, seconds and frames per kind of task, peak memory per
    worker, missing frames, ``fitted_frames`` per player, and with ``read_back`` the result read back as
    ``joints``: a match's result.json is tens of GB, leave it False there). Writes ``out`` like
    :func:`.pipeline.run` and keeps the parts under ``<out>.parts/`` for a rerun. ``chunk_frames`` and
    ``overlap``: the optimisation's windows (per player). ``lengths_frames``: how many of a player's frames the
    lengths pass refines the bone lengths on (:func:`lengths_windows`). ``initial_frames``: the initial stage's
    windows (one task for all the players over that many frames, each mask decoded once, as in one process),
    shorter than the optimisation's so that a match still makes enough tasks for every core.
    ``sequence_frames`` and ``sequence_overlap``: the sequence stage's blocks per player (:func:`sequence_blocks`;
    a track no longer than one block is chosen whole, as in one process).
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
    init_parts, init_windows, groups = {}, {}, {}
    masks = {}  # a window's masks' fingerprint, made once for all the players (a match's 1,350, not 29,700, times)
    for w in plan_windows(capture, ids, initial_frames):  # the initial stage: one task per time window, all players
        frames = range(max(capture.frame_start, w.start - halo), min(capture.frame_end, w.end + halo) + 1)
        if (frames.start, frames.stop) not in masks:
            masks[frames.start, frames.stop] = capture_fingerprint(capture, frames)
        key = _key("initial", asdict(w), sdict, db_print, masks[frames.start, frames.stop], PART_FORMAT, "views",
                   "prior", TEXT_FORMAT)
        path = str(parts / f"initial-p{w.player}-f{w.start}-{key}.npz")
        init_parts.setdefault(w.player, []).append(path)
        init_windows.setdefault(w.player, []).append((w, path))
        groups.setdefault((w.start, w.end), []).append((w, path))
    # The whole graph is planned before anything is submitted, so that each task goes with its priority (its
    # upward rank, :func:`upward_ranks`): plan[i] = (function, arguments, the plan's indices of the tasks it waits
    # for or None, its key, its estimated seconds).
    plan = []

    def task(function, args, key, seconds, deps=None) -> int:
        plan.append((function, args, deps, key, seconds))
        return len(plan) - 1

    def reads(lo, hi) -> int:
        return min(capture.frame_end, hi) - max(capture.frame_start, lo) + 1

    group_task = {}
    for (start, end), group in groups.items():
        key = _key("initial-task", [Path(p).name for _w, p in group])
        group_task[start, end] = task(initial_task, (str(capture_path), str(database), [w for w, _p in group],
                                                     settings, [p for _w, p in group]), f"initial-f{start}-{key}",
                                      _estimate("initial", reads(start - halo, end + halo), len(group)))
    spans = {pid: ([v.start for v, _p in own], [v.end for v, _p in own]) for pid, own in init_windows.items()}

    def near(w, reach: int) -> list[str]:
        """The initial parts a window or block (``start``, ``end``) reads: its own and those its overlap reaches
        into (never the whole track: a match's track does not fit in a worker). The player's windows are in frame
        order, one after the other."""
        starts, ends = spans[w.player]
        lo, hi = bisect.bisect_left(ends, w.start - reach), bisect.bisect_right(starts, w.end + reach)
        return [p for _v, p in init_windows[w.player][lo:hi]]

    blocks = sequence_blocks(capture.frame_start, capture.frame_end, sequence_frames, initial_frames)
    seq_tasks, seq_parts = {}, {}  # per player: [(block, path, task)]
    for pid in ids:
        for lo, hi in blocks:
            block = Window(pid, lo, hi)
            reach = sequence_overlap if len(blocks) > 1 else 0
            read = near(block, reach)
            key = _key("sequence", pid, [Path(p).name for p in read], settings.evidence, cw,
                       None if len(blocks) == 1 else [lo, hi, reach], TEXT_FORMAT)
            path = str(parts / f"sequence-p{pid}-f{lo}-{key}.npz")
            deps = [t for (s, e), t in group_task.items() if e >= lo - reach and s <= hi + reach]
            index = task(sequence_task, (str(capture_path), str(database), pid, read, settings, path,
                                         None if len(blocks) == 1 else (lo, hi), reach), f"sequence-{key}",
                         _estimate("sequence", reads(lo - reach, hi + reach)), deps)
            seq_parts.setdefault(pid, []).append(path)
            seq_tasks.setdefault(pid, []).append((block, path, index))

    def seq_near(w: Window, reach: int):
        """(paths, tasks) of the sequence blocks a window reads."""
        hit = [(p, t) for b, p, t in seq_tasks[w.player] if b.end >= w.start - reach and b.start <= w.end + reach]
        return [p for p, _t in hit], [t for _p, t in hit]

    lengths_tasks, lengths_parts, lengths_fitted = {}, {}, set()
    for pid in ids:  # the lengths pass: a few windows per player refine the bone lengths
        own = [w for w in windows if w.player == pid]
        for w in lengths_windows(own, lengths_frames):
            sp, st = seq_near(w, 0)
            key = _key("lengths", asdict(w), [Path(p).name for p in sp], odict)
            path = str(parts / f"lengths-p{pid}-f{w.start}-{key}.npz")
            lengths_parts.setdefault(pid, []).append(path)
            lengths_fitted.add(w)
            lengths_tasks.setdefault(pid, []).append(
                task(optimise_task, (str(capture_path), str(database), w, 0, near(w, 0), sp, settings, path, None,
                                     "lengths"), f"lengths-{key}", _estimate("lengths", reads(w.start, w.end)), st))
    opt_parts = {}
    per_player = {pid: sum(v.player == pid for v in windows) for pid in ids}
    for w in windows:  # eq. 4 in every window: one skeleton per player, windows overlapping
        alone = per_player[w.player] == 1
        fixed = None if alone else lengths_parts.get(w.player, [])
        sp, st = seq_near(w, overlap)
        if fixed == []:  # the track's robust lengths: every block of his sequence
            sp, st = seq_parts[w.player], [t for _b, _p, t in seq_tasks[w.player]]
        key = _key("optimise", asdict(w), overlap, [Path(p).name for p in sp], odict,
                   "alone" if alone else [Path(p).name for p in fixed], "width")
        path = str(parts / f"optimise-p{w.player}-f{w.start}-{key}.npz")
        opt_parts.setdefault(w.player, []).append((w, path))
        deps = (lengths_tasks.get(w.player) or []) + st
        task(optimise_task, (str(capture_path), str(database), w, overlap, near(w, overlap), sp, settings, path,
                             fixed, "optimise"), f"optimise-{key}",
             _estimate("optimise", reads(w.start - overlap, w.end + overlap), warm=bool(fixed) and w in lengths_fitted),
             deps)
    everything = _submit(client, plan)
    summaries = _wait(client, everything, progress)
    merging = time.perf_counter()
    errors = [s["error"] for s in summaries if s and s.get("error")] + [e for s in summaries if s for e in s.get("errors", [])]
    document, missing, fitted = merge(capture, ids, init_parts, seq_parts, opt_parts, overlap, settings, database,
                                      errors)
    for pid in ids:  # initial windows that failed (a missing or damaged mask) are not in any track
        for w, path in init_windows[pid]:
            if load_part(Path(path), fields=()) is None:
                reason = next((e for e in errors if e.startswith(f"player {pid} frames {w.start}-")), "task failed")
                missing.append({"player": str(pid), "frames": [w.start, w.end], "reason": reason})
    if not fitted:
        raise SpacetimeError(f"{capture.root}: no player could be fitted: " + "; ".join(errors[:3]))
    seconds = time.perf_counter() - started
    head = {k: document.pop(k) for k in ("format", "joints", "players")}
    document["timings"] = {"total_s": round(seconds, 3)}
    document["chunks"] = {"windows": len(windows), "chunk_frames": chunk_frames, "overlap": overlap,
                          "lengths_frames": lengths_frames, "initial_frames": initial_frames,
                          "sequence_blocks": len(blocks), "sequence_overlap": sequence_overlap, "parts": str(parts)}
    if missing:
        document["missing"] = missing
    document.update(head)
    write_document(Path(out), document)
    merge_seconds = time.perf_counter() - merging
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
    summary = {"tasks": len(everything), "computed": len(done),
               "skipped": sum(bool(s and s.get("skipped")) for s in summaries),
               "failed": errors, "seconds": seconds, "task_seconds": sum(s.get("seconds", 0.0) for s in done),
               "stages": stages, "merge_seconds": merge_seconds,
               "peak_rss_mb": max([s.get("rss_mb", 0.0) for s in done] + [0.0]), "worker_peak_rss_mb": workers,
               "task_rss_mb": [(s.get("kind"), s.get("pid"), round(s.get("rss_mb", 0.0), 1)) for s in done],
               "fitted_frames": fitted, "missing": missing}
    if read_back:
        from ..results.joints import read_joints

        summary["joints"] = read_joints(out)
    return summary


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


def merge(capture: Capture, ids, init_parts, seq_parts, opt_parts, overlap, settings, database, errors,
          fast: bool = True):
    """result.json's content from the parts: each frame's final pose from the window it lies deepest in.
    ``settings`` (EstimateSettings) are recorded as the single-process run records them.

    Returns (the document for :func:`write_document`, missing frames, {player: fitted frames}). A player whose
    parts all have their sidecars (``fast``) is written from the text the tasks made (:class:`Raw` lists: the
    client copies text); another one (a failed window, parts of an older run) from his parts' arrays, as before.
    Both give the same bytes."""
    from ..skeleton import FIT_JOINTS
    from ..results.joints import JOINTS_FORMAT

    players, stages, missing, fitted = {}, {"initial": {}, "consistent": {}, "final": {}}, [], {}
    reader = TextReader()
    for pid in ids:
        done = _merge_fast(reader, pid, init_parts[pid], seq_parts[pid], opt_parts[pid]) if fast else None
        if done is None:
            done = _merge_slow(capture, pid, init_parts[pid], seq_parts[pid], opt_parts[pid], overlap, errors, missing,
                               settings.optimise_settings().length_start)
        if done is None:
            continue
        entry, staged, n = done
        players[str(pid)] = entry
        for stage, value in staged.items():
            stages[stage][str(pid)] = value
        fitted[str(pid)] = n
    document = {"fps": capture.fps, "stage": "final", "stages": stages,
                "settings": {"initial": asdict(settings.initial_settings())}, "database": str(database),
                "format": JOINTS_FORMAT, "joints": list(FIT_JOINTS), "players": players}
    return document, missing, fitted


def _final_extra(opt_parts, lengths_default):
    """The final stage's per-player values: the windows' (fixed, shared) bone lengths and girth."""
    lengths, widths, weights = lengths_default, [], []
    for _w, path in opt_parts:
        part = load_part(Path(path), fields=("frames", "lengths", "body_width"))
        if part is None or not len(part[0].get("frames", [])):
            continue
        lengths = part[0]["lengths"]
        if "body_width" in part[0]:
            widths.append(float(part[0]["body_width"]))
            weights.append(len(part[0]["frames"]))
    out = {"bone_lengths": np.round(lengths, 4).tolist()} if lengths is not None else {}
    if widths:  # one girth when the lengths pass fixed it (else each window's own, frame-weighted)
        out["body_width"] = round(float(np.average(widths, weights=weights)), 4)
    return out


def _merge_fast(reader: TextReader, pid, init_parts, seq_parts, opt_parts):
    """A player's result.json entries as Raw lists of his parts' sidecars; None when a part or sidecar is missing
    or a window failed (the slow path then reports what). Reads no part but the sequence's and the windows' metadata
    (criteria, energies, lengths): the parts are in frame order (the driver's plan)."""
    if not all(reader.has(p) for p in init_parts):
        return None
    inits = [p for p in init_parts if reader.meta(p).get("frames")]
    if not inits:
        return None
    cameras = list(reader.meta(inits[0])["cameras"])
    if any(list(reader.meta(p)["cameras"]) != cameras for p in inits):
        return None
    keys = ["frames", "positions", "E_t"] + [f"cam{c}_{k}" for c in range(len(cameras))
                                             for k in ("entries", "shifts", "joints2d")]
    with_lengths = reader.has(inits[0], "cam0_hypothesis_lengths")
    if with_lengths:
        keys += [f"cam{c}_hypothesis_lengths" for c in range(len(cameras))]
    with_candidates = reader.has(inits[0], "cand_positions")
    if with_candidates:
        keys += ["cand_positions", "cand_E_t", "cand_shifts"]
    if not all(reader.has(p, *keys) for p in inits):
        return None
    if not all(reader.has(p) and (not reader.meta(p).get("frames") or
                                  reader.has(p, "frames", "positions", "flips", "criterion", "candidate"))
               for p in seq_parts):
        return None
    spart = [p for p in seq_parts if reader.meta(p).get("frames")]
    if not spart:
        return None
    n_frames = sum(reader.meta(p)["frames"] for p in spart)
    if not all(reader.has(p, "frames", "positions", "E_s") for _w, p in opt_parts):
        return None  # a failed window (its neighbours' overlap may stand in: the slow path)
    opts = [p for _w, p in opt_parts]
    if sum(reader.meta(p).get("own_frames", -1) for p in opts) != n_frames:
        return None  # the windows fitted other frames than the sequence has: the slow path sorts it out
    seq_meta = load_sequence(spart, fields=("frames",))
    if seq_meta is None:
        return None
    seq_meta = seq_meta[1]

    def raw(parts, key):
        return Raw(reader, [(p, key) for p in parts])

    initial = {"E_t": raw(inits, "E_t"),
               "cameras": {name: {"entries": raw(inits, f"cam{c}_entries"), "shifts": raw(inits, f"cam{c}_shifts"),
                                  "joints2d": raw(inits, f"cam{c}_joints2d"),
                                  **({"hypothesis_lengths": raw(inits, f"cam{c}_hypothesis_lengths")}
                                     if with_lengths else {})}
                           for c, name in enumerate(cameras)},
               "E_t_definition": "mean joint reprojection error (px) / silhouette height (px), after camera shifts"}
    if with_candidates:
        initial["candidates"] = {"positions": raw(inits, "cand_positions"), "E_t": raw(inits, "cand_E_t"),
                                 "shifts": raw(inits, "cand_shifts"),
                                 "note": "per frame the best combinations of the cameras' hypotheses, best first; "
                                         "E_t -1: none"}
    final = _final_extra(opt_parts, None)
    final = {"bone_lengths": final["bone_lengths"], "E_s": raw(opts, "E_s"),
             **({"body_width": final["body_width"]} if "body_width" in final else {})}
    entry = {"initial": initial,
             "consistent": {"flips_vs_initial": raw(spart, "flips"), "criterion": raw(spart, "criterion"),
                            "global": seq_meta.get("energies"), "candidate": raw(spart, "candidate")},
             "final": final, "frames": raw(opts, "frames"), "positions": raw(opts, "positions")}
    staged = {"initial": {"frames": raw(inits, "frames"), "positions": raw(inits, "positions")},
              "consistent": {"frames": raw(spart, "frames"), "positions": raw(spart, "positions")},
              "final": {"frames": raw(opts, "frames"), "positions": raw(opts, "positions")}}
    return entry, staged, n_frames


def _merge_slow(capture, pid, init_parts, seq_parts, opt_parts, overlap, errors, missing, length_start="median"):
    """A player's result.json entries from his parts' arrays (each frame's final pose from the window it lies
    deepest in, a failed window's frames from its neighbours' overlap where they reach), or None (not fitted)."""
    init = merged_initial(init_parts, pid)
    seq = load_sequence(seq_parts)
    if init is None or seq is None:
        missing.append({"player": str(pid), "frames": [capture.frame_start, capture.frame_end],
                        "reason": next((e for e in errors if f"player {pid}" in e), "not fitted")})
        return None
    arrays, meta = seq
    frames = arrays["frames"]
    final = np.full(arrays["positions"].shape, np.nan)
    depth = np.full(len(frames), -1)
    e_s = np.full(len(frames), np.nan)
    lengths = sequence_lengths(arrays, length_start)
    for w, path in opt_parts:
        part = load_part(Path(path))
        if part is None or not len(part[0].get("frames", [])):
            lost = frames[(frames >= w.start) & (frames <= w.end)]
            if len(lost):
                missing.append({"player": str(pid), "frames": [int(lost[0]), int(lost[-1])],
                                "reason": next((e for e in errors if f"frames {w.start}-" in e), "task failed")})
            continue
        a, _m = part
        idx = np.searchsorted(frames, a["frames"])
        d = np.minimum(a["frames"] - (w.start - overlap), (w.end + overlap) - a["frames"])
        better = d > depth[idx]
        final[idx[better]] = a["positions"][better]
        e_s[idx[better]] = a["E_s"][better]
        depth[idx[better]] = d[better]
    fitted = np.isfinite(final).all(axis=(1, 2))
    lost = ~fitted
    final_extra = _final_extra(opt_parts, lengths)
    extra = {"initial": init.extra(), "consistent": {"flips_vs_initial": arrays["flips"].astype(int).tolist(),
                                                     "criterion": meta.get("criterion"), "global": meta.get("energies"),
                                                     "candidate": arrays["chosen"].astype(int).tolist()},
             "final": {"bone_lengths": final_extra["bone_lengths"],
                       "E_s": np.round(np.where(fitted, e_s, -1.0), 6).tolist()}}
    if "body_width" in final_extra:
        extra["final"]["body_width"] = final_extra["body_width"]
    entry = {**extra, "frames": [int(f) for f in frames[fitted]], "positions": np.round(final[fitted], 6).tolist()}
    staged = {"initial": {"frames": init.frames.tolist(), "positions": init.positions.round(6).tolist()},
              "consistent": {"frames": frames.tolist(), "positions": arrays["positions"].round(6).tolist()},
              "final": {"frames": frames[fitted].tolist(), "positions": final[fitted].round(6).tolist()}}
    if lost.any():
        missing.append({"player": str(pid), "frames": [int(f) for f in frames[lost]][:1000],
                        "reason": "its optimisation window failed"})
    return entry, staged, int(fitted.sum())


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
