import json

import cv2
import numpy as np
import pytest

from addon.core.capture.camera import Camera, look_at
from addon.core.capture.format import Capture
from addon.core.errors import CaptureError
from addon.core.results.joints import read_joints


def distorted_camera():
    cam = look_at("c", (5.0, -40.0, 12.0), (0.0, 0.0, 1.0), 1920, 1080, 2500.0)
    cam.K[0, 2] += 13.0
    cam.K[1, 2] -= 7.0
    cam.dist = np.array([-0.12, 0.05, 0.001, -0.0015, 0.01])
    return cam


def test_projection_matches_opencv_with_distortion():
    cam = distorted_camera()
    X = np.random.default_rng(0).normal(size=(200, 3)) * [8, 8, 1] + [0, 0, 1]
    rvec, _ = cv2.Rodrigues(cam.R)
    expected, _ = cv2.projectPoints(X, rvec, cam.t, cam.K, cam.dist)
    assert np.abs(cam.project(X) - expected[:, 0]).max() < 1e-6


def test_rays_pass_through_the_points_they_came_from():
    cam = distorted_camera()
    X = np.random.default_rng(1).normal(size=(100, 3)) * [8, 8, 1]
    shift = np.array([3.5, -2.0])
    origin, dirs = cam.rays(cam.project(X, shift), shift)
    v = X - origin
    distance = np.linalg.norm(v - (v * dirs).sum(1, keepdims=True) * dirs, axis=1)
    assert distance.max() < 1e-6
    assert np.allclose(np.linalg.norm(dirs, axis=1), 1.0)


def test_undistort_agrees_with_opencv():
    cam = distorted_camera()
    uv = np.random.default_rng(2).uniform([0, 0], [1920, 1080], size=(100, 2))
    ours = cam.undistort(cam.pixels_to_normalised(uv))
    theirs = cv2.undistortPointsIter(uv[:, None], cam.K, cam.dist, None, None,
                                     (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))[:, 0]
    assert np.abs(ours - theirs).max() < 1e-6


def test_camera_validation_rejects_a_non_rotation():
    data = distorted_camera().to_dict()
    data["R"] = (np.array(data["R"]) * 1.1).tolist()
    with pytest.raises(CaptureError, match="not a rotation"):
        Camera.from_dict(data)
    data = distorted_camera().to_dict()
    data["R"] = (-np.array(data["R"])).tolist()  # det -1: a reflection
    with pytest.raises(CaptureError, match="not a rotation"):
        Camera.from_dict(data)
    data = distorted_camera().to_dict()
    data["K"][0][0] = -5
    with pytest.raises(CaptureError, match="positive focal"):
        Camera.from_dict(data)


def test_truth_cameras_put_the_sample_truth_on_its_silhouettes(sample_path):
    """Our projection and mask reading agree with the independent generator."""
    truth = json.loads((sample_path / "truth_cameras.json").read_text())
    gt = read_joints(sample_path / "gt.json").players["1"]
    capture = Capture.open(sample_path)
    for entry in truth["cameras"]:
        cam = Camera.from_dict({k: entry[k] for k in ("name", "width", "height", "K", "dist", "R", "t")})
        inside = []
        for i in range(0, len(gt.frames), 6):
            mask = capture.read_mask(cam.name, int(gt.frames[i])) == 1
            mask = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
            uv = np.round(cam.project(gt.positions[i])).astype(int)
            inside.append(mask[uv[:, 1], uv[:, 0]])
        assert np.mean(inside) > 0.97, cam.name
        # The loose calibration in capture.json is a few pixels off (the sample's README: 3.7-5.7 px median)
        loose = capture.camera(cam.name)
        offsets = np.linalg.norm(loose.project(gt.positions) - cam.project(gt.positions), axis=-1)
        assert 2.0 < np.median(offsets) < 8.0


@pytest.mark.parametrize("change, message", [
    (lambda d: d["K"][1].__setitem__(1, 1.0), "fx / fy"),  # fy = 1
    (lambda d: d["K"][0].__setitem__(1, 10 * d["K"][0][0]), "skew"),
    (lambda d: [d["K"][r].__setitem__(r, 100 * d["K"][r][r]) for r in (0, 1)], "spans 0.44 x"),  # a 0.44-degree view
    (lambda d: [d.update(dist=[0.0] * 5)] + [d["K"][r].__setitem__(r, 0.01 * d["K"][r][r]) for r in (0, 1)],
     "lenses give 1 to 170 degrees"),  # a pinhole of 25 px: 178 degrees
    (lambda d: d.update(dist=[-5.0, 0, 0, 0, 0]), "turns back before the image's corners"),
    (lambda d: d.update(dist=[0, 0, 0, 0, -1e3]), "turns back before the image's corners"),
    (lambda d: d.update(dist=[0, 0, 1e3, 0, 0]), "no pixel-to-ray map undoes it"),
    (lambda d: d.update(dist=[1e3, 0, 0, 0, 0]), "corner at"),
], ids=["fy_1", "skew", "focal_x100", "focal_div100", "k1_folds", "k3_folds", "p1_folds", "k1_too_strong"])
def test_camera_validation_rejects_what_no_lens_or_sensor_gives(change, message):
    data = distorted_camera().to_dict()
    change(data)
    with pytest.raises(CaptureError, match=message):
        Camera.from_dict(data)


def test_real_lenses_and_sensors_pass():
    for dist in ([-0.12, 0.05, 0.001, -0.0015, 0.01], [-0.3, 0.09, 0.001, -0.001, 0.0], [0.2, 0.0, 0.0, 0.0, 0.0]):
        data = distorted_camera().to_dict()
        data["dist"] = dist
        Camera.from_dict(data)  # moderate, strong barrel (a wide action camera) and pincushion
    data = distorted_camera().to_dict()
    data["K"][0][0] = 2 * data["K"][1][1]  # the pixels of a 2x anamorphic squeeze
    data["K"][0][1] = 0.01 * data["K"][0][0]  # a calibration that estimated a little skew
    Camera.from_dict(data)
    fov = Camera.from_dict(distorted_camera().to_dict()).field_of_view_deg()
    assert 41.0 < fov[0] < 43.0 and 23.5 < fov[1] < 25.0, fov  # 1920 x 1080 at 2,500 px, barrel widening it a little
