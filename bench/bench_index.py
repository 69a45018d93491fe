"""Benchmark: the own silhouette index against faiss's inverted-file indexes, through the same exact re-ranking.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_index.py [--database .cache/databases/default.stpdb]
        [--captures s02_walk_3cam,s02_jump_3cam,s09_run_3cam_exact,s02_run_2cam,s02_walk_2cam] [--frames 100]
        [--window 5] [--clean] [--occluder 8] [--cut 0] [--methods own,ivfflat,ivfpq,binary]

faiss-cpu is not a dependency of the add-on; install it beside numpy 1.x for this benchmark only
(``.venv/bin/python -m pip install --no-deps faiss-cpu==1.15.1``).

Every method only replaces the per-frame shortlists (``SilhouetteIndex.search``); the rest of
``Matcher._indexed_candidates`` stays as it is: every window frame's shortlist moved back to frame t, the windowed
PCA distance (with the occlusion term) keeping the best ``rerank``, and the exact windowed eq. 1 among those. So
recall differences come from candidate generation only. (The own search returns its shortlists' PCA distances,
which the pre-ranking reuses; a faiss stand-in's get them from ``SilhouetteIndex.distances``, outside candidate
generation's time.) Methods:

* own: the database's stored index (PCA coordinates, k-means clusters, probe nearest clusters; a partly occluded
  frame's distances leave out the entries' energy in its occluded cells, ``SilhouetteIndex.hidden``, and the best of
  them get the exact count of mismatching valid cells, ``SilhouetteIndex.search``'s ``exact``);
* faiss IVFFlat on the same PCA coordinates and the same clusters (the own index's centroids as the coarse
  quantizer): the own shortlists of clean frames, scanned by faiss instead of numpy (faiss has no occlusion term);
* faiss IVFPQ on the PCA coordinates (same clusters, 32 x 8-bit codes on the residuals);
* faiss IndexBinaryIVF: Hamming distance on the 160-byte packed silhouettes, its own binary k-means; occluded query
  cells take the database's majority value.

Queries are the development captures' silhouettes (``../shared/samples``): by default all five of them
(``bench.devset.DEV_CAPTURES``), the first 100 frames of each camera, 13 sequences and 730 camera-frames, so that
recall is judged on 1,460 hits (each 0.07 %); the set measured before, three captures' first 40 frames (9 sequences,
318 camera-frames, 636 hits), is ``--captures s02_walk_3cam,s02_jump_3cam,s09_run_3cam_exact --frames 40``, and
it recalled more (0.991 against 0.977 before the occluded frames' exact re-scoring). They hold one player each,
so a synthetic occluder (:func:`occlude`, ``--occluder`` cells wide) crosses half of each sequence's frames unless
``--clean``. The reference is the exhaustive eq. 1 top-2 (``Matcher(db, exhaustive=True)``); recall is the share
of it in each setting's top-2, over all frames, the clean and the occluded ones. Times are per camera-frame on one
thread (OPENBLAS_NUM_THREADS=1 and faiss.omp_set_num_threads(1), set here before numpy loads): candidate generation
(the shortlists, the query's projection and its occlusion terms) and the whole ``candidates`` call, the faster of two
runs after a warm-up pass; the build column is each faiss index's one-time construction (the own index is stored in
the database). ``--cut N`` runs on the database's first ~N entries (re-indexed) for development; ``--methods own``
skips faiss (which is then not needed). Writes ``bench/out/index.md``.
"""
import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from addon.core.atomic import write_text  # noqa: E402
from addon.core.database.format import PoseDatabase  # noqa: E402
from addon.core.database.index import SilhouetteIndex  # noqa: E402
from addon.core.database.silhouette import GRID_CELLS, pack  # noqa: E402
from addon.core.estimate.matching import Matcher, Query  # noqa: E402

OUT = REPO / "bench" / "out" / "index.md"
CAPTURES = "s02_walk_3cam,s02_jump_3cam,s09_run_3cam_exact,s02_run_2cam,s02_walk_2cam"  # devset.DEV_CAPTURES
METHODS = ("own", "ivfflat", "ivfpq", "binary")


def queries(names: list[str], frames: int) -> list[Query]:
    """Per development capture and camera, the first ``frames`` frames of player 1's silhouettes."""
    from bench.devset import available
    from addon.core.capture.format import Capture
    from addon.core.estimate.initial import observe

    out = []
    for path in available(names):
        cap = Capture.open(path)
        obs = observe(cap, [1], range(cap.frame_start, min(cap.frame_end, cap.frame_start + frames - 1) + 1))
        out += [obs[1, c.name].query for c in cap.cameras]
    if not out:
        raise SystemExit(f"none of the captures {names} is under {REPO.parent / 'shared' / 'samples'}")
    return out


class Timed:
    """Adds up the seconds spent in ``fn``; with ``window`` and ``views`` (a search function: (shortlists, their
    distances)) it also keeps, outside the timing, each call's :func:`unions`."""

    def __init__(self, fn, window: int = 0, views: int = 0):
        self.fn, self.seconds, self.window, self.views, self.calls = fn, 0.0, window, views, []

    def __call__(self, *args):
        t0 = time.perf_counter()
        out = self.fn(*args)
        self.seconds += time.perf_counter() - t0
        if self.window:
            self.calls.append(unions(out[0], args[1], self.window, self.views))
        return out


class FaissShortlists:
    """Stands in for the own index inside ``Matcher._indexed_candidates``: faiss makes the per-frame shortlists;
    ``project`` and ``distances`` (the windowed PCA pre-ranking) stay the own index's, so that only candidate
    generation differs. ``search(z, grids, valid, present)`` returns (T', shortlist) entry ids, -1 padded."""

    def __init__(self, own: SilhouetteIndex, index, search, shortlist: int):
        self.own, self.index, self.shortlist = own, index, shortlist
        self.timed_search = Timed(search)
        self.project, self.distances, self.hidden, self.offset = own.project, own.distances, own.hidden, own.offset
        self.query = None  # the query being matched: the binary index needs its silhouettes, not their projection

    def search(self, z: np.ndarray, present: np.ndarray, hidden=None, exact=None) -> tuple[list, list]:
        """The own index's ``search``: the faiss shortlists (timed) and their PCA distances without the constant
        (what the own search has at hand; here gathered, untimed). ``exact`` is ignored: the stand-ins' occluded
        frames get no exact re-scoring."""
        out = [np.zeros(0, np.int64) for _ in range(len(z))]
        frames = np.flatnonzero(present)
        if len(frames):
            ids = self.timed_search(self.index, z[frames], self.query, frames, self.shortlist)
            for t, row in zip(frames, ids):
                out[t] = row[row >= 0].astype(np.int64)  # faiss returns them best first
        hidden = hidden if hidden is not None else [None] * len(z)
        return out, [self.own.distances(z[t], out[t], hidden[t], 0.0) for t in range(len(z))]


def build_ivf(db, own: SilhouetteIndex, pq: int = 0):
    """faiss IVF on the stored PCA coordinates with the own index's clusters as its coarse quantizer."""
    import faiss

    k = own.sorted_coords.shape[1]
    quantizer = faiss.IndexFlatL2(k)
    quantizer.add(own.centroids)
    if pq:
        index = faiss.IndexIVFPQ(quantizer, k, len(own.centroids), pq, 8)
        rng = np.random.default_rng(0)
        index.train(own.sorted_coords[np.sort(rng.choice(len(own.sorted_coords), min(65536, len(own.sorted_coords)),
                                                         replace=False))])
    else:
        index = faiss.IndexIVFFlat(quantizer, k, len(own.centroids))
    index.add_with_ids(own.sorted_coords, own.order)
    return index


def search_ivf(index, z, query, frames, k):
    return index.search(np.ascontiguousarray(z, np.float32), k)[1]


def build_binary(db, own: SilhouetteIndex, sample: int = 40000, iterations: int = 12):
    """faiss IndexBinaryIVF on the packed silhouettes (Hamming), trained by faiss's k-means on a sample, with as
    many lists, training points and iterations as the own index (:func:`build_index`)."""
    import faiss

    bits = np.asarray(db.bits)
    nonempty = np.flatnonzero(bits.any(axis=1))
    rng = np.random.default_rng(0)
    train = bits[np.sort(rng.choice(nonempty, size=min(sample, len(nonempty)), replace=False))]
    index = faiss.IndexBinaryIVF(faiss.IndexBinaryFlat(GRID_CELLS), GRID_CELLS, len(own.centroids))
    index.cp.niter = iterations
    index.train(np.ascontiguousarray(train))
    index.add_with_ids(np.ascontiguousarray(bits[nonempty]), nonempty.astype(np.int64))
    index.majority = own.mean > 0.5  # occluded query cells take the value most entries have there
    return index


def search_binary(index, z, query, frames, k):
    grids = np.where(query.valid[frames], query.grids[frames], index.majority.reshape(query.grids.shape[1:]))
    return index.search(np.ascontiguousarray(pack(grids)), k)[1]


def run(matcher: Matcher, qs, window: int, shortlists: Timed, project: list, rerank: int | None = None):
    """(per-sequence candidates, candidate-generation seconds, total seconds); ``shortlists``: the timed search,
    which keeps its calls' unions; ``project``: the timed parts of candidate generation besides ``shortlists``, or
    (a faiss stand-in) instead of it when they hold ``shortlists.generation``; ``rerank`` overrides how many
    pre-ranked candidates get the exact eq. 1."""
    generation = [getattr(shortlists, "generation", shortlists)] + project
    for part in [shortlists] + generation:
        part.seconds = 0.0
    shortlists.calls = []
    results = []
    t0 = time.perf_counter()
    for q in qs:
        if isinstance(matcher.index, FaissShortlists):
            matcher.index.query = q
        if rerank is None:
            results.append(matcher.candidates(q, window, count=8))
        else:
            results.append(matcher._indexed_candidates(q, window, 8, 1.0, rerank=rerank))
    return results, sum(part.seconds for part in generation), time.perf_counter() - t0


def recall(qs, found, exact, occluded: bool | None = None) -> float:
    """Share of the exhaustive top-2 in ``found``'s top-2, over all frames or only the (un)occluded ones."""
    hits = []
    for q, (a, _ac), (e, _ec) in zip(qs, found, exact):
        for t in np.flatnonzero(q.present):
            if occluded is None or occluded == (not q.valid[t].all()):
                hits += list(np.isin(e[t, :2], a[t, :2]))
    return float(np.mean(hits))


def recall_up_to_ties(qs, found, exact, tolerance: float = 1e-6) -> float:
    """:func:`recall` where a found entry whose cost equals an exhaustive top-2 entry's (another entry with the same
    silhouettes over the window) counts as that entry; each found entry stands for one exhaustive entry at most."""
    hits = []
    for q, (a, ac), (e, ec) in zip(qs, found, exact):
        for t in np.flatnonzero(q.present):
            unused = [True, True]
            for j in range(2):
                match = [k for k in range(2)
                         if unused[k] and (a[t, k] == e[t, j] or abs(ac[t, k] - ec[t, j]) <= tolerance)]
                hits.append(bool(match))
                if match:
                    unused[match[0]] = False
    return float(np.mean(hits))


def unions(lists: list[np.ndarray], present: np.ndarray, window: int, V: int, neighbour: int = 768) -> dict:
    """{frame: the candidates that reach its windowed pre-ranking}: the window's shortlists moved back to it (as
    ``Matcher._indexed_candidates`` does at frame ratio 1; clip ends ignored)."""
    half, T = window // 2, len(lists)
    out = {}
    for t in np.flatnonzero(present):
        parts = [lists[t + i][:len(lists[t + i]) if i == 0 else neighbour] - i * V
                 for i in range(-half, half + 1) if 0 <= t + i < T]
        out[t] = np.unique(np.concatenate(parts))
    return out


def coverage(qs, calls: list[dict], exact) -> float:
    """Share of the exhaustive top-2 among the candidates that reach the pre-ranking."""
    hits = []
    for q, union, (e, _ec) in zip(qs, calls, exact):
        for t in np.flatnonzero(q.present):
            hits += list(np.isin(e[t, :2], union.get(t, [])))
    return float(np.mean(hits))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--database", type=Path, default=REPO / ".cache" / "databases" / "default.stpdb")
    parser.add_argument("--captures", default=CAPTURES)
    parser.add_argument("--frames", type=int, default=100, help="query frames per camera")
    parser.add_argument("--window", type=int, default=5)
    parser.add_argument("--clean", action="store_true", help="no synthetic occluder (see occlude)")
    parser.add_argument("--occluder", type=int, default=8, help="the occluder's width in grid cells (of 32; a "
                        "silhouette is about 15 wide)")
    parser.add_argument("--cut", type=int, default=0, help="use only the database's first ~N entries (development)")
    parser.add_argument("--methods", default=",".join(METHODS), help="which of " + ", ".join(METHODS) + " to run")
    args = parser.parse_args()
    methods = args.methods.split(",")
    if set(methods) - set(METHODS):
        parser.error(f"unknown methods {sorted(set(methods) - set(METHODS))}; choose from {', '.join(METHODS)}")
    if set(methods) - {"own"}:
        import faiss

        faiss.omp_set_num_threads(1)
    tmp = tempfile.TemporaryDirectory()
    db = PoseDatabase.load(args.database, verify=False)
    if args.cut:
        from bench.bench_matching import cut

        db = cut(db, args.cut, Path(tmp.name) / "cut.stpdb")
    qs = queries(args.captures.split(","), args.frames)
    if not args.clean:
        from bench.devset import occlude

        qs = occlude(qs, args.occluder)
    n_frames = sum(int(q.present.sum()) for q in qs)
    occluded = np.mean([1 - q.valid[t].mean() for q in qs for t in np.flatnonzero(q.present)])
    occluded_frames = sum(int((~q.valid[q.present]).any(axis=(1, 2)).sum()) for q in qs)
    load = os.getloadavg()
    head = (f"{db.n_entries} entries, {len(qs)} query sequences ({args.captures}), {n_frames} camera-frames, window "
            f"{args.window}; {occluded_frames} camera-frames partly occluded, {occluded:.1%} of all query cells; one "
            f"thread; load average at the start {load[0]:.2f}")
    print(head, flush=True)

    matcher = Matcher(db, exhaustive=True)
    t0 = time.perf_counter()
    exact = [matcher.candidates(q, args.window, count=8) for q in qs]
    t_exact = time.perf_counter() - t0
    print(f"exhaustive: {t_exact / n_frames * 1000:.1f} ms / camera-frame", flush=True)
    matcher.exhaustive = False
    own = matcher.index
    if own is None:
        raise SystemExit(f"{args.database} has no index")
    t0 = time.perf_counter()
    SilhouetteIndex(db.arrays)  # what each estimate pays to open the index
    t_open = time.perf_counter() - t0
    head += (f"; opening the index (``SilhouetteIndex``, coordinates stored "
             f"{np.asarray(db.arrays['index_coords']).dtype}) {t_open:.2f} s")
    own_shortlists = Timed(own.search, args.window, db.n_views)
    project = [Timed(own.project), Timed(own.hidden), Timed(own.offset)]
    own.search, (own.project, own.hidden, own.offset) = own_shortlists, project
    no_term = Timed(lambda valid, present=None: [None] * len(valid))
    rows = [("exhaustive eq. 1 (reference)", "-", "1.0000", "1.0000", "1.0000", "1.0000", "-", "-", "-",
             f"{t_exact / n_frames * 1000:.2f}", "-")]
    loads = [os.getloadavg()[0]]

    def measure(name, setting, build_s, shortlists, rerank=None):
        # a whole pass first: warms the memory map and caches, so that the first setting measured is not the slower
        run(matcher, qs, args.window, shortlists, project, rerank)
        _found, t_gen, t_total = run(matcher, qs, args.window, shortlists, project, rerank)
        found, t_gen2, t_total2 = run(matcher, qs, args.window, shortlists, project, rerank)  # the faster of two
        t_gen, t_total = min(t_gen, t_gen2), min(t_total, t_total2)
        sizes = [len(c) for call in shortlists.calls for c in call.values()]
        rows.append((name, setting, f"{recall(qs, found, exact):.4f}", f"{recall_up_to_ties(qs, found, exact):.4f}",
                     f"{recall(qs, found, exact, False):.4f}", f"{recall(qs, found, exact, True):.4f}",
                     f"{np.mean(sizes):.0f}", f"{coverage(qs, shortlists.calls, exact):.4f}",
                     f"{t_gen / n_frames * 1000:.2f}", f"{t_total / n_frames * 1000:.2f}", build_s))
        loads.append(os.getloadavg()[0])
        print(" | ".join(rows[-1]), flush=True)

    defaults = (own.probe, own.shortlist)
    pool_default = (own.pool, own.rescore)
    rerank_default = Matcher._indexed_candidates.__defaults__[1]
    own_settings = [defaults, (16, 768), (32, 768), (64, 768), (24, 384), (24, 1536)]
    for probe, shortlist in own_settings if "own" in methods else []:
        own.probe, own.shortlist = min(probe, len(own.centroids)), shortlist
        default = (f" (default; exact eq. 1 on the best {rerank_default} pre-ranked)"
                   if (probe, shortlist) == defaults else "")
        measure("own index (numpy)", f"probe {probe}, shortlist {shortlist}{default}", "stored", own_shortlists)
    own.probe, own.shortlist = defaults
    if "own" in methods:
        own.hidden = no_term
        measure("own index (numpy)", "defaults without the occlusion term (occluded cells charged at the mean)",
                "stored", own_shortlists)
        own.hidden = project[1]
    if "own" in methods:
        own.pool, own.rescore = 4096, 0
        measure("own index (numpy)", "defaults without the exact re-scoring of occluded frames, pool 4096 (the "
                "defaults before it)", "stored", own_shortlists)
        own.pool, own.rescore = pool_default
    for rerank in (128, 256, 512) if "own" in methods else []:
        measure("own index (numpy)", f"defaults, exact eq. 1 on the best {rerank} pre-ranked (not {rerank_default})",
                "stored", own_shortlists, rerank=rerank)
    if "own" in methods:
        measure("own index (numpy)", "defaults, exact eq. 1 on every candidate (no PCA pre-ranking)", "stored",
                own_shortlists, rerank=1 << 30)

    stand_ins = [("ivfflat", "faiss IVFFlat, PCA coords, own clusters", lambda: build_ivf(db, own), search_ivf),
                 ("ivfpq", "faiss IVFPQ 32x8, PCA coords, own clusters", lambda: build_ivf(db, own, pq=32), search_ivf),
                 ("binary", "faiss IndexBinaryIVF, Hamming on bits", lambda: build_binary(db, own), search_binary)]
    for name, build, search in [(n, b, s) for key, n, b, s in stand_ins if key in methods]:
        t0 = time.perf_counter()
        index = build()
        build_s = f"{time.perf_counter() - t0:.1f} s"
        print(f"{name}: built in {build_s}", flush=True)
        settings = [(32, 768), (64, 768)]
        settings += [(128, 1536)] if "Binary" in name else []
        for nprobe, shortlist in settings:
            index.nprobe = nprobe
            stand_in = FaissShortlists(own, index, search, shortlist)
            stand_in.search = Timed(stand_in.search, args.window, db.n_views)  # for its calls' unions
            stand_in.search.generation = stand_in.timed_search  # candidate generation: faiss's search alone
            matcher.index = stand_in
            measure(name, f"nprobe {nprobe}, shortlist {shortlist}", build_s, stand_in.search)
        matcher.index = own
        del index

    load = os.getloadavg()
    table = ["| method | setting | recall of the exhaustive top-2 | same, up to ties | recall, clean frames | "
             "recall, occluded frames | candidates to pre-rank (mean) | exhaustive top-2 among them | "
             "candidate generation ms / camera-frame | total ms / camera-frame | one-time build |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    table += ["| " + " | ".join(r) + " |" for r in rows]
    text = (f"# Index benchmark\n\n`{' '.join(['bench/bench_index.py'] + sys.argv[1:])}`\n\n{head}; 1-minute load "
            f"average between {min(loads):.2f} and {max(loads):.2f} during the timings, {load[0]:.2f} at the end.\n\n"
            f"Candidate generation is the shortlists, the query's projection and its occlusion terms; the total "
            f"includes the shared windowed re-ranking (`Matcher._indexed_candidates`). Candidates to pre-rank: the "
            f"union of the window's shortlists per frame, which the windowed PCA distance cuts to {rerank_default} for "
            f"the exact eq. 1; the next column "
            f"is the recall the re-ranking could reach from them (clip ends ignored, so slightly optimistic). Up to "
            f"ties: a found entry with the same cost (to 1e-6) as an exhaustive one counts as it.\n\n"
            + "\n".join(table) + "\n")
    OUT.parent.mkdir(parents=True, exist_ok=True)
    write_text(OUT, text)
    print(text)
    tmp.cleanup()


if __name__ == "__main__":
    main()
