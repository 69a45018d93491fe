"""The faster paths of the estimate give the very numbers of the plain ones (issue 23, item 4).

Masks decoded where they are not zero, views made from the initial stage's crops, frames lifted in batches, the
optimisation's energy of all frames at once: each against the straightforward computation, bit for bit.
"""
import struct
import zlib

import cv2
import numpy as np
import pytest

from addon.core.capture.format import (PNG_SIGNATURE, UNKNOWN_LABEL, Capture, _grey_png_band, encode_label_png,
                                       read_label_png, read_label_rows)


def _paeth(a, b, c):
    p = a.astype(np.int32) + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _png(image: np.ndarray, filters) -> bytes:
    """A greyscale PNG of ``image`` (H, W) uint8 or uint16 with the given filter type per row."""
    depth = 16 if image.dtype == np.uint16 else 8
    data = image.astype(">u2").view(np.uint8).reshape(len(image), -1) if depth == 16 else image
    bpp = depth // 8
    raw = []
    prev = np.zeros(data.shape[1], np.uint8)
    for row, kind in zip(data, filters):
        left = np.r_[np.zeros(bpp, np.uint8), row[:-bpp]]
        upleft = np.r_[np.zeros(bpp, np.uint8), prev[:-bpp]]
        predictor = [np.zeros_like(row), left, prev, ((left.astype(np.int32) + prev) // 2).astype(np.uint8),
                     _paeth(left, prev, upleft).astype(np.uint8)][kind]
        raw.append(bytes([kind]) + (row - predictor).astype(np.uint8).tobytes())
        prev = row

    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    header = struct.pack(">IIBBBBB", image.shape[1], image.shape[0], depth, 0, 0, 0, 0)
    return PNG_SIGNATURE + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"".join(raw))) + chunk(b"IEND", b"")


def _labels(rng, shape, dtype, players=3):
    image = np.zeros(shape, dtype)
    for pid in range(1, players + 1):
        y, x = rng.integers(0, shape[0] - 20), rng.integers(0, shape[1] - 10)
        image[y:y + rng.integers(5, 20), x:x + rng.integers(3, 10)] = pid if dtype == np.uint8 else 300 + pid
    image[rng.integers(0, shape[0], 5), rng.integers(0, shape[1], 5)] = 255 if dtype == np.uint8 else UNKNOWN_LABEL
    return image


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("filters", ["none", "sub", "up", "average", "paeth", "mixed"])
def test_the_banded_decoder_reads_what_opencv_reads(tmp_path, dtype, filters):
    rng = np.random.default_rng(len(filters) + (dtype == np.uint16))
    for n, image in enumerate([_labels(rng, (60, 48), dtype), np.zeros((60, 48), dtype), np.full((60, 48), 7, dtype)]):
        kinds = rng.integers(0, 5, len(image)) if filters == "mixed" else \
            np.full(len(image), ["none", "sub", "up", "average", "paeth"].index(filters))
        data = _png(image, kinds)
        reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(reference, image)
        rows, first, shape = _grey_png_band(data)
        decoded = np.zeros(shape, image.dtype)
        decoded[first:first + len(rows)] = rows
        assert decoded.dtype == reference.dtype and np.array_equal(decoded, reference), (filters, n)
        path = tmp_path / f"{n}.png"
        path.write_bytes(data)
        expected = reference.astype(np.uint16)
        if dtype == np.uint8:
            expected[reference == 255] = UNKNOWN_LABEL
        labels = read_label_png(path)
        assert labels.dtype == np.uint16 and np.array_equal(labels, expected)
        rows, first, shape = read_label_rows(path)
        assert shape == labels.shape and np.array_equal(rows, labels[first:first + len(rows)])
        assert not labels[:first].any() and not labels[first + len(rows):].any()


def test_the_banded_decoder_leaves_what_it_does_not_read_to_opencv():
    image = _labels(np.random.default_rng(0), (30, 20), np.uint8)
    good = _png(image, np.ones(len(image), int))
    assert _grey_png_band(good) is not None
    broken = bytearray(good)
    broken[40] ^= 0xFF  # inside IDAT: its checksum no longer matches
    assert _grey_png_band(bytes(broken)) is None
    ok, colour = cv2.imencode(".png", np.dstack([image] * 3))
    assert _grey_png_band(colour.tobytes()) is None
    assert _grey_png_band(encode_label_png(image.astype(np.uint16))) is not None  # what prepare writes


def test_a_mask_that_inflates_far_beyond_its_size_is_not_inflated_in_memory(tmp_path):
    """A 64x48 header over an IDAT of 400 MB of zeros (about 400 KB on disk): the banded decoder inflates no more
    than the image holds (before, the whole stream: 400 MB here, gigabytes for a bigger bomb)."""
    import tracemalloc

    from addon.core.capture.format import _png_chunk

    deflate = zlib.compressobj(9)
    block = bytes(1 << 22)
    idat = b"".join(deflate.compress(block) for _ in range(100)) + deflate.flush()
    png = PNG_SIGNATURE + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", 64, 48, 8, 0, 0, 0, 0)) \
        + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")
    tracemalloc.start()
    try:
        assert _grey_png_band(png) is None  # more data than the image: left to OpenCV, which stops at its size
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * len(png), peak
    path = tmp_path / "bomb.png"
    path.write_bytes(png)
    assert not read_label_png(path, (48, 64)).any()


@pytest.fixture(scope="module")
def sample_observed(sample_path):
    from addon.core.estimate.initial import observe

    capture = Capture.open(sample_path)
    return capture, observe(capture, [1])


def test_views_from_the_initial_stages_crops_are_the_views_from_the_masks(sample_observed):
    from addon.core.estimate.optimise import prepare_views

    capture, observations = sample_observed
    frames = np.array(list(capture.frames))[::4]
    seen = np.stack([observations[1, c.name].query.present[::4] for c in capture.cameras], axis=1)
    plain = prepare_views(capture, 1, frames, seen)
    kept = prepare_views(capture, 1, frames, seen, observations=observations)
    assert sum(v is not None for row in plain for v in row) > 10
    for row_a, row_b in zip(plain, kept):
        for a, b in zip(row_a, row_b):
            assert (a is None) == (b is None)
            if a is not None:
                assert np.array_equal(a.dt, b.dt) and tuple(a.origin) == tuple(b.origin) and a.size == b.size
                assert np.array_equal(a.cells, b.cells) and np.array_equal(a.base_dirs, b.base_dirs)
                assert np.array_equal(a.shift_dirs, b.shift_dirs) and a.scale == b.scale


def test_frames_lifted_in_batches_are_lifted_as_one_by_one(sample_observed, monkeypatch):
    from addon.core.estimate import initial

    capture, observations = sample_observed
    rng = np.random.default_rng(3)
    cams = capture.cameras
    frames = []
    for t in range(12):
        seen = (0, 1, 2) if t % 3 else (0, 2)
        options = [[(k, float(rng.random()), lab, rng.normal(960, 40, (15, 2))) for k in range(2)
                    for lab in initial.LABELLING_SETS["all"]] for _c in seen]
        frames.append((t, seen, [cams[c] for c in seen], options, rng.uniform(80, 120, len(seen))))
    settings = initial.InitialSettings()
    monkeypatch.setattr(initial, "LIFT_BATCH", 3000)  # several batches
    batched = dict(initial._lift_frames(frames, settings))
    for t, _seen, cameras, options, heights in frames:
        one = initial.lift_frame(cameras, options, heights, settings)
        for a, b in zip(one, batched[t]):
            assert np.array_equal(a, b)


def test_the_energy_of_all_frames_at_once_is_the_sum_frame_by_frame(sample_observed):
    from addon.core.estimate.optimise import OptimiseSettings, Problem, prepare_views
    from addon.core.skeleton import FIT_SKELETON
    from addon.core.results.joints import read_joints

    capture, observations = sample_observed
    gt = read_joints(capture.root / "gt.json").players["1"]
    frames = gt.frames[::3]
    seen = np.stack([observations[1, c.name].query.present[frames - capture.frame_start] for c in capture.cameras], axis=1)
    views = prepare_views(capture, 1, frames, seen, observations=observations)
    rng = np.random.default_rng(5)
    for filling in ("bones", "joints+midpoints"):
        pose = FIT_SKELETON.inverse(gt.positions[np.searchsorted(gt.frames, frames)])
        problem = Problem(views, np.zeros((1, 28)), pose.lengths[0], OptimiseSettings(filling_points=filling))
        x = problem.pack(pose) + rng.normal(0, 0.02, (len(frames), 34))
        shifts = rng.normal(0, 2.0, (len(capture.cameras), 2))
        e_s, e_f = problem.frame_terms(x, pose.lengths[0], shifts)
        for t in range(len(frames)):
            d = problem.distances(t, x[t:t + 1], pose.lengths[0], shifts)
            assert e_s[t] == float(d["s"][0] @ d["s_w"]) and e_f[t] == float(d["f"][0] @ d["f_w"])
