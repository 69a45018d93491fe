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
from addon.core.database.index import INDEX_ARRAYS, INDEX_MIN_ENTRIES, build_index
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
    # the stored coordinates are the silhouettes projected (float16), in cluster order
    order, offsets = arrays["index_order"], arrays["index_offsets"]
    x = grids.reshape(len(grids), GRID_CELLS)[order].astype(np.float32) - arrays["index_mean"]
    assert np.abs(arrays["index_coords"].astype(np.float32) - x @ basis).max() < 0.05
    assert arrays["index_position"][7] == -1 and 7 not in order and len(order) == len(label) - 1
    clusters = [set(label[order[a:b]]) for a, b in zip(offsets[:-1], offsets[1:])]
    assert sorted(len(c) for c in clusters) == [1, 1, 1] and set.union(*clusters) == {0, 1, 2}
    assert np.array_equal(arrays["index_position"][order], np.arange(len(order)))
