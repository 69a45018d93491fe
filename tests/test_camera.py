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
