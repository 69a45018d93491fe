import json
import os

import cv2
import numpy as np
import pytest

from addon.core.capture.camera import look_at
from addon.core.capture.format import UNKNOWN_LABEL, Capture, Player, player_silhouette
from addon.core.errors import CaptureError


def edit_json(path, change):
    data = json.loads((path / "capture.json").read_text())
    change(data)
    (path / "capture.json").write_text(json.dumps(data))


def test_reads_the_sample_capture(sample_path):
    cap = Capture.open(sample_path)
    assert cap.camera_names == ["cam_left", "cam_centre", "cam_right"]
    assert list(cap.frames) == list(range(1, 61)) and cap.fps == 25.0
    assert [p.id for p in cap.players] == [1]
    labels = cap.read_mask("cam_left", 1)
    assert labels.shape == (1080, 1920) and labels.dtype == np.uint16
    mine, others = player_silhouette(labels, 1)
    assert 1000 < mine.sum() < 20000
    frame = cap.read_footage("cam_left", 30)
    assert frame.shape == (1080, 1920, 3)
    # the footage shows the player where the mask says: its pixels are not grass-coloured
    player = cap.read_mask("cam_left", 30) == 1
    grass = np.median(frame[~player], axis=0)
    assert np.abs(frame[player].astype(float) - grass).sum(axis=1).mean() > 60
    again = cap.read_footage("cam_left", 12)  # a seek backwards
    assert again.shape == frame.shape
    cap.close()


def test_missing_capture_json(tmp_path):
    with pytest.raises(CaptureError, match="capture.json is missing"):
        Capture.open(tmp_path)


def test_wrong_format(sample_copy):
    edit_json(sample_copy, lambda d: d.update(format="spacetime-capture/9"))
    with pytest.raises(CaptureError, match="format is 'spacetime-capture/9'"):
        Capture.open(sample_copy)


def test_camera_whose_R_is_not_a_rotation(sample_copy):
    edit_json(sample_copy, lambda d: d["cameras"][1].update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]))
    with pytest.raises(CaptureError, match="camera 'cam_centre': R is not a rotation"):
        Capture.open(sample_copy)


def test_mask_of_the_wrong_size(sample_copy):
    cv2.imwrite(str(sample_copy / "masks" / "cam_right" / "000007.png"), np.zeros((540, 960), np.uint8))
    cap = Capture.open(sample_copy)  # lazy: opening does not decode masks
    with pytest.raises(CaptureError, match="000007.png is 960x540, the camera is 1920x1080"):
        cap.read_mask("cam_right", 7)
    with pytest.raises(CaptureError, match="960x540"):
        cap.validate()


def test_missing_mask_frames(sample_copy):
    os.unlink(sample_copy / "masks" / "cam_left" / "000010.png")
    os.unlink(sample_copy / "masks" / "cam_left" / "000011.png")
    with pytest.raises(CaptureError, match="camera 'cam_left': 2 mask frame.s. missing.*first 000010.png"):
        Capture.open(sample_copy)


def test_player_id_that_never_appears(sample_copy):
    edit_json(sample_copy, lambda d: d["players"].append({"id": 7, "name": "ghost"}))
    cap = Capture.open(sample_copy)
    with pytest.raises(CaptureError, match="player id.s. 7 never appear"):
        cap.validate()


def test_empty_frame_range(sample_copy):
    edit_json(sample_copy, lambda d: d.update(frame_start=10, frame_end=9))
    with pytest.raises(CaptureError, match="frame range 10..9 is empty"):
        Capture.open(sample_copy)


def test_malformed_json(sample_copy):
    (sample_copy / "capture.json").write_text("{not json")
    with pytest.raises(CaptureError, match="not valid JSON"):
        Capture.open(sample_copy)


def test_write_and_read_back_8_and_16_bit_masks_and_images(tmp_path):
    cams = [look_at("a", (0, -30, 10), (0, 0, 1), 64, 48, 80.0), look_at("b", (20, -30, 10), (0, 0, 1), 64, 48, 80.0)]
    players = [Player(1, "one"), Player(300, "three hundred")]
    cap = Capture.create(tmp_path / "cap", 50.0, 5, 7, cams, players, extra={"note": "kept"})
    rng = np.random.default_rng(0)
    written = {}
    for cam in cams:
        for f in cap.frames:
            labels = np.zeros((48, 64), np.uint16)
            labels[10:20, 10:20] = 1
            labels[30:40, 30:40] = 300 if cam.name == "b" else 1
            labels[0, 0] = UNKNOWN_LABEL
            cap.write_mask(cam.name, f, labels)
            cap.write_footage_image(cam.name, f, rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
            written[cam.name, f] = labels
    back = Capture.open(tmp_path / "cap")
    assert back.extra == {"note": "kept"} and [p.id for p in back.players] == [1, 300]
    for (name, f), labels in written.items():
        assert np.array_equal(back.read_mask(name, f), labels)
    assert cv2.imread(str(back.mask_path("a", 5)), cv2.IMREAD_UNCHANGED).dtype == np.uint8  # ids < 255: 8-bit
    assert cv2.imread(str(back.mask_path("b", 5)), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    assert back.footage_kind("a") == "images" and back.read_footage("a", 6).shape == (48, 64, 3)
    assert back.validate() == {1: 6, 300: 3}
    assert not list((tmp_path / "cap").rglob(".*"))  # no temporary files left behind


def test_a_camera_under_the_pitch(sample_copy):
    edit_json(sample_copy, lambda d: d["cameras"][0].update(R=np.eye(3).tolist()))  # looks up from 74 m below
    with pytest.raises(CaptureError, match="camera 'cam_left' is at height -74.3 m, not above the pitch"):
        Capture.open(sample_copy)


def test_numbers_too_large_for_a_float(sample_copy):
    text = (sample_copy / "capture.json").read_text()
    (sample_copy / "capture.json").write_text(text.replace('"fps": 25.0', '"fps": 1' + "0" * 400))
    with pytest.raises(CaptureError, match=r"fps must be a number from 1 to 1000, got 1000.*\(401 characters\)"):
        Capture.open(sample_copy)
    (sample_copy / "capture.json").write_text(text.replace('"fps": 25.0', '"fps": 1' + "0" * 5000))
    with pytest.raises(CaptureError, match="not valid JSON"):  # beyond the digits Python converts at all
        Capture.open(sample_copy)


def test_a_mask_whose_header_claims_a_huge_image_is_refused_before_decoding(sample_copy):
    import struct
    import zlib

    header = struct.pack(">IIBBBBB", 100000, 100000, 8, 0, 0, 0, 0)  # an 8-bit greyscale PNG of 10^10 pixels
    ihdr = struct.pack(">I", len(header)) + b"IHDR" + header + struct.pack(">I", zlib.crc32(b"IHDR" + header))
    (sample_copy / "masks" / "cam_left" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n" + ihdr)
    with pytest.raises(CaptureError, match="000003.png is 100000x100000, the camera is 1920x1080"):
        Capture.open(sample_copy).read_mask("cam_left", 3)


@pytest.mark.parametrize("kind", ["video", "images"])
def test_footage_of_another_size_than_its_camera(sample_copy, kind):
    os.unlink(sample_copy / "footage" / "cam_left.mp4")
    small = np.full((270, 480, 3), 90, np.uint8)
    if kind == "video":
        writer = cv2.VideoWriter(str(sample_copy / "footage" / "cam_left.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 25,
                                 (480, 270))
        for _ in range(3):
            writer.write(small)
        writer.release()
        name = "cam_left.mp4"
    else:
        (sample_copy / "footage" / "cam_left").mkdir()
        cv2.imwrite(str(sample_copy / "footage" / "cam_left" / "000001.png"), small)
        name = "000001.png"
    cap = Capture.open(sample_copy)
    with pytest.raises(CaptureError, match=f"camera 'cam_left': footage .*{name} is 480x270, the camera is 1920x1080"):
        cap.read_footage("cam_left", 1)
    with pytest.raises(CaptureError, match="480x270"):
        cap.validate()
    assert cap.read_footage("cam_right", 1).shape == (1080, 1920, 3)
