"""The lab-like synthetic capture (issue 21, item 6): real bpy renders of ``addon.synthesis.lab_spec``.

Portrait cameras with the lab's lens distortion, 60 fps, a platform under the person, clutter in the footage and not
in the masks, a second person with an id of their own, one camera cutting the feet. The truth must land on the
silhouettes through the capture's own (distorted) cameras, and the warp into the lens must agree with OpenCV's
distortion model (an implementation independent of ``addon.core.capture.camera``).
"""
import json

import cv2
import numpy as np
import pytest

from addon.core.capture.camera import Camera
from addon.core.capture.format import Capture
from addon.core.results.joints import read_joints
from addon.core.skeleton import FIT_JOINTS

N_FRAMES = 6


@pytest.fixture(scope="module")
def lab_capture(tmp_path_factory):
    from addon.synthesis import generate_capture, lab_spec

    out = tmp_path_factory.mktemp("lab-cap") / "lab"
    # four cameras: the background person stands in the view of one of them; six frames keep it short
    return generate_capture(lab_spec(n_frames=N_FRAMES, footage="images", seed=1), out)


def _joint(name):
    return FIT_JOINTS.index(name)


def test_portrait_60fps_distorted_cameras_about_3m_away(lab_capture):
    doc = json.loads((lab_capture / "capture.json").read_text())
    assert doc["fps"] == 60.0
    cap = Capture.open(lab_capture)
    assert len(cap.cameras) == 4
    gt = read_joints(lab_capture / "gt.json").players["1"]
    pelvis = gt.positions[:, _joint("pelvis")].mean(axis=0)
    for cam in cap.cameras:
        assert (cam.width, cam.height) == (1088, 1920)
        assert cam.dist[0] == pytest.approx(-0.047, abs=0.01) and cam.dist[1] == pytest.approx(0.137, abs=0.02)
        assert 1.9 < np.linalg.norm((cam.centre - pelvis)[:2]) < 3.3
        assert cap.read_mask(cam.name, 1).shape == (1920, 1088)
        frame = cv2.imread(str(lab_capture / "footage" / cam.name / f"{N_FRAMES:06d}.png"))
        assert frame.shape == (1920, 1088, 3)


def test_truth_projected_through_the_distorted_cameras_lands_in_the_masks(lab_capture):
    cap = Capture.open(lab_capture)
    gt = read_joints(lab_capture / "gt.json")
    kernel = np.ones((7, 7), np.uint8)  # 3 px: joints on the silhouette's outline (wrists, the head) count
    for pid, min_inside in (("1", 0.95), ("2", 0.9)):
        track = gt.players[pid]
        inside = total = 0
        for cam in cap.cameras:
            for i, frame in enumerate(track.frames):
                mask = cv2.dilate((cap.read_mask(cam.name, int(frame)) == int(pid)).astype(np.uint8), kernel) > 0
                seen = cam.looks_at(track.positions[i])
                uv = np.rint(cam.project(track.positions[i][seen])).astype(int)
                total += len(uv)
                inside += int(mask[uv[:, 1], uv[:, 0]].sum())
        assert total > 0
        assert inside / total >= min_inside, (pid, inside, total)


def test_the_person_is_900_to_1500_px_tall_and_one_camera_cuts_the_feet(lab_capture):
    cap = Capture.open(lab_capture)
    gt = read_joints(lab_capture / "gt.json").players["1"]
    feet = [_joint("l_ankle"), _joint("r_ankle")]
    cut, heights = [], []
    for cam in cap.cameras:
        for frame in (1, N_FRAMES):
            mask = cap.read_mask(cam.name, frame) == 1
            rows = np.nonzero(mask.any(axis=1))[0]
            if rows.max() == cam.height - 1:  # the silhouette runs into the frame's bottom border
                cut.append(cam.name)
                # the feet (below the ankles) are what the border cuts
                assert cam.project(gt.at(frame)[feet])[:, 1].max() > cam.height - 120
            else:
                heights.append(rows.max() - rows.min() + 1)
    assert set(cut) == {"cam01"}, cut
    assert len(heights) == 2 * (len(cap.cameras) - 1) and all(900 <= h <= 1500 for h in heights), heights


def test_the_platform_raises_the_person_and_the_truth(lab_capture, tmp_path):
    from addon.synthesis import generate_capture, lab_spec

    doc = json.loads((lab_capture / "capture.json").read_text())
    height = doc["scene"]["platform_height_m"]
    assert height == pytest.approx(0.06)
    gt = read_joints(lab_capture / "gt.json")
    # the same clip and body without the platform (one camera: the truth does not depend on the cameras)
    flat = generate_capture(lab_spec(n_frames=N_FRAMES, n_cameras=1, footage=None, seed=1, second_clip=None,
                                     platform_height_m=0.0), tmp_path / "flat")
    on_floor = read_joints(flat / "gt.json").players["1"].positions
    raised = gt.players["1"].positions
    assert np.allclose(raised[..., :2], on_floor[..., :2], atol=1e-9)
    assert np.allclose(raised[..., 2] - on_floor[..., 2], height, atol=1e-9)
    ankles = [_joint("l_ankle"), _joint("r_ankle")]
    assert raised[:, ankles, 2].min() > height + 0.03  # the stance ankle above the platform's top
    background = gt.players["2"].positions[:, ankles, 2].min(axis=1)
    assert np.all((background > 0.02) & (background < 0.16))  # the background person stands on Z = 0


def test_clutter_is_in_the_footage_and_not_in_the_masks(lab_capture):
    from addon.synthesis import LAB_CLUTTER, lab_clutter_xy

    cap = Capture.open(lab_capture)
    doc = json.loads((lab_capture / "capture.json").read_text())
    assert doc["scene"]["clutter"] is True
    centre = read_joints(lab_capture / "gt.json").players["1"].positions[:, 0].mean(axis=0) * [1, 1, 0]
    seen = set()
    for cam in cap.cameras:
        footage = cv2.cvtColor(cv2.imread(str(lab_capture / "footage" / cam.name / "000001.png")), cv2.COLOR_BGR2RGB)
        mask = cap.read_mask(cam.name, 1)
        assert set(np.unique(mask)) <= {0, 1, 2}
        for k, (name, az, r, z0, size, _yaw, colour) in enumerate(LAB_CLUTTER):
            xy = lab_clutter_xy(centre[:2], az, r)
            point = np.array([xy[0], xy[1], z0 + size[2] / 2])
            if not cam.looks_at(point):
                continue
            u, v = np.rint(cam.project(point)).astype(int)
            patch = footage[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3].reshape(-1, 3).astype(float).mean(axis=0)
            chroma = patch / patch.sum()
            expected = np.asarray(colour) / np.sum(colour)
            if np.abs(chroma - expected).max() < 0.03 and patch.sum() > 60:  # the object's colour, any shade
                seen.add(name + str(k))
                assert not mask[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3].any(), (name, cam.name)
    assert len(seen) >= 4, seen


def test_the_second_person_has_an_id_of_their_own(lab_capture):
    doc = json.loads((lab_capture / "capture.json").read_text())
    assert {p["id"] for p in doc["players"]} == {1, 2}
    gt = read_joints(lab_capture / "gt.json")
    assert set(gt.players) == {"1", "2"}
    cap = Capture.open(lab_capture)
    pixels = {cam.name: int((cap.read_mask(cam.name, 1) == 2).sum()) for cam in cap.cameras}
    assert max(pixels.values()) > 20_000, pixels  # a whole person some 6 m away
    assert min(pixels.values()) == 0, pixels  # in the background of some views only
    # far from the platform and from every camera
    far = gt.players["2"].positions[0, 0]
    assert np.linalg.norm((far - gt.players["1"].positions[0, 0])[:2]) > 3.0
    assert min(np.linalg.norm((far - cam.centre)[:2]) for cam in cap.cameras) > 1.5


def test_the_lens_warp_agrees_with_opencv(tmp_path):
    """A strong lens: undistorting the capture's masks with OpenCV gives the pinhole render of the same scene."""
    from addon.synthesis import generate_capture, lab_spec

    strong = (-0.3, 0.09, 0.001, -0.001, 0.0)
    kwargs = dict(n_frames=1, n_cameras=2, footage=None, second_clip=None, seed=2, clutter=False)
    distorted = Capture.open(generate_capture(lab_spec(distortion=strong, **kwargs), tmp_path / "distorted"))
    pinhole = Capture.open(generate_capture(lab_spec(distortion=None, **kwargs), tmp_path / "pinhole"))
    for cam, flat in zip(distorted.cameras, pinhole.cameras):
        assert np.allclose(cam.K, flat.K) and np.allclose(cam.R, flat.R) and not flat.has_distortion
        a = distorted.read_mask(cam.name, 1) == 1
        b = pinhole.read_mask(cam.name, 1) == 1
        map_x, map_y = cv2.initUndistortRectifyMap(cam.K, cam.dist, None, cam.K, (cam.width, cam.height), cv2.CV_32FC1)
        undone = cv2.remap(a.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST) > 0

        def iou(x, y):
            return (x & y).sum() / (x | y).sum()

        assert iou(undone, b) > 0.99, iou(undone, b)
        assert iou(a, b) < iou(undone, b) - 0.02, (iou(a, b), iou(undone, b))  # the lens does move the silhouette


def test_pinhole_canvas_maps_points_where_the_distorted_camera_projects_them():
    from addon.synthesis import LAB_DISTORTION, pinhole_canvas
    from addon.core.capture.camera import look_at

    cam = look_at("c", [2.8, -1.0, 1.9], [0.0, 0.0, 1.0], 1088, 1920, 1680.0)
    cam.dist = np.array(LAB_DISTORTION)
    canvas, map_x, map_y = pinhole_canvas(cam)
    assert canvas.width >= cam.width and canvas.height >= cam.height and not canvas.has_distortion
    points = np.random.default_rng(0).uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 2.0], (2000, 3))
    points = points[cam.looks_at(points)]
    uv = cam.project(points)
    u, v = np.floor(uv).astype(int).T
    fu, fv = (uv - np.floor(uv)).T
    ok = (u >= 0) & (v >= 0) & (u < cam.width - 1) & (v < cam.height - 1)
    u, v, fu, fv = u[ok], v[ok], fu[ok], fv[ok]

    def bilinear(m):
        return (m[v, u] * (1 - fu) * (1 - fv) + m[v, u + 1] * fu * (1 - fv) + m[v + 1, u] * (1 - fu) * fv
                + m[v + 1, u + 1] * fu * fv)

    drawn = np.c_[bilinear(map_x), bilinear(map_y)]
    assert np.abs(drawn - canvas.project(points[ok])).max() < 0.05
    # and the lens matters here: the pinhole projection is pixels away near the border
    flat = Camera("f", cam.width, cam.height, cam.K, np.zeros(5), cam.R, cam.t)
    assert np.abs(flat.project(points[ok]) - uv[ok]).max() > 2.0
