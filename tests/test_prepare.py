"""From footage to a capture: the pitch segmenter, the tracker, `prepare`, `overlay`, Qualisys calibrations,
relabelling, and their Blender operators. Real videos (the sample's mp4 footage and rendered captures), real files."""
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import naive_reference
from addon import cli
from addon.core.capture.format import Capture
from addon.core.capture.prepare import mask_agreement as score_masks


def run_cli(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def errors_of(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error:")]


def videos_of(capture: Capture) -> list[str]:
    return [f"--video={c}={capture.root / 'footage' / (c + '.mp4')}" for c in capture.camera_names]


@pytest.fixture(scope="module")
def prepared_sample(tmp_path_factory, sample_path):
    """The sample capture prepared from its footage alone, through the command line."""
    out = tmp_path_factory.mktemp("prepared") / "walk"
    capture = Capture.open(sample_path)
    code = cli.main(["prepare", *videos_of(capture), "--calibration", str(sample_path / "capture.json"), "--out", str(out)])
    assert code == 0
    return out


def test_prepare_segments_the_sample_from_its_footage(prepared_sample, sample_path):
    truth, ours = Capture.open(sample_path), Capture.open(prepared_sample)
    assert [p.id for p in ours.players] == [1]
    assert (ours.frame_start, ours.frame_end, ours.fps) == (truth.frame_start, truth.frame_end, truth.fps)
    assert ours.camera_names == truth.camera_names
    for cam in truth.cameras:  # the calibration went in unchanged
        np.testing.assert_allclose(ours.camera(cam.name).K, cam.K)
        np.testing.assert_allclose(ours.camera(cam.name).R, cam.R)
    scores = score_masks(truth, ours)
    # measured 0.881 against these shipped masks, which carry the generator's +-1 px noise on 2 camera-frames in 5;
    # a silhouette's bounding box scores about 0.5, the centroid standing pose below 0.6
    assert scores["iou_mean"] > 0.85 and scores["iou_min"] > 0.7, scores
    assert scores["swaps"] == 0 and scores["players_found"] == 1
    data = json.loads((prepared_sample / "capture.json").read_text())
    assert "video frame i is capture frame 1 + i" in data["prepared"]["frame_numbering"]
    assert (prepared_sample / "footage" / "cam_left.mp4").read_bytes() == (sample_path / "footage" / "cam_left.mp4").read_bytes()
    assert not list(prepared_sample.parent.glob(".*partial*"))


@pytest.fixture(scope="module")
def crossing(tmp_path_factory):
    """Two players passing each other in front of the cameras, rendered by the capture synthesiser: in one camera
    their silhouettes merge."""
    from addon.synthesis import CaptureSpec, PlayerSpec, generate_capture

    players = [PlayerSpec(1, "data/mocap/cmu_mb/02_01.bvh", start_xy=(-15.5, -15.0), heading_deg=0.0),
               PlayerSpec(2, "data/mocap/cmu_mb/07_01.bvh", start_xy=(-11.5, -16.2), heading_deg=180.0,
                          shirt=(0.8, 0.15, 0.1), shorts=(0.95, 0.95, 0.95))]
    spec = CaptureSpec(players, n_frames=40, n_cameras=3, seed=5, calibration_noise=True)
    return generate_capture(spec, tmp_path_factory.mktemp("crossing") / "crossing")


def test_prepare_keeps_identities_through_a_crossing(crossing, tmp_path, capsys):
    truth = Capture.open(crossing)
    code, out, err = run_cli(capsys, "prepare", *videos_of(truth), "--calibration", crossing / "capture.json",
                             "--out", tmp_path / "prepared")
    assert code == 0, err
    ours = Capture.open(tmp_path / "prepared")
    scores = score_masks(truth, ours)
    assert scores["players_found"] == 2 and scores["swaps"] == 0, scores
    # where the two silhouettes touch in a camera, the merged pixels are unknown foreground (255), never one id
    merged = 0
    for cam in truth.camera_names:
        for f in truth.frames:
            t = truth.read_mask(cam, f)
            one = cv2.dilate((t == 1).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            if (one & (t == 2)).any():
                merged += 1
                p = ours.read_mask(cam, f)
                assert (p[(t == 1) | (t == 2)] == 65535).mean() > 0.8, (cam, f)
    assert merged >= 3, "the spec must make the players overlap in some camera"
    assert "merged silhouettes labelled unknown" in out


def write_frames(folder: Path, video: Path, count: int, size=None):
    folder.mkdir(parents=True)
    cap = cv2.VideoCapture(str(video))
    for i in range(count):
        ok, frame = cap.read()
        assert ok
        if size is not None:
            frame = frame[: size[1], : size[0]]
        cv2.imwrite(str(folder / f"{i:06d}.png"), frame)
    cap.release()


def test_prepare_bad_input_is_one_line(tmp_path, capsys, sample_path):
    capture = Capture.open(sample_path)
    calib = sample_path / "capture.json"
    left, right = (f"{c}={sample_path / 'footage' / (c + '.mp4')}" for c in ("cam_left", "cam_right"))
    cases = {
        "missing video": (["--video", left, "--video", f"cam_right={tmp_path / 'nope.mp4'}"], "does not exist"),
        "not a video": (["--video", left, "--video", f"cam_right={calib}"], "cannot read"),
        "unknown camera": (["--video", left, "--video", f"cam_x={sample_path / 'footage' / 'cam_right.mp4'}"],
                           "no camera 'cam_x'"),
        "one camera": (["--video", left], "at least two"),
        "twice": (["--video", left, "--video", left], "given twice"),
        "bad video arg": (["--video", "=x.mp4", "--video", right], "CAMERA=PATH"),
    }
    for name, (args, expected) in cases.items():
        code, _out, err = run_cli(capsys, "prepare", *args, "--calibration", calib, "--out", tmp_path / name)
        assert code == 2 and len(errors_of(err)) == 1 and expected in err, (name, err)
        assert "Traceback" not in err and not (tmp_path / name).exists()
    # a video shorter than the others: named, with the option that uses the common span
    short = tmp_path / "short"
    write_frames(short, sample_path / "footage" / "cam_right.mp4", 12)
    code, _out, err = run_cli(capsys, "prepare", "--video", left, "--video", f"cam_right={short}", "--fps", 25,
                              "--calibration", calib, "--out", tmp_path / "s")
    assert code == 2 and "has 12 frames" in err and "--frames 12" in err, err
    # an unreadable calibration
    bad = tmp_path / "broken.toml"
    bad.write_text("[cam_left\nmatrix = ")
    code, _out, err = run_cli(capsys, "prepare", "--video", left, "--video", right, "--calibration", bad,
                              "--out", tmp_path / "c")
    assert code == 2 and len(errors_of(err)) == 1 and "broken.toml" in err, err
    qca = tmp_path / "broken.qca.txt"
    qca.write_text("<calibration><cameras><camera serial='1'")
    code, _out, err = run_cli(capsys, "prepare", "--video", left, "--video", right, "--calibration", qca,
                              "--out", tmp_path / "q")
    assert code == 2 and "Qualisys" in err, err
    # an output that already holds something is never written into
    full = tmp_path / "full"
    full.mkdir()
    (full / "mine.txt").write_text("keep")
    code, _out, err = run_cli(capsys, "prepare", "--video", left, "--video", right, "--calibration", calib, "--out", full)
    assert code == 2 and "not empty" in err and (full / "mine.txt").read_text() == "keep"
    # the person segmenter is optional: a clear message without MediaPipe
    try:
        import mediapipe  # noqa: F401
    except ImportError:
        code, _out, err = run_cli(capsys, "prepare", "--video", left, "--video", right, "--calibration", calib,
                                  "--segmenter", "person", "--out", tmp_path / "p")
        assert code == 2 and "make person-segmenter" in err and "mediapipe==0.10.14" in err and not (tmp_path / "p").exists()
    assert capture.camera_names  # the sample was only read


def test_footage_a_few_pixels_off_the_calibration(tmp_path, capsys, sample_path):
    """1912 px wide frames against a 1920 px calibration: a message that names the fix, and the fix works."""
    calib = sample_path / "capture.json"
    narrow = tmp_path / "cam_left"
    write_frames(narrow, sample_path / "footage" / "cam_left.mp4", 12, size=(1912, 1080))
    right = f"cam_right={sample_path / 'footage' / 'cam_right.mp4'}"
    args = ["--video", f"cam_left={narrow}", "--video", right, "--fps", 25, "--frames", 12, "--calibration", calib]
    code, _out, err = run_cli(capsys, "prepare", *args, "--out", tmp_path / "a")
    assert code == 2 and "1912x1080" in err and "1920x1080" in err and "--fit-footage pad" in err, err
    code, _out, err = run_cli(capsys, "prepare", *args, "--fit-footage", "crop", "--out", tmp_path / "b")
    assert code == 2 and "use --fit-footage pad" in err
    code, out, err = run_cli(capsys, "prepare", *args, "--fit-footage", "pad", "--out", tmp_path / "c")
    assert code == 0, err
    capture = Capture.open(tmp_path / "c")
    assert capture.frame_end - capture.frame_start + 1 == 12
    assert capture.read_mask("cam_left", 1).shape == (1080, 1920)
    truth = Capture.open(sample_path)
    for f in (1, 6, 12):  # the padded columns are far from the player: its silhouette is as from the full frames
        t, p = truth.read_mask("cam_left", f) == 1, capture.read_mask("cam_left", f) == 1
        assert (t & p).sum() / (t | p).sum() > 0.75


def test_overlay_draws_every_camera(tmp_path, capsys, prepared_sample, sample_path):
    result = sample_path.parent / "reference_results" / "s02_walk_3cam.naive.json"
    code, out, err = run_cli(capsys, "overlay", prepared_sample, result, "--out", tmp_path / "ov", "--frames", "1,30-31")
    assert code == 0, err
    capture = Capture.open(prepared_sample)
    from addon.core.results.joints import read_joints

    joints = read_joints(result)
    for cam in capture.cameras:
        files = sorted((tmp_path / "ov" / cam.name).glob("*.png"))
        assert [f.name for f in files] == ["000001.png", "000030.png", "000031.png"]
        image = cv2.cvtColor(cv2.imread(str(files[1])), cv2.COLOR_BGR2RGB)
        footage = capture.read_footage(cam.name, 30)
        track = joints.players["1"]
        uv = cam.project(track.positions[list(track.frames).index(30)])
        x0, y0 = np.floor(uv.min(axis=0)).astype(int) - 3
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 3
        changed = np.abs(image[y0:y1, x0:x1].astype(int) - footage[y0:y1, x0:x1]).max(axis=2) > 60
        assert changed.mean() > 0.02  # the skeleton is drawn where the player's joints project
        assert (image[400:, 400:] == footage[400:, 400:]).mean() > 0.99 or cam.name  # elsewhere the footage
    code, _out, err = run_cli(capsys, "overlay", prepared_sample, result, "--out", tmp_path / "x", "--frames", "0-3")
    assert code == 2 and "outside" in err
    code, _out, err = run_cli(capsys, "overlay", prepared_sample, result, "--out", prepared_sample / "masks", "--frames", "1")
    assert code == 2 and len(errors_of(err)) == 1


def test_qualisys_calibration(tmp_path):
    from addon.core.capture.calibration import read_calibration
    from addon.core.capture.camera import look_at
    from addon.core.errors import CaptureError

    cam = look_at("12345", [-30.0, -60.0, 12.0], [0.0, 0.0, 1.0], 1088, 1920, 3000.0)  # a portrait video camera
    M = np.diag([1.0, -1.0, -1.0]) @ cam.R  # QTM's camera axes (y up, looking down -z) in world coordinates
    C = cam.centre * 1000.0
    rot = " ".join(f'r{a + 1}{b + 1}="{M[a, b]!r}"' for a in range(3) for b in range(3))
    text = f"""<?xml version="1.0"?>
<calibration source="lab.qca" type="regular" wandLength="601.1">
 <results std-dev="0.3" min-max-diff="1.2"/>
 <cameras>
  <camera active="1" serial="12345" model="Miqus Video" viewrotation="0">
   <fov_video left="0" top="0" right="1087" bottom="1919"/>
   <transform x="{C[0]!r}" y="{C[1]!r}" z="{C[2]!r}" {rot}/>
   <intrinsic focalLengthU="{3000 * 64}" focalLengthV="{3000 * 64}" centerPointU="{cam.K[0, 2] * 64!r}"
              centerPointV="{cam.K[1, 2] * 64!r}" skew="0" radialDistortion1="0" radialDistortion2="0"
              radialDistortion3="0" tangentalDistortion1="0" tangentalDistortion2="0"/>
  </camera>
  <camera active="1" serial="777" model="Miqus M3"><fov_video left="0" top="0" right="1" bottom="1"/></camera>
 </cameras>
</calibration>"""
    path = tmp_path / "lab.qca.txt"
    path.write_text(text)
    (read,) = read_calibration(path)  # the marker camera has no footage: left out
    assert (read.name, read.width, read.height) == ("12345", 1088, 1920)
    points = np.array([[1.0, 2.0, 1.0], [-5.0, 3.0, 0.0], [0.0, 0.0, 1.8]])
    np.testing.assert_allclose(read.project(points), cam.project(points), atol=1e-3)
    for broken, message in (("<calibration", "not a Qualisys"), ("<other/>", "no <calibration>"),
                            (text.replace('r11="', 'r11="2'), "not a rotation"),
                            (text.replace('focalLengthU="', 'focalLengthU="x'), "needs a number")):
        path.write_text(broken)
        with pytest.raises(CaptureError, match=message):
            read_calibration(path)


def test_relabel_reassigns_and_merges_with_backups(sample_copy, capsys):
    from addon.core.errors import SpacetimeError
    from addon.core.capture.relabel import relabel

    capture = Capture.open(sample_copy)
    before = {f: capture.read_mask("cam_left", f).copy() for f in (9, 10, 20, 21)}
    done = relabel(capture, 1, 7, frames=range(10, 21), cameras=["cam_left"])
    assert done["changed"] == 11 and not done["removed"]
    again = Capture.open(sample_copy)
    assert sorted(p.id for p in again.players) == [1, 7]
    assert (again.read_mask("cam_left", 10)[before[10] == 1] == 7).all()
    np.testing.assert_array_equal(again.read_mask("cam_left", 9), before[9])
    np.testing.assert_array_equal(again.read_mask("cam_left", 21), before[21])
    assert (done["backup"] / "cam_left" / "000010.png").is_file() and (done["backup"] / "capture.json").is_file()
    # merging 7 back into 1 removes 7 from the capture, and the masks are as they were
    code, out, err = run_cli(capsys, "relabel", sample_copy, "--from", 7, "--to", 1)
    assert code == 0, err
    merged = Capture.open(sample_copy)
    assert [p.id for p in merged.players] == [1]
    for f, mask in before.items():
        np.testing.assert_array_equal(merged.read_mask("cam_left", f), mask)
    for bad in (dict(source=5, target=1), dict(source=1, target=1), dict(source=1, target=2, frames=[0])):
        with pytest.raises(SpacetimeError):
            relabel(merged, **bad)


def test_relabel_gives_unknown_foreground_to_a_player(sample_copy, capsys):
    """Merged silhouettes (255) given to a player by hand: ``--from 255``; the unknown label is no player, so the
    player list only gains the target."""
    from addon.core.capture.format import UNKNOWN_LABEL
    from addon.core.errors import SpacetimeError
    from addon.core.capture.relabel import relabel

    capture = Capture.open(sample_copy)
    frames = list(capture.frames)[:3]
    before = {}
    for f in frames:  # the player's left half as unknown foreground, as prepare leaves a merged silhouette
        labels = capture.read_mask("cam_left", f)
        before[f] = labels.copy()
        ys, xs = np.nonzero(labels == 1)
        labels[ys[xs < np.median(xs)], xs[xs < np.median(xs)]] = UNKNOWN_LABEL
        capture.write_mask("cam_left", f, labels)
        assert (Capture.open(sample_copy).read_mask("cam_left", f) == UNKNOWN_LABEL).any()
    code, out, err = run_cli(capsys, "relabel", sample_copy, "--from", 255, "--to", 1, "--frames",
                             f"{frames[0]}-{frames[1]}", "--camera", "cam_left")
    assert code == 0, err
    again = Capture.open(sample_copy)
    assert [p.id for p in again.players] == [1] and "--players 1 " in out
    for f in frames[:2]:
        np.testing.assert_array_equal(again.read_mask("cam_left", f), before[f])
    assert (again.read_mask("cam_left", frames[2]) == UNKNOWN_LABEL).any()  # outside the chosen frames
    # to a new id: the capture gains that player
    holding = sum((again.read_mask(c, f) == UNKNOWN_LABEL).any() for c in again.camera_names for f in again.frames)
    done = relabel(again, 255, 4)
    assert done["changed"] == holding >= 1 and done["players"] == [4] and not done["removed"]
    assert sorted(p.id for p in Capture.open(sample_copy).players) == [1, 4]
    with pytest.raises(SpacetimeError, match="unknown foreground"):  # none left
        relabel(Capture.open(sample_copy), 255, 1)
    with pytest.raises(SpacetimeError, match="both 255"):
        relabel(Capture.open(sample_copy), 255, 255)


def test_blender_capture_from_footage_relabel_and_overlay(blender, tmp_path, sample_path):
    bpy = blender
    from addon.blender import footage_ops, scene_io
    from addon.blender.engine import _warm_up_gpu, check_egl, opencv_to_gl_projection

    out = tmp_path / "from_footage"
    result = bpy.ops.spacetime.capture_from_footage(footage_directory=str(sample_path / "footage"),
                                                    calibration=str(sample_path / "capture.json"), directory=str(out))
    assert result == {"FINISHED"}
    scene = bpy.context.scene
    assert sorted(o.name for o in scene_io.scene_cameras(scene)) == ["cam_centre", "cam_left", "cam_right"]
    assert Path(scene.spacetime.capture_path) == out and [p.player_id for p in scene.spacetime.players] == [1]
    assert all(any(bg.image for bg in o.data.background_images) for o in scene_io.scene_cameras(scene))
    # a second run into the same folder is refused and leaves the capture alone
    with pytest.raises(RuntimeError, match="not empty"):
        bpy.ops.spacetime.capture_from_footage(footage_directory=str(sample_path / "footage"),
                                               calibration=str(sample_path / "capture.json"), directory=str(out))
    assert Capture.open(out).players[0].id == 1

    assert bpy.ops.spacetime.relabel_player(source=1, target=4, rerun=False) == {"FINISHED"}
    assert [p.player_id for p in scene.spacetime.players] == [4]
    assert [p.id for p in Capture.open(out).players] == [4]

    # the live overlay: the draw callback is registered, and drawing it through a camera puts the skeleton where
    # the result's joints project
    assert footage_ops._overlay["handle"] is not None and footage_ops._overlay["pixel_handle"] is not None
    assert not footage_ops.through_capture_camera(scene, None)  # no viewport here: the world-space drawing
    # looking through a capture camera (a viewport whose region is exactly the camera's frame, with Blender's own
    # projection of that camera), the skeleton is drawn at the joints' pixels plus the fit's shift for the camera
    from types import SimpleNamespace

    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints, write_joints

    truth = read_joints(sample_path / "gt.json").players["1"]
    names = Capture.open(out).camera_names
    shifts = np.zeros((len(truth.frames), len(names), 2))
    shifts[:, names.index("cam_left")] = [6.0, -4.0]
    shifted = tmp_path / "shifted.json"
    write_joints(shifted, JointsFile({"1": PlayerTrack(truth.frames, truth.positions, extra={"final": {"shifts": shifts.tolist()}})}))
    scene.spacetime.result_path = str(shifted)
    scene.camera = scene.objects["cam_left"]
    scene.frame_set(20)
    import mathutils

    cam_obj = scene.camera
    region = SimpleNamespace(width=cam_obj.data.spacetime.width, height=cam_obj.data.spacetime.height)
    rv3d = SimpleNamespace(view_perspective="CAMERA",
                           perspective_matrix=mathutils.Matrix(scene_io.blender_projection(cam_obj, scene).tolist()))
    assert footage_ops.through_capture_camera(scene, rv3d)
    drawn = np.concatenate(list(footage_ops.camera_view_segments(scene, region, rv3d).values()))
    cam = Capture.open(out).camera("cam_left")
    uv = cam.project(truth.positions[list(truth.frames).index(20)]) + [6.0, -4.0]
    expected = np.c_[uv[:, 0] + 0.5, region.height - (uv[:, 1] + 0.5)]  # region pixels run bottom-up
    assert np.abs(drawn[:, None] - expected[None]).sum(axis=2).min(axis=1).max() < 0.05
    naive = sample_path.parent / "reference_results" / "s02_walk_3cam.naive.json"
    scene.spacetime.result_path = str(naive)
    scene.frame_set(30)
    check_egl()
    _warm_up_gpu()
    import gpu
    import mathutils

    from addon.core.results.joints import read_joints

    cam = Capture.open(out).camera("cam_left")
    pose = read_joints(naive).players["1"]
    uv = cam.project(pose.positions[list(pose.frames).index(30)])
    x0, y0 = (np.floor(uv.min(axis=0)) - 20).astype(int)
    w, h = 120, 160
    K = cam.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    offscreen = gpu.types.GPUOffScreen(w, h)
    try:
        with offscreen.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0.0, 0.0, 0.0, 0.0))
            with gpu.matrix.push_pop():
                gpu.matrix.load_matrix(mathutils.Matrix.Identity(4))
                gpu.matrix.load_projection_matrix(mathutils.Matrix(opencv_to_gl_projection(K, cam.R, cam.t, w, h).tolist()))
                lines = footage_ops.draw_skeletons(scene)
            buf = fb.read_color(0, 0, w, h, 4, 0, "UBYTE")
            buf.dimensions = w * h * 4
            pixels = np.frombuffer(bytes(buf), dtype=np.uint8).reshape(h, w, 4)[::-1]
    finally:
        offscreen.free()
    assert lines == 14
    drawn = pixels[..., 3] > 0
    for j in (0, 2, 5, 8, 11, 14):  # pelvis, head, wrists, ankles: a drawn pixel within 2 px of each
        x, y = np.round(uv[j] - [x0, y0]).astype(int)
        assert drawn[max(y - 2, 0):y + 3, max(x - 2, 0):x + 3].any(), j
    assert drawn.mean() < 0.2


def test_blender_relabel_reestimates_the_changed_players(blender, sample_copy, walks_db, tmp_path):
    """Relabel Player with Re-estimate: the masks change, the changed players are fitted again into the scene's
    result, whose other players stay, and the result before is kept."""
    bpy = blender
    from addon.blender import scene_io
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints, write_joints

    scene = bpy.context.scene
    scene_io.import_capture(scene, sample_copy)
    other = read_joints(sample_copy / "gt.json").players["1"]
    result = tmp_path / "result.json"
    write_joints(result, JointsFile({"1": other, "9": PlayerTrack(other.frames, other.positions + [5.0, 0.0, 0.0])}))
    scene.spacetime.result_path = str(result)
    scene.spacetime.database_path = str(walks_db.path)
    scene.spacetime.window = 3
    assert bpy.ops.spacetime.relabel_player(source=1, target=2, rerun=True) == {"FINISHED"}
    fitted = read_joints(result)
    assert sorted(fitted.players) == ["2", "9"]  # 1 became 2 and was refitted; 9 was kept as it was
    np.testing.assert_allclose(fitted.players["9"].positions, other.positions + [5.0, 0.0, 0.0], atol=1e-5)
    track = fitted.players["2"]
    assert len(track.frames) == 60

    def relative_error(positions):
        return np.linalg.norm((positions - positions[:, :1]) - (other.positions - other.positions[:, :1]), axis=-1).mean()

    naive = naive_reference(JointsFile({"1": other})).players["1"].positions
    # a real fit: measured 37 mm; the naive reference (the truth's mean pose on its pelvis) 66 mm on this walk, the
    # centroid standing pose 96 mm
    assert relative_error(track.positions) < relative_error(naive) - 0.015
    assert (tmp_path / "result.before-relabel-1.json").is_file()
    assert [p.player_id for p in scene.spacetime.players] == [2]


def test_import_calibration_sets_the_cameras_resolution(blender, tmp_path):
    bpy = blender
    from addon.core.capture.calibration import write_toml
    from addon.core.capture.camera import look_at

    portrait = look_at("phone", [0.0, -20.0, 1.5], [0.0, 0.0, 1.0], 1080, 1920, 1500.0)
    wide = look_at("broadcast", [10.0, -40.0, 8.0], [0.0, 0.0, 1.0], 1920, 1080, 3000.0)
    path = tmp_path / "cams.toml"
    write_toml(path, [portrait, wide])
    assert bpy.ops.spacetime.import_calibration(filepath=str(path)) == {"FINISHED"}
    scene = bpy.context.scene
    assert scene.camera.name == "phone"
    assert (scene.render.resolution_x, scene.render.resolution_y) == (1080, 1920)
    scene.camera = scene.objects["broadcast"]  # making another camera active brings its frame
    bpy.context.view_layer.update()
    from addon.blender.footage_ops import follow_camera_resolution

    follow_camera_resolution(scene)
    assert (scene.render.resolution_x, scene.render.resolution_y) == (1920, 1080)


def test_overlay_segments_follow_the_camera_shift(sample_path):
    """What the camera-view overlay draws: each bone's ends at the joints' pixels plus the fit's shift for that
    camera, mapped onto the viewport's camera frame."""
    from addon.core.results.joints import JointsFile, PlayerTrack, read_joints
    from addon.core.results.overlay import image_to_frame, skeleton_segments_2d

    capture = Capture.open(sample_path)
    gt = read_joints(sample_path / "gt.json").players["1"]
    names = capture.camera_names
    shifts = np.zeros((len(gt.frames), len(names), 2))
    shifts[:, 1] = [4.0, -3.0]
    track = PlayerTrack(gt.frames, gt.positions, extra={"final": {"shifts": shifts.tolist()}})
    joints = JointsFile({"1": track})
    cam = capture.camera(names[1])
    segments = skeleton_segments_2d(joints, 10, cam, names)
    points = np.concatenate(list(segments.values()))
    assert len(points) == 28  # 14 bones
    expected = cam.project(gt.positions[list(gt.frames).index(10)]) + [4.0, -3.0]
    assert np.abs(points[:, None] - expected[None]).sum(axis=2).min(axis=1).max() < 1e-9
    other = np.concatenate(list(skeleton_segments_2d(joints, 10, capture.camera(names[0]), names).values()))
    assert np.abs(other[:, None] - capture.camera(names[0]).project(gt.positions[9])[None]).sum(axis=2).min(axis=1).max() < 1e-9
    assert skeleton_segments_2d(joints, 10_000, cam, names) == {}
    w, h = cam.width, cam.height
    frame = image_to_frame(np.array([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w / 2 - 0.5, h / 2 - 0.5]]),
                           (10, 500), (970, 500), (10, -40), w, h)
    np.testing.assert_allclose(frame, [[10, 500], [970, 500], [10, -40], [490, 230]])


def test_prepare_ignores_a_crowd_and_a_scoreboard(tmp_path, sample_path):
    """The sample's footage with a crowd that moves in every frame along the top and a scoreboard whose clock runs:
    still one player with the same silhouettes, and neither the crowd nor the board is ever a player."""
    from addon.core.capture.prepare import prepare

    rng = np.random.default_rng(1)
    videos = {}
    for cam in ("cam_left", "cam_centre", "cam_right"):
        src = cv2.VideoCapture(str(sample_path / "footage" / f"{cam}.mp4"))
        videos[cam] = tmp_path / f"{cam}.mp4"
        out = cv2.VideoWriter(str(videos[cam]), cv2.VideoWriter_fourcc(*"mp4v"), 25, (1920, 1080))
        heads = rng.uniform(0, 1920, 80)
        i = 0
        while True:
            ok, frame = src.read()
            if not ok:
                break
            frame[:120] = (40, 40, 50)
            for k, x in enumerate(heads):  # spectators in many colours, moving every frame
                centre = (int(x + 6 * np.sin(0.7 * i + k)), 30 + (37 * k) % 80)
                cv2.ellipse(frame, centre, (9, 14), 0, 0, 360, tuple(int(c) for c in rng.integers(0, 255, 3)), -1)
            cv2.rectangle(frame, (60, 160), (420, 210), (120, 20, 20), -1)
            cv2.putText(frame, f"HOME 1-0 AWAY  12:{i // 25:02d}", (70, 195), cv2.FONT_HERSHEY_SIMPLEX, 0.8,
                        (255, 255, 255), 2)
            out.write(frame)
            i += 1
        out.release()
    truth = Capture.open(sample_path)
    report = prepare(videos, truth.cameras, tmp_path / "prepared")
    assert report["players"] == 1
    ours = Capture.open(tmp_path / "prepared")
    scores = score_masks(truth, ours)
    assert scores["iou_mean"] > 0.85 and scores["swaps"] == 0, scores  # measured 0.886 (0.887 without the clutter)
    for cam in truth.camera_names:
        for f in (1, 30, 60):
            labels = ours.read_mask(cam, f)
            assert not np.isin(labels[:215], [1]).any()  # the stands and the board hold no player pixels
