"""The ``person`` segmenter (MediaPipe Pose per person) and prepare's tracking on a lab-like capture: portrait
cameras 2-3.4 m away with distortion, a platform above the floor, clutter, a second person in the background of
one view. Real MediaPipe, no mocks: these run where it is installed (`make person-segmenter`) and are skipped
elsewhere (the message without it is tested in test_prepare.py)."""
import numpy as np
import pytest

pytest.importorskip("mediapipe", reason="the person segmenter's MediaPipe is not installed: make person-segmenter")

from addon import cli  # noqa: E402
from addon.core.capture.format import UNKNOWN_LABEL, Capture  # noqa: E402
from addon.core.capture.prepare import mask_agreement  # noqa: E402


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    from addon.synthesis import generate_capture, lab_spec

    return generate_capture(lab_spec(n_frames=6), tmp_path_factory.mktemp("lab") / "lab")


def test_person_segmenter_finds_the_person_and_nothing_else(lab, tmp_path, capsys):
    truth = Capture.open(lab)
    out = tmp_path / "prepared"
    code = cli.main(["prepare", *[f"--video={c}={lab / 'footage' / (c + '.mp4')}" for c in truth.camera_names],
                     "--calibration", str(lab / "capture.json"), "--segmenter", "person", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "W0000" not in err and "GetPrototype" not in err  # MediaPipe's start-up chatter stays out
    ours = Capture.open(out)
    scores = mask_agreement(truth, ours)
    # one player: the background person one camera sees never triangulates, so it is no player
    assert scores["players_found"] == 1 and scores["match"]["1"] == 1 and scores["swaps"] == 0, scores
    # measured 0.975 on 20 frames (the selfie model scored 0.84 on the same pixels with its box and mats)
    assert scores["iou_per_player"]["1"] > 0.93, scores
    unknown = total = 0
    for cam in truth.camera_names:
        for f in truth.frames:
            t, p = truth.read_mask(cam, f), ours.read_mask(cam, f)
            person = t == 1
            total += person.any()
            unknown += (p[person] == UNKNOWN_LABEL).mean() > 0.5 if person.any() else 0
            # nothing off the people: furniture, boxes, mats and the contact shadow stay background
            assert np.count_nonzero((p > 0) & (t == 0)) < 0.05 * max(1, np.count_nonzero(person)), (cam, f)
    assert unknown <= 0.05 * total

