"""The core's camera model and Blender's own camera matrix agree (real bpy)."""
import bpy  # noqa: F401  (mathutils comes with bpy)
import mathutils
import numpy as np
import pytest

from addon.core.capture.camera import Camera, look_at
from addon.core.capture.format import Capture

CASES = [  # width, height, fx, fy, cx, cy
    (1920, 1080, 2400.0, 2400.0, 959.5, 539.5),
    (1920, 1080, 3700.0, 3700.0, 972.3, 528.1),
    (1080, 1920, 1500.0, 1500.0, 520.0, 1003.0),
    (640, 480, 800.0, 900.0, 300.0, 250.0),
    (800, 800, 700.0, 650.0, 410.0, 390.0),
    (1280, 720, 1000.0, 1000.0, 600.0, 400.0),
]


def blender_pixels(bpy, obj, cam: Camera, X):
    from addon.blender.scene_io import blender_projection

    M = blender_projection(obj, bpy.context.scene)
    h = np.c_[X, np.ones(len(X))] @ M.T
    ndc = h[:, :2] / h[:, 3:]
    # Blender's pixel edges are at integers, the spec's pixel centres: half a pixel apart.
    return np.c_[(ndc[:, 0] + 1) / 2 * cam.width - 0.5, (1 - ndc[:, 1]) / 2 * cam.height - 0.5]


@pytest.mark.parametrize("case", CASES, ids=lambda c: f"{c[0]}x{c[1]}")
def test_core_projection_matches_blender_camera_matrix(blender, case):
    from addon.blender.scene_io import camera_from_object, new_camera_object

    W, H, fx, fy, cx, cy = case
    cam = look_at("cam", (12.0, -35.0, 9.0), (0.0, 0.0, 1.0), W, H, fx)
    cam.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    obj = new_camera_object(blender.context.scene, cam)
    X = np.random.default_rng(0).normal(size=(50, 3)) * [3, 3, 1] + [0, 0, 1]
    assert np.abs(blender_pixels(blender, obj, cam, X) - cam.project(X)).max() < 0.01
    back = camera_from_object(obj, blender.context.scene)
    assert np.abs(back.project(X) - cam.project(X)).max() < 0.01


@pytest.mark.parametrize("fit", ["AUTO", "VERTICAL", "HORIZONTAL"])
def test_hand_made_blender_cameras_convert_exactly(blender, fit):
    """A camera an artist set up (any sensor fit, shift, scene resolution) reads as the camera Blender shows."""
    from addon.blender.scene_io import camera_from_object

    scene = blender.context.scene
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 1000, 1400, 100
    data = blender.data.cameras.new("hand")
    data.sensor_fit, data.sensor_width, data.sensor_height, data.lens = fit, 32.0, 20.0, 85.0
    data.shift_x, data.shift_y = 0.07, -0.04
    obj = blender.data.objects.new("hand", data)
    scene.collection.objects.link(obj)
    obj.matrix_world = mathutils.Matrix.LocRotScale((5, -30, 8), mathutils.Euler((1.3, 0.05, 0.2)), None)
    cam = camera_from_object(obj, scene)
    assert (cam.width, cam.height) == (1000, 1400)
    X = np.random.default_rng(1).normal(size=(50, 3)) * [3, 3, 1] + [0, 0, 1]
    assert np.abs(blender_pixels(blender, obj, cam, X) - cam.project(X)).max() < 0.01


def test_import_and_export_capture_through_the_operators(blender, sample_path, tmp_path):
    from addon.blender.scene_io import camera_from_object, scene_cameras

    assert blender.ops.spacetime.import_capture(directory=str(sample_path)) == {"FINISHED"}
    scene = blender.context.scene
    cap = Capture.open(sample_path)
    objs = scene_cameras(scene)
    assert sorted(o.data.spacetime.capture_name for o in objs) == sorted(cap.camera_names)
    assert (scene.frame_start, scene.frame_end, scene.render.fps) == (1, 60, 25)
    assert [(p.player_id, p.name) for p in scene.spacetime.players] == [(1, "player_1")]
    X = np.random.default_rng(2).normal(size=(30, 3)) + [-14, -15, 1]
    for obj in objs:
        cam = cap.camera(obj.data.spacetime.capture_name)
        assert np.abs(blender_pixels(blender, obj, cam, X) - cam.project(X)).max() < 0.01
        sources = sorted(bg.source for bg in obj.data.background_images)
        assert sources == ["IMAGE", "MOVIE_CLIP"]  # footage and masks
        clip = next(bg.clip for bg in obj.data.background_images if bg.source == "MOVIE_CLIP")
        assert clip.frame_start == 1 and clip.frame_duration == 60
        assert np.abs(camera_from_object(obj, scene).K - cam.K).max() < 1e-3

    out = tmp_path / "exported"
    assert blender.ops.spacetime.export_capture(directory=str(out)) == {"FINISHED"}
    again = Capture.open(out)
    assert sorted(again.camera_names) == sorted(cap.camera_names) and again.frames == cap.frames
    assert np.array_equal(again.read_mask("cam_left", 17), cap.read_mask("cam_left", 17))
    assert again.footage_kind("cam_left") == "video"
    # a second export keeps the first one rather than overwrite it
    assert blender.ops.spacetime.export_capture(directory=str(out)) == {"FINISHED"}
    assert len(list(tmp_path.glob("exported.previous-*"))) == 1


def test_import_calibration_onto_scene_cameras(blender, sample_path, tmp_path):
    from addon.blender.scene_io import camera_from_object, scene_cameras
    from addon.core.capture.calibration import write_calibration

    cap = Capture.open(sample_path)
    write_calibration(tmp_path / "cal.toml", cap.cameras)
    assert blender.ops.spacetime.import_calibration(filepath=str(tmp_path / "cal.toml")) == {"FINISHED"}
    assert len(scene_cameras(blender.context.scene)) == 3
    # importing again updates the same cameras instead of adding more
    assert blender.ops.spacetime.import_calibration(filepath=str(tmp_path / "cal.toml")) == {"FINISHED"}
    objs = scene_cameras(blender.context.scene)
    assert len(objs) == 3
    for obj in objs:
        assert np.abs(camera_from_object(obj, blender.context.scene).R - cap.camera(obj.name).R).max() < 1e-5
    out = tmp_path / "out.yml"
    assert blender.ops.spacetime.export_calibration(filepath=str(out), file_format="YAML") == {"FINISHED"}
    assert out.is_file()


def test_bad_capture_is_reported_not_raised(blender, tmp_path):
    with pytest.raises(RuntimeError, match="capture.json is missing"):
        blender.ops.spacetime.import_capture(directory=str(tmp_path))
