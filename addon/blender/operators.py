"""Operators of the Capture section: import/export captures and calibrations, players, checks."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, FloatProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..core.capture.calibration import read_calibration, write_calibration
from ..core.capture.format import Capture
from ..core.errors import SpacetimeError
from . import scene_io
from .modal import reports_errors


class SPACETIME_OT_import_capture(bpy.types.Operator):
    """Create one camera per capture camera, with its footage and masks as backgrounds"""

    bl_idname = "spacetime.import_capture"
    bl_label = "Import Capture"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH", description="Capture folder holding capture.json")
    show_masks: bpy.props.BoolProperty(name="Show masks", default=True, description="Overlay the mask sequence on each camera")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def execute(self, context):
        objects = scene_io.import_capture(context.scene, bpy.path.abspath(self.directory), self.show_masks)
        self.report({"INFO"}, f"Imported {len(objects)} cameras, frames {context.scene.frame_start}-{context.scene.frame_end}")
        return {"FINISHED"}


class SPACETIME_OT_export_capture(bpy.types.Operator):
    """Write the scene's cameras, masks and footage as a capture folder (what the headless command reads)"""

    bl_idname = "spacetime.export_capture"
    bl_label = "Export Capture"
    bl_options = {"REGISTER"}

    directory: StringProperty(subtype="DIR_PATH", description="Capture folder to write")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def execute(self, context):
        path = scene_io.export_capture(context.scene, bpy.path.abspath(self.directory).rstrip("/\\") or ".")
        self.report({"INFO"}, f"Wrote capture {path}")
        return {"FINISHED"}


class SPACETIME_OT_import_calibration(bpy.types.Operator, ImportHelper):
    """Put a Pose2Sim/anipose TOML, OpenCV YAML/XML or Qualisys .qca.txt calibration onto the scene's cameras
    (matched by name), with each camera's resolution"""

    bl_idname = "spacetime.import_calibration"
    bl_label = "Import Calibration"
    bl_options = {"REGISTER", "UNDO"}

    filter_glob: StringProperty(default="*.toml;*.yml;*.yaml;*.xml;*.json;*.qca.txt", options={"HIDDEN"})
    units_to_metres: FloatProperty(name="Units to metres", default=1.0, min=1e-9,
                                   description="Scale of the file's translations (0.001 for millimetres, as anipose often writes)")

    @reports_errors
    def execute(self, context):
        cameras = read_calibration(self.filepath, self.units_to_metres)
        updated, created = scene_io.apply_calibration(context.scene, cameras)
        scene = context.scene
        if scene.camera is None and (updated or created):
            scene.camera = scene.objects.get((updated + created)[0])
        if scene.camera is not None and scene.camera.type == "CAMERA":
            scene_io.use_camera_resolution(scene, scene.camera)  # the scene's frame is the camera's (portrait too)
        self.report({"INFO"}, f"Calibrated {len(updated)} cameras, created {len(created)}")
        return {"FINISHED"}


class SPACETIME_OT_export_calibration(bpy.types.Operator, ExportHelper):
    """Write the scene's cameras as a Pose2Sim/anipose TOML or an OpenCV YAML/XML calibration"""

    bl_idname = "spacetime.export_calibration"
    bl_label = "Export Calibration"
    bl_options = {"REGISTER"}

    filename_ext = ".toml"
    filter_glob: StringProperty(default="*.toml;*.yml;*.yaml;*.xml", options={"HIDDEN"})
    file_format: EnumProperty(name="Format", items=[("TOML", "Pose2Sim / anipose TOML", ""),
                                                   ("YAML", "OpenCV YAML", ""), ("XML", "OpenCV XML", "")])

    def check(self, context):
        self.filename_ext = {"TOML": ".toml", "YAML": ".yml", "XML": ".xml"}[self.file_format]
        return super().check(context)

    @reports_errors
    def execute(self, context):
        cameras = [scene_io.camera_from_object(o, context.scene) for o in scene_io.scene_cameras(context.scene)]
        if not cameras:
            raise SpacetimeError("The scene has no cameras: Import Capture or Import Calibration (Capture panel) first")
        write_calibration(self.filepath, cameras)
        self.report({"INFO"}, f"Wrote {len(cameras)} cameras to {self.filepath}")
        return {"FINISHED"}


class SPACETIME_OT_check_capture(bpy.types.Operator):
    """Read every mask of the capture folder and check sizes, frames and players"""

    bl_idname = "spacetime.check_capture"
    bl_label = "Check Capture"

    @reports_errors
    def execute(self, context):
        path = bpy.path.abspath(context.scene.spacetime.capture_path)
        wm = context.window_manager
        capture = Capture.open(path)
        wm.progress_begin(0, len(capture.frames) * len(capture.cameras))
        try:
            seen = capture.validate(progress=lambda done, _total: wm.progress_update(done))
        finally:
            wm.progress_end()
        summary = ", ".join(f"player {pid}: {n} camera-frames" for pid, n in seen.items())
        self.report({"INFO"}, f"Capture OK: {len(capture.cameras)} cameras, {len(capture.frames)} frames; {summary}")
        return {"FINISHED"}


class SPACETIME_OT_player_add(bpy.types.Operator):
    """Add a player to the scene's player list"""

    bl_idname = "spacetime.player_add"
    bl_label = "Add Player"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        props = context.scene.spacetime
        next_id = max((p.player_id for p in props.players), default=0) + 1
        item = props.players.add()
        item.player_id = item.mask_label = next_id
        item.name = f"player_{next_id}"
        item.color = scene_io._player_colour(next_id)
        props.active_player = len(props.players) - 1
        return {"FINISHED"}


class SPACETIME_OT_player_remove(bpy.types.Operator):
    """Remove the active player from the list (its fitted armature stays)"""

    bl_idname = "spacetime.player_remove"
    bl_label = "Remove Player"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        props = context.scene.spacetime
        return 0 <= props.active_player < len(props.players)

    def execute(self, context):
        props = context.scene.spacetime
        props.players.remove(props.active_player)
        props.active_player = min(props.active_player, len(props.players) - 1)
        return {"FINISHED"}


CLASSES = (
    SPACETIME_OT_import_capture, SPACETIME_OT_export_capture,
    SPACETIME_OT_import_calibration, SPACETIME_OT_export_calibration,
    SPACETIME_OT_check_capture, SPACETIME_OT_player_add, SPACETIME_OT_player_remove,
)


class SPACETIME_OT_flip_limbs(bpy.types.Operator):
    """Swap a player's left and right arms or legs from the current frame to the end of its segment (the one-click fix)"""

    bl_idname = "spacetime.flip_limbs"
    bl_label = "Flip Limbs From Here On"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", description="result.json to fix (the file before the fix is kept "
                                                               "beside it); empty: the scene's result (Result panel)")
    player: StringProperty(name="Player", default="", description="Player id; empty: the active armature's player")
    frame: bpy.props.IntProperty(name="Frame", default=-1, description="First frame to flip (-1: the scene's current frame)")
    limbs: EnumProperty(name="Limbs", items=[("ARMS", "Arms", ""), ("LEGS", "Legs", ""), ("BOTH", "Arms and legs", "")],
                        default="LEGS")

    def _target(self, context):
        """(result path, player id) from the operator's settings or, where empty, the scene's result and the active
        armature, as the other operators do."""
        from pathlib import Path

        from . import armature

        path = self.filepath or context.scene.spacetime.result_path
        if not path:
            raise SpacetimeError("No result to fix: run Estimate or Load Result (Estimate panel) first")
        player = self.player
        if not player:
            active = context.active_object
            if active is None or armature.PLAYER_PROP not in active:
                raise SpacetimeError("Select a player's armature in the viewport (or set Player) to flip its limbs")
            player = str(active[armature.PLAYER_PROP])
        return Path(bpy.path.abspath(path)), player

    @reports_errors
    def execute(self, context):
        from ..core.results.edits import flip_in_result

        frame = context.scene.frame_current if self.frame < 0 else self.frame
        path, player = self._target(context)
        backup = flip_in_result(path, player, frame,
                                arms=self.limbs in ("ARMS", "BOTH"), legs=self.limbs in ("LEGS", "BOTH"))
        from . import armature
        from ..core.results.joints import read_joints

        if armature.find_armature(player) is not None:  # re-key it: a new action, the old one kept
            fixed = read_joints(path)
            armature.players_from_result(context.scene, type(fixed)({player: fixed.players[player]}))
        self.report({"INFO"}, f"Flipped {self.limbs.lower()} of player {player} from frame {frame} (before: {backup.name})")
        return {"FINISHED"}


CLASSES = CLASSES + (SPACETIME_OT_flip_limbs,)
