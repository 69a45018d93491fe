"""The silhouette index (PCA, k-means clusters, exact re-ranking) against the exhaustive scan of eq. 1.

The database is the real builder's (``walks_db``: rendered silhouettes of four clips) grown past the size where
databases get an index, through the builder's own writer, by copies of its segments mirrored left to right and
moved by a cell: silhouettes a real build could hold (the poses a little off-centre), each copy a segment of its
own with its temporal neighbours (the 3D poses are copied as they are: only the silhouettes are searched). The
queries are the sample capture's own silhouettes in its three cameras.
"""
import numpy as np
import pytest

from addon.core.capture.format import Capture
from addon.core.database.assemble import Segment, database_arrays, database_segments
from addon.core.database.format import save_database
from addon.core.database.index import (HIDDEN_FLOOR, INDEX_ARRAYS, INDEX_MIN_ENTRIES, SilhouetteIndex, _about,
                                       _smallest, build_index)
from addon.core.database.silhouette import GRID_CELLS, GRID_H, GRID_W, pack, unpack
from addon.core.estimate.initial import observe
from addon.core.estimate.matching import Matcher
from addon.core.skeleton import FIT_SKELETON

TOP = 2  # what the initial stage keeps of eq. 1's ranking (its two hypotheses)
WINDOW = 5  # eq. 1 over five frames: the index's candidates of a frame come from every frame of the window
VARIANTS = [(flip, dx, dy) for flip in (False, True) for dx, dy in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1),
                                                                      (1, 1), (-1, -1))]


def moved(segment: Segment, flip: bool, dx: int, dy: int) -> Segment:
    """The segment's silhouettes (and 2D joints) mirrored left to right, then moved by (dx, dy) cells."""
    grids = unpack(segment.bits)
    joints = segment.joints2d.copy()
    if flip:
        grids = grids[..., ::-1]
        joints = joints[..., FIT_SKELETON.mirror, :]
        joints[..., 0] = GRID_W - joints[..., 0]
    out = np.zeros_like(grids)
    out[..., max(dy, 0):GRID_H + min(dy, 0), max(dx, 0):GRID_W + min(dx, 0)] = \
        grids[..., max(-dy, 0):GRID_H + min(-dy, 0), max(-dx, 0):GRID_W + min(-dx, 0)]
    joints += np.array([dx, dy], np.float32)
    return Segment(pack(out), joints, segment.fit, segment.source, segment.mirrored, segment.build,
                   segment.source_frames)


@pytest.fixture(scope="module")
def large_db(walks_db, tmp_path_factory):
    copies = -(-INDEX_MIN_ENTRIES // walks_db.n_entries) + 1  # past the threshold, with a copy to spare
    assert copies <= len(VARIANTS), f"walks_db has {walks_db.n_entries} entries: too few to grow past the threshold"
    segments = database_segments(walks_db)
    grown = [moved(s, *variant) for variant in VARIANTS[:copies] for s in segments]
    views = np.stack([np.asarray(walks_db.view_azimuth), np.asarray(walks_db.view_elevation)], axis=1)
    template = {k: np.asarray(v) for k, v in walks_db.arrays.items() if k.startswith("template_")}
    arrays = database_arrays(grown, views, template)
    header = {k: v for k, v in walks_db.header.items() if k not in ("arrays", "counts", "format", "version", "grid")}
    return save_database(tmp_path_factory.mktemp("index") / "large.stpdb", header, arrays)


@pytest.fixture(scope="module")
def queries(sample_path):
    capture = Capture.open(sample_path)
    return [obs.query for obs in observe(capture, [1]).values()]


@pytest.fixture(scope="module")
def exhaustive_top(large_db, queries):
    return top_entries(Matcher(large_db, exhaustive=True), queries)


@pytest.fixture(scope="module")
def occluded_queries(queries):
    from bench.devset import occlude

    return occlude(queries, width=10)


@pytest.fixture(scope="module")
def exhaustive_occluded_top(large_db, occluded_queries):
    return top_entries(Matcher(large_db, exhaustive=True), occluded_queries)


def top_entries(matcher: Matcher, queries) -> tuple[np.ndarray, np.ndarray]:
    """(camera-frames, TOP) eq. 1's best entries and their costs, over the frames where the player is seen."""
    idx, cost = [], []
    for q in queries:
        i, c = matcher.candidates(q, WINDOW, count=8)
        idx.append(i[q.present, :TOP])
        cost.append(c[q.present, :TOP])
    return np.concatenate(idx), np.concatenate(cost)


def recall(truth: np.ndarray, found: np.ndarray) -> float:
    """The share of the exhaustive top entries that are among the found top entries of the same frame."""
    return float(np.mean([np.isin(t, f) for t, f in zip(truth, found)]))


def test_indexed_search_finds_the_exhaustive_top_two(large_db, walks_db, queries, exhaustive_top):
    assert large_db.n_entries >= INDEX_MIN_ENTRIES > walks_db.n_entries
    assert all(name in large_db.arrays for name in INDEX_ARRAYS)  # the writer indexed it
    indexed = Matcher(large_db)
    assert indexed.index is not None
    truth, truth_cost = exhaustive_top
    found, found_cost = top_entries(indexed, queries)
    assert len(truth) >= 150 and (truth >= 0).all()  # the player in most of the 3 x 60 camera-frames
    assert recall(truth, found) >= 0.99
    # what the index returns is eq. 1's exact cost of those entries, never better than the best there is
    assert (found_cost >= truth_cost - 1e-5).all()
    # the answer is not one any entry would give: the best entries fit far better than random ones
    rng = np.random.default_rng(0)
    random = rng.integers(0, large_db.n_entries, size=truth.shape)
    assert recall(truth, random) < 0.05
    some = indexed.frame_errors(queries[0])[:, ::97]  # per-frame errors of every 97th entry
    assert np.nanmedian(truth_cost) < 0.5 * np.nanmedian(some[np.isfinite(some)])


def test_indexed_search_on_the_small_real_database(walks_db, queries, occluded_queries):
    """The same recall on the real builder's small database (below the size threshold, so it stores no index: one is
    built here from its silhouettes), clean and through the passing occluder, while a trivial answer fails it."""
    assert walks_db.n_entries < INDEX_MIN_ENTRIES and SilhouetteIndex.of(walks_db) is None
    exhaustive = Matcher(walks_db, exhaustive=True)
    indexed = Matcher(walks_db)
    indexed.index = SilhouetteIndex(build_index(np.asarray(walks_db.bits)))
    assert indexed.index.probe < len(indexed.index.centroids)  # a part of the clusters is searched, not all
    for qs in (queries, occluded_queries):
        truth, truth_cost = top_entries(exhaustive, qs)
        found, found_cost = top_entries(indexed, qs)
        assert len(truth) >= 150 and (truth >= 0).all()
        assert recall(truth, found) >= 0.99
        assert (found_cost >= truth_cost - 1e-5).all()
        rng = np.random.default_rng(2)
        assert recall(truth, rng.integers(0, walks_db.n_entries, size=truth.shape)) < 0.05
        # nor does one frame's answer repeated over the sequence
        assert recall(truth, np.repeat(truth[len(truth) // 2][None], len(truth), axis=0)) < 0.2


def test_a_scrambled_index_is_caught(large_db, queries, exhaustive_top):
    """The recall above fails for an index that points at the wrong entries."""
    matcher = Matcher(large_db)
    rng = np.random.default_rng(1)
    shuffle = rng.permutation(len(matcher.index.order))
    matcher.index.order = matcher.index.order[shuffle]  # each cluster's coordinates now name other entries
    matcher.index.position[matcher.index.order] = np.arange(len(matcher.index.order))
    truth, _ = exhaustive_top
    found, _ = top_entries(matcher, queries)
    assert recall(truth, found) < 0.5


def test_pca_and_clusters_on_a_known_case():
    """Three silhouette prototypes with a few cells flipped: the PCA plane holds the prototypes' differences, the
    k-means clusters are the prototypes, and an empty silhouette is left out of the index."""
    rng = np.random.default_rng(3)
    prototypes = rng.random((3, GRID_H, GRID_W)) < 0.3
    label = np.repeat(np.arange(3), 400)
    noise = rng.random((len(label), GRID_H, GRID_W)) < 0.01
    grids = prototypes[label] ^ noise
    grids[7] = False  # a body that left the render
    arrays = build_index(pack(grids), components=8, clusters=3)
    basis = arrays["index_basis"]
    assert np.abs(basis.T @ basis - np.eye(8)).max() < 1e-4  # orthonormal
    centred = prototypes.reshape(3, GRID_CELLS) - prototypes.reshape(3, GRID_CELLS).mean(axis=0)
    in_plane = centred @ basis[:, :2]  # the prototypes' spread lies in the two leading components
    assert np.linalg.norm(in_plane) > 0.97 * np.linalg.norm(centred)
    # the stored coordinates are the silhouettes projected (float32), in cluster order
    order, offsets = arrays["index_order"], arrays["index_offsets"]
    x = grids.reshape(len(grids), GRID_CELLS)[order].astype(np.float32) - arrays["index_mean"]
    assert arrays["index_coords"].dtype == np.float32 and np.abs(arrays["index_coords"] - x @ basis).max() < 1e-3
    assert arrays["index_position"][7] == -1 and 7 not in order and len(order) == len(label) - 1
    clusters = [set(label[order[a:b]]) for a, b in zip(offsets[:-1], offsets[1:])]
    assert sorted(len(c) for c in clusters) == [1, 1, 1] and set.union(*clusters) == {0, 1, 2}
    assert np.array_equal(arrays["index_position"][order], np.arange(len(order)))


def partly_occluded(queries) -> np.ndarray:
    """Per camera-frame of :func:`top_entries`, whether some of its cells are possibly occluded."""
    return np.concatenate([~q.valid[q.present].all(axis=(1, 2)) for q in queries])


def test_indexed_search_of_occluded_frames(large_db, occluded_queries, exhaustive_occluded_top):
    """Through a passing occluder the index still finds eq. 1's best entries: the occlusion term leaves the hidden
    cells out of the PCA distances, as eq. 1 does; without it the occluded frames' recall drops."""
    truth, truth_cost = exhaustive_occluded_top
    hit = partly_occluded(occluded_queries)
    assert hit.sum() >= 50  # the occluder crosses a good part of the frames
    matcher = Matcher(large_db)
    found, found_cost = top_entries(matcher, occluded_queries)
    assert recall(truth, found) >= 0.99
    assert recall(truth[hit], found[hit]) >= 0.98
    assert (found_cost >= truth_cost - 1e-5).all()
    # the same search charging entries for what lies behind the occluder
    matcher.index.hidden = lambda valid, present=None: [None] * len(valid)
    blind, _ = top_entries(matcher, occluded_queries)
    assert recall(truth[hit], blind[hit]) <= recall(truth[hit], found[hit]) - 0.03  # 0.94 against 1.0 here


def test_a_float16_index_still_searches(large_db, queries, exhaustive_top):
    """Databases built before store the coordinates float16: converted at load, they give the same recall."""
    arrays = dict(large_db.arrays)
    assert np.asarray(arrays["index_coords"]).dtype == np.float32  # what the builder writes now
    arrays["index_coords"] = np.asarray(arrays["index_coords"]).astype(np.float16)
    matcher = Matcher(large_db)
    matcher.index = SilhouetteIndex(arrays)
    assert matcher.index.sorted_coords.dtype == np.float32
    truth, _ = exhaustive_top
    found, _ = top_entries(matcher, queries)
    assert recall(truth, found) >= 0.99


def test_occlusion_term_is_the_valid_cells_distance(large_db):
    """With the whole factor (floor 0), |V(q - m - B c)|^2 = distances(z, hidden, offset) for any entry coordinates
    c: the PCA distance over the valid cells to the entry's reconstruction. The default floor's pivoted Cholesky
    leaves out a positive semi-definite rest whose diagonal is below the floor, so the distances it gives are never
    below that one and exceed it by at most floor |c|_1^2; on average they stay close."""
    index = SilhouetteIndex(large_db.arrays)
    rng = np.random.default_rng(5)
    q = rng.random((1, GRID_H, GRID_W)) < 0.3
    valid = np.ones((1, GRID_H, GRID_W), bool)
    valid[0, 10:30, 12:22] = False  # a block of 200 cells hidden
    z = index.project(q, valid)[0]
    entries = rng.choice(np.flatnonzero(index.position >= 0), 500, replace=False)
    c = index.sorted_coords[index.position[entries]]
    recon = index.mean + c @ index.basis.T
    v = valid.reshape(-1)
    want = ((q.reshape(1, -1)[:, v] - recon[:, v]) ** 2).sum(axis=1)
    exact = index.distances(z, entries, index.hidden(valid, floor=0.0)[0], index.offset(q, valid)[0])
    assert np.allclose(exact, want, rtol=1e-4, atol=1e-2)
    h = index.hidden(valid)[0]
    b = index.basis[~v]
    rest = b.T @ b - h @ h.T
    assert 0 < h.shape[1] < index.basis.shape[1]  # a truncation, not the whole of G
    assert np.linalg.eigvalsh(rest.astype(np.float64)).min() > -1e-4 and np.diagonal(rest).max() < HIDDEN_FLOOR
    close = index.distances(z, entries, h, index.offset(q, valid)[0])
    assert (close >= want - 1e-2).all()
    assert (close - want <= HIDDEN_FLOOR * np.abs(c).sum(axis=1) ** 2 + 1e-2).all()
    assert np.mean(close - want) < 0.03 * np.median(want)
    plain = index.distances(z, entries)  # no occlusion term: far off
    assert np.mean(np.abs(plain - want)) > 0.1 * np.median(want)
    assert index.hidden(np.ones((2, GRID_H, GRID_W), bool)) == [None, None]


def test_smallest_selects_the_k_smallest(large_db):
    """The sampled bound of ``_smallest`` selects what a full partition selects: on an index's real PCA distances at
    a shortlist's and a pool's size, and where the strided sample holds the smallest values, so that its bound
    falls short and the whole array is partitioned."""
    index = SilhouetteIndex(large_db.arrays)
    coords = index.sorted_coords[:27000]
    d = np.einsum("ij,ij->i", coords, coords) - 2.0 * coords @ coords[123]
    skewed = np.ones(27000, np.float32)
    skewed[::32] = 0.0  # 844 zeros where the sample looks, every other value 1 or more
    skewed[1::32] = np.arange(1, 845) / 1000.0
    for values in (d, skewed):
        for k in (768, 4096):
            got = _smallest(values, k)
            assert len(got) == k == len(np.unique(got))
            assert np.array_equal(np.sort(values[got]), np.sort(values)[:k])
    assert np.array_equal(np.sort(_smallest(d[:500], 768)), np.arange(500))  # fewer than k: all of them
    # the pool's selection: in memory order, every value up to a bound (a prefix of the sorted values), about k of
    # them; exactly the k smallest where there are fewer than 2 k values, or where the sample misleads the bound
    tied = np.round(d / np.ptp(d) * 50).astype(np.float32)  # about 50 distinct values: many ties at any cut
    for values in (d, skewed, tied):
        for k in (768, 4096, 8192):
            got = _about(values, k)
            assert np.all(np.diff(got) > 0) and k // 2 <= len(got) <= 2 * k
            assert values[got].max() <= np.delete(values, got).min()
        assert np.array_equal(_about(values[:1000], 768), np.sort(_smallest(values[:1000], 768)))
    assert 0.85 * 8192 <= len(_about(d, 8192)) <= 1.15 * 8192
    assert np.array_equal(_about(skewed, 8192), np.sort(_smallest(skewed, 8192)))  # the sample's 844 zeros: exact


def test_popcount_of_packed_rows():
    """Eq. 1's mismatch count of packed silhouettes (20 words a row): each row's set bits, as unpacking counts
    them, on random words, all-ones and all-zero rows."""
    from addon.core.estimate.matching import _popcount_rows

    rng = np.random.default_rng(3)
    words = rng.integers(0, 2 ** 63, size=(200, 20), dtype=np.int64).astype(np.uint64) * np.uint64(2) + \
        rng.integers(0, 2, size=(200, 20)).astype(np.uint64)
    words[0] = np.uint64(2 ** 64 - 1)
    words[1] = 0
    expected = np.unpackbits(words.view(np.uint8), axis=1).sum(axis=1)
    assert expected[0] == 1280 and expected[1] == 0
    assert np.array_equal(_popcount_rows(words.copy()), expected)


def test_shortlists_are_the_nearest_members_of_the_probed_clusters(large_db, occluded_queries):
    """The vectorised scan against a plain one: per frame the probe clusters nearest (with the occlusion term), all
    their members' distances, about the best ``pool`` by the plain distance re-scored with the term where occluded,
    and the best ``shortlist`` of those, nearest first. Compared as distances, so that ties may go either way. With
    the database's silhouettes (``exact``), an occluded frame's shortlist is instead the best by eq. 1's count of
    mismatching valid cells among about the best ``rescore`` of that pool, and its distances are that count less
    the offset."""
    index = SilhouetteIndex(large_db.arrays, shortlist=64, pool=512, rescore=192)
    q = next(q for q in occluded_queries if (~q.valid[q.present]).any())
    z, hidden = index.project(q.grids, q.valid), index.hidden(q.valid)
    lists = index.shortlists(z, q.present, hidden)
    bits64 = np.ascontiguousarray(np.asarray(large_db.bits)).view(np.uint64)
    offset = index.offset(q.grids, q.valid)
    exact_lists, exact_distances = index.search(z, q.present, hidden, (bits64, pack(q.grids).view(np.uint64),
                                                                       pack(q.valid).view(np.uint64), offset))
    coords = index.sorted_coords
    checked = 0
    for t in range(len(z)):
        if not q.present[t]:
            assert len(lists[t]) == 0 == len(exact_lists[t])
            continue
        h = hidden[t] if hidden[t] is not None else np.zeros((z.shape[1], 0), np.float32)
        d_c = ((index.centroids - z[t]) ** 2).sum(axis=1) - ((index.centroids @ h) ** 2).sum(axis=1)
        probed = np.sort(np.argsort(d_c, kind="stable")[:index.probe])  # side by side in cluster order
        pos = np.concatenate([np.arange(index.offsets[c], index.offsets[c + 1]) for c in probed])
        plain = index._sq[pos] + coords[pos] @ (-2.0 * z[t])
        if hidden[t] is not None:
            pos = pos[_about(plain, index.pool)]
        d = ((coords[pos] - z[t]) ** 2).sum(axis=1) - ((coords[pos] @ h) ** 2).sum(axis=1)
        want = np.sort(d)[:index.shortlist]
        got_pos = index.position[lists[t]]
        got = ((coords[got_pos] - z[t]) ** 2).sum(axis=1) - ((coords[got_pos] @ h) ** 2).sum(axis=1)
        assert len(got) == len(want) and np.all(np.diff(got) >= -1e-3)  # nearest first
        assert np.allclose(got, want, rtol=1e-4, atol=1e-2)
        if hidden[t] is None:
            assert np.array_equal(exact_lists[t], lists[t])
            continue
        rescored = np.sort(index.order[pos[_about(d, index.rescore)]])
        v = q.valid[t].reshape(-1)
        mismatches = (unpack(np.asarray(large_db.bits)[rescored]).reshape(len(rescored), -1)[:, v]
                      != q.grids[t].reshape(-1)[v]).sum(axis=1)
        assert np.isin(exact_lists[t], rescored).all() and len(exact_lists[t]) == index.shortlist
        got = exact_distances[t] + offset[t]
        assert np.array_equal(got, np.sort(mismatches)[:index.shortlist])  # the best counts, nearest first
        assert np.array_equal(got, mismatches[np.searchsorted(rescored, exact_lists[t])])  # and the entries' own
        checked += 1
    assert checked >= 5
