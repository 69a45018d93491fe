import numpy as np
import pytest

from addon.core.capture.calibration import read_calibration, read_opencv, read_toml, write_calibration
from addon.core.capture.format import Capture
from addon.core.errors import CaptureError

POSE2SIM_TOML = """
[int_cam1_img]
name = "cam1"
size = [ 1920.0, 1080.0,]
matrix = [ [ 1500.5, 0.0, 960.2,], [ 0.0, 1502.0, 541.7,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.05, 0.01, 0.001, -0.0005,]
rotation = [ 1.2, -0.4, 0.3,]
translation = [ 0.5, 1.2, 9.8,]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""


def test_reads_a_pose2sim_toml(tmp_path):
    (tmp_path / "Calib.toml").write_text(POSE2SIM_TOML)
    (cam,) = read_toml(tmp_path / "Calib.toml")
    assert cam.name == "cam1" and (cam.width, cam.height) == (1920, 1080)
    assert cam.K[1, 1] == 1502.0 and cam.dist.tolist() == [-0.05, 0.01, 0.001, -0.0005, 0.0]
    import cv2

    assert np.allclose(cam.R, cv2.Rodrigues(np.array([1.2, -0.4, 0.3]))[0])
    # anipose in millimetres
    (mm,) = read_toml(tmp_path / "Calib.toml", units_to_metres=0.001)
    assert np.allclose(mm.t, [0.0005, 0.0012, 0.0098])


@pytest.mark.parametrize("ext", ["toml", "yml", "xml"])
def test_calibration_round_trip(tmp_path, sample_path, ext):
    cams = Capture.open(sample_path).cameras
    write_calibration(tmp_path / f"cal.{ext}", cams)
    back = read_calibration(tmp_path / f"cal.{ext}")
    assert [c.name for c in back] == [c.name for c in cams]
    X = np.random.default_rng(0).normal(size=(20, 3)) + [-14, -15, 1]
    for a, b in zip(cams, back):
        assert np.abs(a.project(X) - b.project(X)).max() < 1e-6


def test_opencv_single_camera_file(tmp_path):
    import cv2

    fs = cv2.FileStorage(str(tmp_path / "left.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1, -0.02, 0, 0, 0.003]]))
    fs.write("rvec", np.array([[0.1], [0.2], [0.3]]))
    fs.write("tvec", np.array([[1.0], [2.0], [30.0]]))
    fs.release()
    (cam,) = read_opencv(tmp_path / "left.yml")
    assert cam.name == "left" and cam.width == 1280 and cam.dist[4] == 0.003 and cam.t[2] == 30.0


def test_calibration_errors_are_clear(tmp_path):
    (tmp_path / "bad.toml").write_text("[cam]\nname = 'x'\nsize = [10, 10]\n")
    with pytest.raises(CaptureError, match="missing matrix, rotation, translation"):
        read_toml(tmp_path / "bad.toml")
    import cv2

    fs = cv2.FileStorage(str(tmp_path / "intrinsics_only.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 10)
    fs.write("image_height", 10)
    fs.write("camera_matrix", np.eye(3))
    fs.release()
    with pytest.raises(CaptureError, match="no extrinsics"):
        read_opencv(tmp_path / "intrinsics_only.yml")
    with pytest.raises(CaptureError, match="unknown calibration format"):
        read_calibration(tmp_path / "x.txt")
