"""From footage to a capture inside Blender, fixing identities, and the live skeleton overlay.

* New Capture from Footage: ``core.capture.prepare`` run by :class:`.modal.SteppedOperator` (a few frames per
  timer tick, progress in the status bar, Esc cancels and leaves nothing behind), then the capture is imported.
* Relabel Player: ``core.relabel`` (reassign or merge ids in the masks, with a backup), then optionally a new
  estimate of the players that changed, merged into the scene's result.
* Skeleton overlay: viewport draw handlers that draw the loaded result's skeletons at the current frame: in world
  space, and looking through a capture camera in its image pixels with the camera shift the fit found, so that they
  sit on its footage background while scrubbing.
"""
from __future__ import annotations

import time
from pathlib import Path

import bpy
from bpy.props import BoolProperty, EnumProperty, IntProperty, StringProperty

from ..core.capture.format import MAX_PLAYER_ID
from ..core.errors import SpacetimeError
from . import scene_io
from .modal import SteppedOperator, reports_errors

VIDEO_GLOBS = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mts", ".mpg", ".mpeg")


def videos_in(folder: Path, cameras) -> dict[str, Path]:
    """Each calibrated camera's video in ``folder``, named after the camera (cam_left.mp4, or a cam_left/ folder of
    frames)."""
    videos, missing = {}, []
    for cam in cameras:
        found = [folder / f"{cam.name}{ext}" for ext in VIDEO_GLOBS if (folder / f"{cam.name}{ext}").is_file()]
        if not found and (folder / cam.name).is_dir():
            found = [folder / cam.name]
        if found:
            videos[cam.name] = found[0]
        else:
            missing.append(cam.name)
    if missing and len(videos) < 2:
        raise SpacetimeError(f"{folder}: no video named after the calibration's camera(s) {', '.join(missing)} "
                             f"(expected e.g. {missing[0]}.mp4)")
    return videos


class SPACETIME_OT_capture_from_footage(SteppedOperator, bpy.types.Operator):
    """Segment and track the players in each camera's footage and write a capture folder, then import it
    (Esc cancels; nothing is written until the capture is complete)"""

    bl_idname = "spacetime.capture_from_footage"
    bl_label = "New Capture from Footage"
    bl_options = {"REGISTER"}

    footage_directory: StringProperty(name="Footage folder", subtype="DIR_PATH",
                                      description="Folder with one video per camera, named after the calibration's cameras")
    calibration: StringProperty(name="Calibration", subtype="FILE_PATH",
                                description="Calibration file: .toml, .yml/.yaml/.xml, .qca.txt or capture.json")
    directory: StringProperty(name="Capture folder", subtype="DIR_PATH", description="New capture folder to write")
    segmenter: EnumProperty(name="Segmenter", items=[("pitch", "Pitch", "Broadcast football: grass model, static background"),
                                                     ("person", "Person", "Footage without a pitch (needs mediapipe)")])
    fit_footage: EnumProperty(name="Footage size", items=[("EXACT", "Must match", "Footage must have the calibration's size"),
                                                          ("pad", "Pad", "Repeat the last rows/columns up to the calibration's size"),
                                                          ("crop", "Crop", "Drop rows/columns beyond the calibration's size")])
    frame_start: IntProperty(name="First frame", default=1, min=0, description="Capture frame number of each video's first frame")
    units_to_metres: bpy.props.FloatProperty(name="Units to metres", default=1.0, min=1e-6,
                                             description="Scale of the calibration's translations (0.001: millimetres)")

    def start_steps(self, context):
        from ..core.capture.calibration import read_calibration
        from ..core.capture.prepare import PrepareSettings, prepare_steps

        if not self.calibration or not self.footage_directory or not self.directory:
            raise SpacetimeError("New Capture from Footage needs a footage folder, a calibration file and a capture folder")
        cameras = read_calibration(bpy.path.abspath(self.calibration), self.units_to_metres)
        videos = videos_in(Path(bpy.path.abspath(self.footage_directory)), cameras)
        self._out = Path(bpy.path.abspath(self.directory).rstrip("/\\"))
        settings = PrepareSettings(segmenter=self.segmenter, frame_start=self.frame_start,
                                   fit_footage=None if self.fit_footage == "EXACT" else self.fit_footage)
        self._report = {}
        return prepare_steps(videos, cameras, self._out, settings, self._report)  # it ends once the capture is in place

    def finish_steps(self, context, _value) -> str:
        scene_io.import_capture(context.scene, self._out, show_masks=True)
        return (f"Wrote and imported {self._out}: {self._report.get('players', 0)} player(s), "
                f"{self._report.get('frames', 0)} frames")

    def cancel_steps(self, context) -> str:
        return "Cancelled: no capture was written"  # closing the generator removed its staging folder

    def invoke(self, context, event):
        if context.window is None or bpy.app.background:
            return self.execute(context)
        return context.window_manager.invoke_props_dialog(self, width=460)  # then execute: modal, Esc cancels

    def draw(self, context):
        layout = self.layout
        for name in ("footage_directory", "calibration", "units_to_metres", "directory", "segmenter", "fit_footage",
                     "frame_start"):
            layout.prop(self, name)


class SPACETIME_OT_relabel_player(bpy.types.Operator):
    """Give one player's mask pixels another id (reassign a track, or merge two): the changed masks are backed up
    in the capture's .history folder"""

    bl_idname = "spacetime.relabel_player"
    bl_label = "Relabel Player"
    bl_options = {"REGISTER"}

    source: IntProperty(name="From id", default=2, min=1, max=MAX_PLAYER_ID, description="The id to change")
    target: IntProperty(name="To id", default=1, min=1, max=MAX_PLAYER_ID,
                        description="The id it becomes (an existing id merges)")
    from_current_frame: BoolProperty(name="From this frame on", default=False,
                                     description="Only the current frame and the ones after it (an identity swap)")
    camera: StringProperty(name="Camera", default="", description="Only this capture camera (empty: every camera)")
    rerun: BoolProperty(name="Re-estimate", default=True,
                        description="Fit the changed players again and put them into the scene's result")

    def invoke(self, context, event):
        return context.window_manager.invoke_props_dialog(self)

    @reports_errors
    def execute(self, context):
        from ..core.capture.format import Capture
        from ..core.capture.relabel import relabel

        props = context.scene.spacetime
        if not props.capture_path:
            raise SpacetimeError("Choose the capture folder in the Capture panel (or Import Capture) first")
        capture = Capture.open(bpy.path.abspath(props.capture_path))
        frames = range(max(context.scene.frame_current, capture.frame_start), capture.frame_end + 1) \
            if self.from_current_frame else None
        done = relabel(capture, self.source, self.target, frames, [self.camera] if self.camera else None)
        scene_io.sync_players(context.scene, capture)
        for obj in scene_io.scene_cameras(context.scene):  # the mask backgrounds show the new labels
            for bg in obj.data.background_images:
                if bg.image is not None:
                    bg.image.reload()
        message = f"Relabelled {done['changed']} mask(s): player {self.source} -> {self.target}"
        if self.rerun and props.result_path:
            message += "; " + self._rerun(context, capture, done)
        self.report({"INFO"}, message)
        return {"FINISHED"}

    def _rerun(self, context, capture, done) -> str:
        from ..core.estimate.pipeline import estimate, to_joints_file
        from ..core.database.format import PoseDatabase
        from ..core.estimate.settings import STAGES
        from ..core.capture.relabel import replace_players
        from .database_ops import database_path
        from .estimate_ops import load_result
        from .properties import panel_settings

        props = context.scene.spacetime
        present = {p.id for p in capture.players}
        ids = [pid for pid in done["players"] if pid in present]
        db_path = database_path(context)
        started = time.perf_counter()
        warnings = []
        settings = panel_settings(props, stages=STAGES, players=ids)
        results = estimate(capture, PoseDatabase.load(db_path), settings, warnings=warnings)
        fitted = to_joints_file(results, settings, db_path, time.perf_counter() - started, capture.fps)
        removed = [pid for pid in done["players"] if pid not in present or str(pid) not in results]
        path = Path(bpy.path.abspath(props.result_path))
        replace_players(path, fitted, removed)
        load_result(context.scene, path)
        for line in warnings:
            self.report({"WARNING"}, line)
        return f"re-estimated player(s) {', '.join(map(str, sorted(results)))} into {path.name}"


# --------------------------------------------------------------------------- #
# The live skeleton overlay
# --------------------------------------------------------------------------- #
_overlay = {"handle": None, "pixel_handle": None, "path": None, "stamp": None, "joints": None}


def _result_joints(scene):
    """The scene's result, read again only when the file changes."""
    from ..core.results.joints import read_joints

    path = bpy.path.abspath(scene.spacetime.result_path) if scene.spacetime.result_path else ""
    if not path or not Path(path).is_file():
        return None
    stamp = Path(path).stat().st_mtime_ns
    if _overlay["path"] != path or _overlay["stamp"] != stamp:
        try:
            _overlay["joints"] = read_joints(path)
        except SpacetimeError:
            _overlay["joints"] = None
        _overlay["path"], _overlay["stamp"] = path, stamp
    return _overlay["joints"]


def _draw_lines(segments: dict, width: float) -> int:
    """Coloured line segments {colour (0-255 RGB): (2N, 2 or 3) points} with the current GPU matrices."""
    import gpu
    from gpu_extras.batch import batch_for_shader

    shader = gpu.shader.from_builtin("POLYLINE_UNIFORM_COLOR")  # wide lines (UNIFORM_COLOR's are deprecated)
    gpu.state.depth_test_set("NONE")  # over the footage background and the armatures
    gpu.state.blend_set("ALPHA")
    _x, _y, vw, vh = gpu.state.viewport_get()
    shader.uniform_float("viewportSize", (float(vw), float(vh)))
    shader.uniform_float("lineWidth", width)
    drawn = 0
    for colour, points in segments.items():
        pts = [tuple(p) + (0.0,) * (3 - len(p)) for p in points]
        batch = batch_for_shader(shader, "LINES", {"pos": pts})
        shader.uniform_float("color", (*[c / 255 for c in colour], 1.0))
        batch.draw(shader)
        drawn += len(points) // 2
    gpu.state.blend_set("NONE")
    return drawn


def draw_skeletons(scene, width: float = 2.0) -> int:
    """Draw the result's skeletons at the scene's frame in world space with the current GPU matrices; returns the
    lines drawn."""
    from ..core.results.overlay import skeleton_segments

    joints = _result_joints(scene)
    if joints is None:
        return 0
    return _draw_lines(skeleton_segments(joints, scene.frame_current), width)


def _capture_camera_names(scene) -> list[str] | None:
    """The capture's camera order (the result's camera shifts follow it), read once per capture."""
    from ..core.capture.format import Capture

    path = bpy.path.abspath(scene.spacetime.capture_path) if scene.spacetime.capture_path else ""
    if _overlay.get("capture_path") != path:
        try:
            _overlay["camera_names"] = Capture.open(path, check=False).camera_names if path else None
        except SpacetimeError:
            _overlay["camera_names"] = None
        _overlay["capture_path"] = path
    return _overlay["camera_names"]


def through_capture_camera(scene, rv3d) -> bool:
    """The view looks through the scene camera, which is one of the capture's, and a result is loaded."""
    obj = scene.camera
    if rv3d is None or rv3d.view_perspective != "CAMERA" or obj is None or obj.type != "CAMERA":
        return False
    names = _capture_camera_names(scene)
    return bool(names) and (obj.data.spacetime.capture_name or obj.name) in names and _result_joints(scene) is not None


def camera_view_segments(scene, region, rv3d) -> dict | None:
    """Through a capture camera: the skeletons in region pixels, with the camera shift the fit found for that camera
    (so they sit on the footage as `overlay` draws them). None when the view is not through such a camera."""
    from bpy_extras.view3d_utils import location_3d_to_region_2d

    from ..core.results.overlay import image_to_frame, skeleton_segments_2d

    if not through_capture_camera(scene, rv3d):
        return None
    obj = scene.camera
    names = _capture_camera_names(scene)
    joints = _result_joints(scene)
    camera = scene_io.camera_from_object(obj, scene)
    camera.name = obj.data.spacetime.capture_name or obj.name
    # view_frame: top-right, bottom-right, bottom-left, top-left, in the camera's space
    corners = [location_3d_to_region_2d(region, rv3d, obj.matrix_world @ v) for v in obj.data.view_frame(scene=scene)]
    if any(c is None for c in corners):
        return None
    tr, _br, bl, tl = ([c.x, c.y] for c in corners)
    segments = skeleton_segments_2d(joints, scene.frame_current, camera, names)
    return {colour: image_to_frame(points, tl, tr, bl, camera.width, camera.height) for colour, points in segments.items()}


def _draw_callback():
    scene = bpy.context.scene
    if scene is None or getattr(scene, "spacetime", None) is None or not scene.spacetime.show_overlay:
        return
    if through_capture_camera(scene, bpy.context.region_data):
        return  # drawn in pixels instead, with the camera's shift
    draw_skeletons(scene)


def _draw_pixel_callback():
    scene = bpy.context.scene
    if scene is None or getattr(scene, "spacetime", None) is None or not scene.spacetime.show_overlay:
        return
    segments = camera_view_segments(scene, bpy.context.region, bpy.context.region_data)
    if segments is not None:
        _draw_lines(segments, 2.0)


def overlay_on() -> None:
    if _overlay["handle"] is None:
        _overlay["handle"] = bpy.types.SpaceView3D.draw_handler_add(_draw_callback, (), "WINDOW", "POST_VIEW")
        _overlay["pixel_handle"] = bpy.types.SpaceView3D.draw_handler_add(_draw_pixel_callback, (), "WINDOW", "POST_PIXEL")


def overlay_off() -> None:
    if _overlay["handle"] is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_overlay["handle"], "WINDOW")
        bpy.types.SpaceView3D.draw_handler_remove(_overlay["pixel_handle"], "WINDOW")
        _overlay["handle"] = _overlay["pixel_handle"] = None


@bpy.app.handlers.persistent
def follow_camera_resolution(scene, _depsgraph=None):
    """Blender has one render size per scene: make it the active camera's, so a portrait camera shows its frame."""
    camera = scene.camera
    if camera is None or camera.type != "CAMERA" or getattr(camera.data, "spacetime", None) is None:
        return
    props = camera.data.spacetime
    if props.width and props.height and (scene.render.resolution_x, scene.render.resolution_y) != (props.width, props.height):
        scene_io.use_camera_resolution(scene, camera)


CLASSES = (SPACETIME_OT_capture_from_footage, SPACETIME_OT_relabel_player)


def register_handlers() -> None:
    overlay_on()
    if follow_camera_resolution not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(follow_camera_resolution)


def unregister_handlers() -> None:
    overlay_off()
    if follow_camera_resolution in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(follow_camera_resolution)
