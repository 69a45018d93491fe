"""bench.bench_chunked's simulated projection: the list scheduler on hand-built graphs whose schedule is worked out
by hand, and the task graph recorded from run_chunked itself (no Dask, no database, no task run)."""
import math

import pytest

from conftest import planning_capture
from bench import bench_chunked as bc


def test_chain_runs_one_after_the_other_whatever_the_cores():
    sim = bc.simulate([2.0, 3.0, 1.0], [[], [0], [1]], cores=4)
    assert sim["start"] == [0.0, 2.0, 5.0]
    assert sim["finish"] == [2.0, 5.0, 6.0]
    assert sim["tasks_s"] == sim["total_s"] == 6.0
    assert sim["critical_path_s"] == 6.0


def test_more_tasks_than_cores():
    # 5 independent tasks of 1 s on 2 cores: 0-1 two, 1-2 two, 2-3 the last
    sim = bc.simulate([1.0] * 5, [[]] * 5, cores=2)
    assert sim["start"] == [0.0, 0.0, 1.0, 1.0, 2.0]
    assert sim["tasks_s"] == 3.0
    assert sim["cores_busy"] == pytest.approx(5.0 / 6.0)


def test_no_barrier_between_stages():
    # 3 cores; stage A: 4 tasks of 1 s; stage B: 2 tasks of 1 s that need only A0 and A1. Waves would take
    # ceil(4/3) + 1 = 3 s; the list schedule runs B beside A3 from t = 1: 2 s.
    seconds = [1.0] * 6
    deps = [[], [], [], [], [0, 1], [0, 1]]
    sim = bc.simulate(seconds, deps, cores=3)
    assert sim["start"] == [0.0, 0.0, 0.0, 1.0, 1.0, 1.0]
    assert sim["tasks_s"] == 2.0
    # and a dependency is waited for: B on A3 too cannot start before 2
    sim = bc.simulate(seconds, [[], [], [], [], [3], [3]], cores=3)
    assert sim["start"][4:] == [2.0, 2.0]
    assert sim["tasks_s"] == 3.0


def test_earlier_submissions_go_first():
    # 1 core: T0, T1, then T2 (needs T0). Submission order runs T1 before T2 although T2 was made ready by T0.
    sim = bc.simulate([1.0, 1.0, 1.0], [[], [], [0]], cores=1)
    assert sim["start"] == [0.0, 1.0, 2.0]
    # 2 cores: T0 4 s, T1 1 s, T2 3 s, T3 2 s after T1. At t = 1 T2 (submitted before T3) takes the free core:
    # T3 waits for it (t = 4) and ends at 6; T3 first would end at 4 - the makespan tells the orders apart.
    sim = bc.simulate([4.0, 1.0, 3.0, 2.0], [[], [], [], [1]], cores=2)
    assert sim["start"] == [0.0, 0.0, 1.0, 4.0]
    assert sim["tasks_s"] == 6.0


def test_ready_order():
    # 1 core: T0 2 s (0-2), T1 1 s (2-3); T2 needs T1 (ready at 3), T3 needs T0 (ready at 2). At 3 submission order
    # runs T2 first, ready order T3 (ready since 2).
    seconds, deps = [2.0, 1.0, 1.0, 1.0], [[], [], [1], [0]]
    assert bc.simulate(seconds, deps, cores=1)["start"] == [0.0, 2.0, 3.0, 4.0]
    assert bc.simulate(seconds, deps, cores=1, order="ready")["start"] == [0.0, 2.0, 4.0, 3.0]
    # T2 without dependencies (ready at 0) goes before both, then T4 (ready at 2) before T3 (ready at 3)
    sim = bc.simulate([2.0, 1.0, 1.0, 1.0, 1.0], [[], [], [], [1], [0]], cores=1, order="ready")
    assert sim["start"] == [0.0, 2.0, 3.0, 5.0, 4.0]
    with pytest.raises(ValueError):
        bc.simulate([1.0], [[]], cores=1, order="random")


def test_highest_priority_first():
    # 1 core, all ready at 0: the highest priority first, ties by submission
    sim = bc.simulate([1.0] * 4, [[]] * 4, cores=1, priorities=[0, 2, 0, 5])
    assert sim["start"] == [2.0, 1.0, 3.0, 0.0]
    # a priority orders the ready tasks only: T3 (priority 9) waits for T0 (1 s, 0-1), then goes before T2
    # (priority 3, ready since 0); T1 (priority 0) last
    sim = bc.simulate([1.0] * 4, [[], [], [], [0]], cores=1, priorities=[5, 0, 3, 9])
    assert sim["start"] == [0.0, 3.0, 2.0, 1.0]
    # the makespan a priority saves: 2 cores, T0 4 s, T1 1 s, T2 3 s, T3 4 s after T1. Submission order runs T2 at
    # t = 1 (to 4) and T3 at 4 (to 8); T3 first (higher priority, as its upward rank 5 s against T2's 3 s) runs
    # 1-5 and T2 4-7
    seconds, deps = [4.0, 1.0, 3.0, 4.0], [[], [], [], [1]]
    assert bc.simulate(seconds, deps, cores=2)["tasks_s"] == 8.0
    sim = bc.simulate(seconds, deps, cores=2, priorities=[8, 5, 3, 4])
    assert sim["start"] == [0.0, 0.0, 4.0, 1.0] and sim["tasks_s"] == 7.0
    # ready order breaks ties among equal priorities only
    sim = bc.simulate([2.0, 1.0, 1.0, 1.0], [[], [], [1], [0]], cores=1, order="ready", priorities=[0, 0, 1, 0])
    assert sim["start"] == [0.0, 2.0, 3.0, 4.0]
    with pytest.raises(ValueError):
        bc.simulate([1.0], [[]], cores=1, priorities=[1, 2])


def test_round_trip_is_serialised_and_setup_paid_once_per_worker():
    # 3 tasks of 1 s on 3 cores, 0.1 s a hand-out: they start at 0.1, 0.2, 0.3
    sim = bc.simulate([1.0] * 3, [[]] * 3, cores=3, overhead=0.1)
    assert sim["start"] == pytest.approx([0.1, 0.2, 0.3])
    assert sim["tasks_s"] == pytest.approx(1.3)
    # 2 tasks on 1 core, 0.5 s set-up: paid by the first task only; then the merge
    sim = bc.simulate([1.0, 1.0], [[], []], cores=1, setup=0.5, merge=2.0)
    assert sim["finish"] == pytest.approx([1.5, 2.5])
    assert sim["tasks_s"] == pytest.approx(2.5)
    assert sim["total_s"] == pytest.approx(4.5)
    assert sim["busy_core_s"] == pytest.approx(2.5)


def test_bad_graphs():
    with pytest.raises(ValueError):
        bc.simulate([1.0, 1.0], [[1], []], cores=1)  # a dependency on a later submission
    with pytest.raises(ValueError):
        bc.simulate([1.0], [[]], cores=0)


def test_graph_recorded_from_run_chunked(tmp_path):
    # 2 players x 3000 frames: initial windows of 100 (30 tasks, both players each), sequence blocks of 1000
    # reaching 50 frames, optimisation windows of 500 (6 per player), lengths on 1000 frames (2 windows per player)
    capture, db = planning_capture(tmp_path, 3000, 2)
    timing = {}
    recorded = bc.record_graph("addon.core.estimate.chunked", capture, db, fingerprints=False, timing=timing,
                               chunk_frames=500, overlap=10, lengths_frames=1000, initial_frames=100,
                               sequence_frames=1000, sequence_overlap=50)
    assert timing["first_task_s"] <= timing["all_tasks_s"]
    graph = bc.graph_of(recorded, 1, 3000, halo=2)
    kinds = [t["kind"] for t in graph]
    assert kinds == ["initial"] * 30 + ["sequence"] * 6 + ["lengths"] * 4 + ["optimise"] * 12
    assert all(t["players"] == 2 for t in graph[:30])
    assert graph[0]["read"] == (1, 102) and graph[1]["read"] == (99, 202)
    # the second block of player 1 (1001-2000) reads 951-2050: initial windows 901-1000 to 2001-2100
    block = graph[31]
    assert (block["start"], block["end"], block["read"]) == (1001, 2000, (951, 2050))
    assert block["deps"] == list(range(9, 21))
    # a lengths window reads its block(s) without reach; an optimise window waits for its player's lengths
    lengths = [t for t in graph if t["kind"] == "lengths"]
    assert [(t["start"], t["end"]) for t in lengths[:2]] == [(501, 1000), (2001, 2500)]
    player = [t["call"]["window"].player if "window" in t["call"] else None for t in recorded]
    for i, t in enumerate(graph):
        if t["kind"] == "optimise":
            mine = [j for j, u in enumerate(graph) if u["kind"] == "lengths" and player[j] == player[i]]
            assert len(mine) == 2 and set(mine) <= set(t["deps"])
    warm = [(t["start"], t["warm"]) for t in graph if t["kind"] == "optimise"][:6]
    assert warm == [(1, False), (501, True), (1001, False), (1501, False), (2001, True), (2501, False)]
    # the window 1001-1500 with its overlap reads 991-1510: blocks 1-1000 and 1001-2000 of player 1
    assert [d for d in graph[kinds.index("optimise") + 2]["deps"] if graph[d]["kind"] == "sequence"] == [30, 31]
    # run_chunked's priorities (its upward ranks) fall along every dependency, and the initial windows that the
    # lengths windows' blocks read (1-1100 and 1951-3000) go before the others
    assert all(graph[d]["priority"] > t["priority"] for t in graph for d in t["deps"])
    feeding = set(range(0, 11)) | set(range(19, 30))
    assert min(graph[i]["priority"] for i in feeding) > max(graph[i]["priority"] for i in range(30) if i not in feeding)
    # the simulated run is no shorter than its critical path nor its core seconds over the cores
    rates = {"initial": 0.01, "sequence": 0.002, "lengths": 0.05, "optimise": 0.05, "optimise_warm": 0.03}
    seconds = [bc.task_seconds(t, rates) for t in graph]
    sim = bc.simulate(seconds, [t["deps"] for t in graph], cores=4)
    assert sim["tasks_s"] >= max(sim["critical_path_s"], sum(seconds) / 4) - 1e-9
    assert seconds[0] == pytest.approx(0.01 * 2 * 102)


def test_match_graph_has_the_wave_models_tasks(tmp_path):
    """The match's graph at run_chunked's defaults has the tasks the wave model counts."""
    plan = {"chunk_frames": 1000, "overlap": 10, "lengths_frames": 5000, "initial_frames": 100,
            "sequence_frames": 5000, "sequence_overlap": 200, "halo": 2}
    rates = {"initial": 0.0186, "sequence": 0.0027, "lengths": 0.088, "optimise": 0.0866, "optimise_warm": 0.0505,
             "merge": 4e-5, "setup_s": 0.18, "overhead_s_per_task": 0.0023, "efficiency": 0.73,
             "sequence_block_s": 23.8}
    sim = bc.simulated_projection(rates, plan, "addon.core.estimate.chunked", cores_list=(512,), planning=False)
    wave = bc.project(rates, plan, 512)
    assert sim["tasks"] == wave["tasks"] == 1350 + 22 * 27 + 22 * 5 + 22 * 135
    assert sim["kinds"]["optimise_warm"]["tasks"] == 22 * 5
    row = sim["cores"][512]
    assert row["lower_bound_s"] <= row["total_s"]
    # no barriers: never longer than the wave model's stages one after the other (its serial hand-outs included)
    assert row["total_s"] <= wave["total_s"] + 1e-6
    # the priorities start the optimisation once the lengths windows' initial windows, blocks and windows are done
    # (42 + 24 + 88 s), not after every initial window (submission order: the third wave of 512 first)
    assert row["total_s"] < row["total_without_priorities_s"]
    assert row["stages"]["optimise"]["first_start_s"] < 160 < row["first_optimise_without_priorities_s"]
    assert math.isclose(row["merge_s"], wave["merge_s"], rel_tol=1e-3)
