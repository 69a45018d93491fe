"""Capture <-> Blender scene: cameras carry the calibration, camera backgrounds carry footage and masks."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import bpy
import mathutils
import numpy as np

from ..core.capture.camera import BlenderCameraParams, Camera, blender_params, camera_from_blender_params
from ..core.capture.format import Capture, Player, frame_name
from ..core.errors import CaptureError

CAMERA_COLLECTION = "Space-Time Pose Cameras"


# --------------------------------------------------------------------------- #
# Cameras
# --------------------------------------------------------------------------- #
def apply_camera(obj: bpy.types.Object, camera: Camera, scene: bpy.types.Scene | None = None) -> None:
    """Make a Blender camera object show exactly what ``camera`` shows.

    The resolution goes on the camera's own settings (cameras may differ) and
    onto the scene when given. Distortion cannot be drawn by a Blender camera;
    it is kept on the camera so that export loses nothing.
    """
    params = blender_params(camera)
    data = obj.data
    data.type = "PERSP"
    data.lens_unit = "MILLIMETERS"
    data.sensor_fit = params.sensor_fit
    data.sensor_width = params.sensor_width
    data.sensor_height = params.sensor_height
    data.lens = params.lens
    data.shift_x = params.shift_x
    data.shift_y = params.shift_y
    props = data.spacetime
    props.capture_name = camera.name
    props.width = camera.width
    props.height = camera.height
    props.pixel_aspect_x = params.pixel_aspect_x
    props.pixel_aspect_y = params.pixel_aspect_y
    props.distortion = [float(v) for v in camera.dist[:5]]
    props.skew = float(camera.K[0, 1])
    obj.rotation_mode = "QUATERNION"
    obj.matrix_world = mathutils.Matrix(params.matrix_world.tolist())
    if scene is not None:
        use_camera_resolution(scene, obj)


def use_camera_resolution(scene: bpy.types.Scene, obj: bpy.types.Object) -> None:
    """Set the scene's render size to the camera's own resolution (Blender has one per scene)."""
    props = obj.data.spacetime
    if props.width and props.height:
        scene.render.resolution_x = props.width
        scene.render.resolution_y = props.height
        scene.render.resolution_percentage = 100
        scene.render.pixel_aspect_x = props.pixel_aspect_x or 1.0
        scene.render.pixel_aspect_y = props.pixel_aspect_y or 1.0


def camera_from_object(obj: bpy.types.Object, scene: bpy.types.Scene) -> Camera:
    """The OpenCV camera of a Blender camera (set up by this add-on or by hand)."""
    if obj.type != "CAMERA":
        raise CaptureError(f"object {obj.name!r} is not a camera")
    data = obj.data
    if data.type != "PERSP":
        raise CaptureError(f"camera {obj.name!r} is {data.type.lower()}, only perspective cameras can be calibrated")
    props = data.spacetime
    width = props.width or scene.render.resolution_x * scene.render.resolution_percentage // 100
    height = props.height or scene.render.resolution_y * scene.render.resolution_percentage // 100
    aspect_x = props.pixel_aspect_x if props.width else scene.render.pixel_aspect_x
    aspect_y = props.pixel_aspect_y if props.width else scene.render.pixel_aspect_y
    lens = data.lens if data.lens_unit == "MILLIMETERS" else data.sensor_width / (2.0 * np.tan(data.angle / 2.0))
    params = BlenderCameraParams(
        lens=lens, sensor_width=data.sensor_width, sensor_height=data.sensor_height, sensor_fit=data.sensor_fit,
        shift_x=data.shift_x, shift_y=data.shift_y, resolution_x=width, resolution_y=height,
        pixel_aspect_x=aspect_x, pixel_aspect_y=aspect_y, matrix_world=np.array(obj.matrix_world),
    )
    name = props.capture_name or obj.name
    camera = camera_from_blender_params(name, params, dist=np.array(props.distortion))
    camera.K[0, 1] = props.skew
    return camera


def blender_projection(obj: bpy.types.Object, scene: bpy.types.Scene) -> np.ndarray:
    """Blender's own 4x4 world-to-clip matrix for a camera at its resolution (for checks)."""
    props = obj.data.spacetime
    width = props.width or scene.render.resolution_x
    height = props.height or scene.render.resolution_y
    depsgraph = bpy.context.evaluated_depsgraph_get()
    proj = obj.calc_matrix_camera(depsgraph, x=width, y=height,
                                  scale_x=props.pixel_aspect_x or scene.render.pixel_aspect_x,
                                  scale_y=props.pixel_aspect_y or scene.render.pixel_aspect_y)
    return np.array(proj) @ np.array(obj.matrix_world.inverted())


def scene_cameras(scene: bpy.types.Scene) -> list[bpy.types.Object]:
    """The scene's capture cameras: those this add-on created or that have a mask folder, else all cameras."""
    cams = [o for o in scene.objects if o.type == "CAMERA"]
    marked = [o for o in cams if o.data.spacetime.capture_name or o.data.spacetime.mask_directory]
    return sorted(marked or cams, key=lambda o: o.name)


def collection(scene: bpy.types.Scene, name: str) -> bpy.types.Collection:
    """The named collection, created and linked under the scene when missing."""
    coll = bpy.data.collections.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def new_camera_object(scene: bpy.types.Scene, camera: Camera) -> bpy.types.Object:
    """A new camera object named after ``camera`` (Blender adds a suffix rather than replace anything)."""
    data = bpy.data.cameras.new(camera.name)
    obj = bpy.data.objects.new(camera.name, data)
    collection(scene, CAMERA_COLLECTION).objects.link(obj)
    apply_camera(obj, camera)
    return obj


def apply_calibration(scene: bpy.types.Scene, cameras: list[Camera]) -> tuple[list[str], list[str]]:
    """Put calibrated cameras onto the scene's cameras of the same name; create the missing ones.

    Returns (updated, created) object names.
    """
    by_name = {}
    for obj in scene.objects:
        if obj.type == "CAMERA":
            by_name.setdefault(obj.data.spacetime.capture_name or obj.name, obj)
            by_name.setdefault(obj.name, obj)
    updated, created = [], []
    for cam in cameras:
        obj = by_name.get(cam.name)
        if obj is None:
            created.append(new_camera_object(scene, cam).name)
        else:
            apply_camera(obj, cam)
            updated.append(obj.name)
    return updated, created


# --------------------------------------------------------------------------- #
# Backgrounds: footage and masks
# --------------------------------------------------------------------------- #
def _image_sequence(path: Path, name: str) -> bpy.types.Image:
    image = bpy.data.images.load(str(path), check_existing=True)
    image.source = "SEQUENCE"
    image.name = name
    return image


def _background_slot(data: bpy.types.Camera, kind: str, datablock) -> bpy.types.CameraBackgroundImage:
    """The background slot showing ``datablock`` (reused on re-import), or a new one."""
    for bg in data.background_images:
        if (bg.source == "MOVIE_CLIP" and bg.clip == datablock) or (bg.source == "IMAGE" and bg.image == datablock):
            return bg
    bg = data.background_images.new()
    bg.alpha = 0.4 if kind == "mask" else 1.0
    bg.display_depth = "FRONT" if kind == "mask" else "BACK"
    if isinstance(datablock, bpy.types.MovieClip):
        bg.source = "MOVIE_CLIP"
        bg.clip = datablock
        bg.use_camera_clip = False
    else:
        bg.source = "IMAGE"
        bg.image = datablock
    return bg


def attach_backgrounds(obj: bpy.types.Object, capture: Capture, show_masks: bool = True) -> None:
    """Footage as the camera's background, frame-synchronised, and its masks over it."""
    data = obj.data
    name = data.spacetime.capture_name or obj.name
    n_frames = len(capture.frames)
    data.show_background_images = True
    kind = capture.footage_kind(name)
    if kind == "video":
        clip = bpy.data.movieclips.load(str(capture.root / "footage" / f"{name}.mp4"), check_existing=True)
        clip.frame_start = capture.frame_start  # video frame 0 is capture frame_start
        _background_slot(data, "footage", clip)
        data.spacetime.footage_path = str(capture.root / "footage" / f"{name}.mp4")
    elif kind == "images":
        first = capture.root / "footage" / name / frame_name(capture.frame_start)
        if first.is_file():
            image = _image_sequence(first, f"{name} footage")
            _sync_sequence(_background_slot(data, "footage", image).image_user, capture.frame_start, n_frames)
            data.spacetime.footage_path = str(capture.root / "footage" / name)
    mask_dir = capture.root / "masks" / name
    data.spacetime.mask_directory = str(mask_dir)
    if show_masks:
        image = _image_sequence(mask_dir / frame_name(capture.frame_start), f"{name} masks")
        _sync_sequence(_background_slot(data, "mask", image).image_user, capture.frame_start, n_frames)


def _sync_sequence(user: bpy.types.ImageUser, frame_start: int, n_frames: int) -> None:
    # Files are numbered by capture frame: with offset frame_start - 1, scene
    # frame f shows file f (Blender shows file frame_offset + (f - start + 1)).
    user.frame_start = frame_start
    user.frame_duration = n_frames
    user.frame_offset = frame_start - 1
    user.use_auto_refresh = True


# --------------------------------------------------------------------------- #
# Whole captures
# --------------------------------------------------------------------------- #
def import_capture(scene: bpy.types.Scene, path: str | os.PathLike, show_masks: bool = True) -> list[bpy.types.Object]:
    """Cameras, footage, masks, frame range, fps and players of a capture folder, onto ``scene``."""
    capture = Capture.open(path)
    try:
        scene.render.fps = max(1, int(round(capture.fps)))
        scene.render.fps_base = scene.render.fps / capture.fps
        scene.frame_start = capture.frame_start
        scene.frame_end = capture.frame_end
        objects = []
        for cam in capture.cameras:
            obj = new_camera_object(scene, cam)
            attach_backgrounds(obj, capture, show_masks)
            objects.append(obj)
        use_camera_resolution(scene, objects[0])
        if scene.camera is None:
            scene.camera = objects[0]
        scene.spacetime.capture_path = str(capture.root)
        sync_players(scene, capture, keep_others=True)
        return objects
    finally:
        capture.close()


def sync_players(scene: bpy.types.Scene, capture: Capture, keep_others: bool = False) -> None:
    """The Players list of the Capture panel after the capture's players (new ones added; ones the capture no
    longer has removed, unless ``keep_others``)."""
    props = scene.spacetime
    ids = {p.id for p in capture.players}
    if not keep_others:
        for i in reversed(range(len(props.players))):
            if props.players[i].player_id not in ids:
                props.players.remove(i)
        props.active_player = min(props.active_player, max(len(props.players) - 1, 0))
    known = {p.player_id for p in props.players}
    for player in capture.players:
        if player.id not in known:
            item = props.players.add()
            item.player_id = player.id
            item.mask_label = player.id
            item.name = player.name
            item.color = _player_colour(player.id)


def _player_colour(pid: int) -> tuple[float, float, float, float]:
    golden = (pid * 0.618034) % 1.0
    import colorsys

    r, g, b = colorsys.hsv_to_rgb(golden, 0.75, 0.95)
    return (r, g, b, 1.0)


def export_capture(scene: bpy.types.Scene, path: str | os.PathLike, cameras: list[bpy.types.Object] | None = None) -> Path:
    """Write the scene's cameras, their mask sequences and footage as a capture folder.

    Masks and footage are copied (renumbered to capture frames). The folder is
    written beside the target and moved into place at the end, so a failure
    leaves no half capture; an existing folder is kept as ``<name>.previous-<time>``.
    """
    target = Path(path)
    cameras = cameras or scene_cameras(scene)
    if not cameras:
        raise CaptureError("the scene has no cameras to export")
    frames = range(scene.frame_start, scene.frame_end + 1)
    fps = scene.render.fps / scene.render.fps_base
    spec_cams = [camera_from_object(o, scene) for o in cameras]
    players = [Player(p.player_id, p.name) for p in scene.spacetime.players]
    staging = target.with_name(f".{target.name}.partial")
    if staging.exists():
        shutil.rmtree(staging)
    try:
        capture = Capture.create(staging, fps, frames.start, frames.stop - 1, spec_cams, players)
        for obj, cam in zip(cameras, spec_cams):
            mask_dir = obj.data.spacetime.mask_directory
            if not mask_dir:
                raise CaptureError(f"camera {obj.name!r} has no mask folder: choose one in the Capture panel")
            _copy_sequence(Path(bpy.path.abspath(mask_dir)), staging / "masks" / cam.name, frames, f"camera {obj.name!r} masks")
            footage = obj.data.spacetime.footage_path
            if footage:
                src = Path(bpy.path.abspath(footage))
                if src.is_file():
                    (staging / "footage").mkdir(exist_ok=True)
                    shutil.copy2(src, staging / "footage" / f"{cam.name}.mp4")
                elif src.is_dir():
                    _copy_sequence(src, staging / "footage" / cam.name, frames, f"camera {obj.name!r} footage")
        Capture.open(staging)  # read back: the exported folder must satisfy the reader
        _replace_folder(staging, target)
        capture.root = target
        return target
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _copy_sequence(src: Path, dst: Path, frames: range, what: str) -> None:
    """Copy ``<frame>.png`` files (6-digit names, or the first number in each name) for every frame."""
    if not src.is_dir():
        raise CaptureError(f"{what}: folder {src} does not exist")
    by_number = {}
    for name in os.listdir(src):
        if name.lower().endswith(".png"):
            digits = "".join(c if c.isdigit() else " " for c in Path(name).stem).split()
            if digits:
                by_number.setdefault(int(digits[-1]), name)
    missing = [f for f in frames if f not in by_number]
    if missing:
        raise CaptureError(f"{what}: {len(missing)} frame(s) missing in {src}, first {missing[0]}")
    dst.mkdir(parents=True, exist_ok=True)
    for f in frames:
        shutil.copy2(src / by_number[f], dst / frame_name(f))


def _replace_folder(staging: Path, target: Path) -> None:
    if target.exists():  # keep the old folder, never delete it
        import time

        backup = target.with_name(f"{target.name}.previous-{time.strftime('%Y%m%d-%H%M%S')}")
        n = 1
        while backup.exists():
            n += 1
            backup = backup.with_name(f"{target.name}.previous-{time.strftime('%Y%m%d-%H%M%S')}-{n}")
        os.replace(target, backup)
    os.replace(staging, target)
