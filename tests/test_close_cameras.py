"""Close cameras: the database's 2D joints, drawn from 50 m, corrected for the perspective of a camera 2-3 m away.

From 3 m and 2 m high the body's parts near the camera look larger: the pelvis sits lower in the silhouette's box
than from far away, so uncorrected the hips land high in every camera at once and triangulation cannot average it
out (measured on the lab-like capture of bench.bench_lab: the initial world error 78 mm, 60 mm corrected).
"""
import numpy as np
import pytest

from addon.core.estimate import initial
from addon.core.capture.format import Capture
from addon.core.estimate.initial import InitialSettings, estimate_initial, perspective_offsets
from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
from addon.core.results.metrics import score
from addon.core.skeleton import FIT_JOINTS


def test_the_correction_is_nothing_from_afar_and_moves_the_pelvis_down_up_close(walks_db):
    entries = np.arange(0, walks_db.n_entries, 7)
    assert not perspective_offsets(walks_db, entries, np.full(len(entries), 45.0)).any()  # a broadcast camera
    near = perspective_offsets(walks_db, entries, np.full(len(entries), 3.0))
    pelvis_dy = near[:, FIT_JOINTS.index("pelvis"), 1]
    assert 0.8 < np.median(pelvis_dy) < 2.5, np.median(pelvis_dy)  # cells down in the 40-cell-high grid
    assert (perspective_offsets(walks_db, np.array([-1]), np.array([3.0])) == 0).all()


@pytest.fixture(scope="module")
def lab_capture(tmp_path_factory):
    from addon.synthesis import generate_capture, lab_spec

    # the lab's cameras, the walk of 02_01 (held out of walks_db), no background person
    spec = lab_spec(clip="data/mocap/cmu_mb/02_01.bvh", second_clip=None, start_time=0.5, n_frames=24, fps=60.0,
                    footage=None, seed=2)
    return generate_capture(spec, tmp_path_factory.mktemp("close") / "lab")


def test_close_cameras_triangulate_where_the_body_is(lab_capture, walks_db, monkeypatch):
    capture = Capture.open(lab_capture)
    gt = read_joints(lab_capture / "gt.json")

    def world_error():
        res = estimate_initial(capture, walks_db, 1, InitialSettings())
        return score(gt, JointsFile({"1": PlayerTrack(res.frames, res.positions)}))

    corrected = world_error()
    monkeypatch.setattr(initial, "PERSPECTIVE_RATIO", 0.0)  # the correction off: the joints as drawn from 50 m
    plain = world_error()
    assert corrected["coverage"] == 1.0
    # measured: 55 mm corrected against 81 mm as drawn; pelvis-relative 42 against 45
    assert corrected["mpjpe_mm"] < plain["mpjpe_mm"] - 10.0, (corrected["mpjpe_mm"], plain["mpjpe_mm"])
    assert corrected["rr_mpjpe_mm"] < plain["rr_mpjpe_mm"] + 3.0, (corrected, plain)
