"""run_chunked's plan without running a task (addon/core/estimate/chunked.py): each task's priority is its upward
rank (its estimated seconds and the longest chain of them after it), a client whose submit takes no priority gets
the same tasks, and each initial window's masks are fingerprinted once for all its players, its parts' keys those
of a fingerprint per player (a rerun finds the parts an earlier run wrote). No Dask, no database, no task runs."""
import json
from dataclasses import asdict
from pathlib import Path

import pytest

from addon.core.estimate import chunked
from conftest import planning_capture


def test_upward_ranks_on_a_hand_built_graph():
    # A (2 s) -> B (3 s) -> D (4 s); A -> C (1 s) -> D; E (5 s) alone; F (1 s) after E and C
    #   D: 4; B: 3 + 4 = 7; C: 1 + max(D 4, F 1) = 5; A: 2 + max(B 7, C 5) = 9; E: 5 + F 1 = 6; F: 1
    seconds = [2.0, 3.0, 1.0, 4.0, 5.0, 1.0]
    deps = [[], [0], [0], [1, 2], [], [4, 2]]
    assert chunked.upward_ranks(seconds, deps) == [9.0, 7.0, 5.0, 4.0, 6.0, 1.0]
    # the longest chain after a task, not the sum of its followers: A's followers B, C, D sum to 8, its rank is 9
    assert chunked.upward_ranks([1.0, 1.0, 1.0, 1.0], [[], [0], [0], [0]]) == [2.0, 1.0, 1.0, 1.0]
    with pytest.raises(ValueError):
        chunked.upward_ranks([1.0, 1.0], [[1], []])  # a dependency on a later task


class _Stop(Exception):
    pass


class _Client:
    """Records what run_chunked submits (function name, key, dependencies' keys, priority) and stops it where it
    would wait. ``takes_priority`` False: a submit without a ``priority`` parameter (any given fails the test)."""

    def __init__(self, takes_priority: bool):
        self.tasks = []
        if takes_priority:
            self.submit = self._with_priority

    def submit(self, function, *args, key=None, pure=None):
        return self._record(function, args, key, None)

    def _with_priority(self, function, *args, key=None, pure=None, priority=0):
        return self._record(function, args, key, priority)

    def _record(self, function, args, key, priority):
        deps = []
        if isinstance(function, chunked._Then):
            function, deps, args = function.function, args[0], args[1:]
        self.tasks.append({"function": function.__name__, "key": key, "deps": [d for d in deps],
                           "priority": priority, "args": args})
        return key


def _plan(monkeypatch, capture, db, client, **kwargs):
    def stop(_client, _futures, _progress):
        raise _Stop

    monkeypatch.setattr(chunked, "_wait", stop)
    with pytest.raises(_Stop):
        chunked.run_chunked(capture, capture.parent / "out" / "result.json", db, client, **kwargs)
    return client.tasks


PLAN = dict(chunk_frames=500, overlap=10, lengths_frames=1000, initial_frames=100, sequence_frames=1000,
            sequence_overlap=50)


def test_priorities_are_the_upward_ranks_of_the_estimates(monkeypatch, tmp_path):
    capture, db = planning_capture(tmp_path, 3000, 2)
    tasks = _plan(monkeypatch, capture, db, _Client(True), **PLAN)
    kinds = [t["function"] for t in tasks]
    assert kinds == ["initial_task"] * 30 + ["sequence_task"] * 6 + ["optimise_task"] * (4 + 12)
    index = {t["key"]: i for i, t in enumerate(tasks)}
    deps = [[index[d] for d in t["deps"]] for t in tasks]

    # each task's estimate, from ESTIMATED_S_PER_FRAME and the frames it reads (eq. 1's halo: the settings' window)
    from addon.core.estimate.settings import EstimateSettings

    rate, halo = chunked.ESTIMATED_S_PER_FRAME, EstimateSettings().window
    lengths = {(t["args"][2].player, t["args"][2].start) for t in tasks[36:40]}

    def read(lo, hi):
        return min(3000, hi) - max(1, lo) + 1

    seconds = []
    for t in tasks:
        if t["function"] == "initial_task":
            w = t["args"][2][0]
            seconds.append(rate["initial"] * read(w.start - halo, w.end + halo) * 2)
        elif t["function"] == "sequence_task":
            lo, hi = t["args"][6]
            seconds.append(rate["sequence"] * read(lo - 50, hi + 50))
        elif t["args"][9] == "lengths":
            seconds.append(rate["lengths"] * 500)
        else:
            w = t["args"][2]
            warm = (w.player, w.start) in lengths
            seconds.append(rate["optimise_warm" if warm else "optimise"] * read(w.start - 10, w.end + 10))
    ranks = chunked.upward_ranks(seconds, deps)
    assert [t["priority"] for t in tasks] == [int(round(1000 * r)) for r in ranks]

    # by hand: an optimise window's rank is its own seconds (nothing waits for it); a lengths window's its own and
    # the longest optimise window of its player; the initial windows its blocks read come first of all
    opt_cold = rate["optimise"] * 520
    assert tasks[36]["priority"] == int(round(1000 * (rate["lengths"] * 500 + opt_cold)))
    lengths_blocks = {d for t in tasks[36:40] for d in deps[index[t["key"]]]}  # the blocks 1-1000 and 2001-3000
    assert sorted(lengths_blocks) == [30, 32, 33, 35]
    feeding = {d for b in lengths_blocks for d in deps[b]}  # initial windows 1-1100 and 1951-3000
    assert feeding == set(range(0, 11)) | set(range(19, 30))
    top = max(t["priority"] for t in tasks)
    assert {i for i, t in enumerate(tasks) if t["priority"] == top} <= feeding
    others = [tasks[i]["priority"] for i in range(30) if i not in feeding]
    assert max(others) < min(tasks[i]["priority"] for i in feeding)


def test_a_client_without_priority_gets_the_same_tasks(monkeypatch, tmp_path):
    capture, db = planning_capture(tmp_path, 3000, 2)
    with_priority = _plan(monkeypatch, capture, db, _Client(True), **PLAN)
    without = _plan(monkeypatch, capture, db, _Client(False), **PLAN)
    assert all(t["priority"] is None for t in without)
    assert [(t["function"], t["key"], t["deps"]) for t in without] == \
        [(t["function"], t["key"], t["deps"]) for t in with_priority]
    assert not chunked._takes_priority(object())  # no submit at all: no priority either (it fails later, as before)


def test_masks_fingerprinted_once_per_window_for_every_player(monkeypatch, sample_copy):
    """The initial parts' keys are those of a fingerprint per player and window (what run_chunked made before it
    fingerprinted each window once): a rerun reuses the parts an earlier run wrote."""
    from addon.core.capture.format import Capture
    from addon.core.estimate.settings import EstimateSettings

    data = json.loads((sample_copy / "capture.json").read_text())
    data["players"] = [{"id": k, "name": f"player_{k}"} for k in (1, 2, 3)]
    (sample_copy / "capture.json").write_text(json.dumps(data))
    db = sample_copy.parent / "db"
    db.mkdir()
    (db / "header.json").write_text(json.dumps({"arrays": {"x": 1}}))
    calls = []
    real = chunked.capture_fingerprint

    def counted(capture, frames):
        calls.append((frames.start, frames.stop))
        return real(capture, frames)

    monkeypatch.setattr(chunked, "capture_fingerprint", counted)
    tasks = _plan(monkeypatch, sample_copy, db, _Client(True), chunk_frames=20, overlap=5, lengths_frames=20,
                  initial_frames=20, sequence_frames=20, sequence_overlap=5)
    assert sorted(calls) == sorted(set(calls)) and len(calls) == 3  # 3 windows of 20 frames, not 3 x 3 players
    # the keys as a fingerprint per player makes them (chunked.run_chunked before this change)
    settings = EstimateSettings().validate()
    capture = Capture.open(sample_copy, check=False)
    expected = []
    for w in chunked.plan_windows(capture, [1, 2, 3], 20):
        frames = range(max(1, w.start - settings.window), min(60, w.end + settings.window) + 1)
        key = chunked._key("initial", asdict(w), asdict(settings.initial_settings()), chunked.database_fingerprint(db),
                           real(capture, frames), chunked.PART_FORMAT, "views", "prior", chunked.TEXT_FORMAT)
        expected.append(f"initial-p{w.player}-f{w.start}-{key}.npz")
    planned = [Path(p).name for t in tasks if t["function"] == "initial_task" for p in t["args"][4]]
    assert sorted(planned) == sorted(expected) and len(planned) == 9
    # and the fingerprint does see the masks: one touched changes its window's parts' keys, not the others'
    mask = capture.mask_path(capture.cameras[0].name, 30)
    mask.write_bytes(mask.read_bytes() + b"\0")
    again = _plan(monkeypatch, sample_copy, db, _Client(True), chunk_frames=20, overlap=5, lengths_frames=20,
                  initial_frames=20, sequence_frames=20, sequence_overlap=5)
    changed = [a["key"] != b["key"] for a, b in zip(tasks, again) if a["function"] == "initial_task"]
    assert changed == [False, True, False]
