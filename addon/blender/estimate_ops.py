"""Operators of the Estimate, Review and Export sections: fit players, load results onto armatures, export them."""
from __future__ import annotations

import time
from pathlib import Path

import bpy
from bpy.props import EnumProperty, StringProperty

from ..core.errors import SpacetimeError
from . import armature
from .modal import SteppedOperator, reports_errors
from .properties import panel_settings, show_settings


def load_result(scene, path: Path) -> list:
    """Armatures of every player of a result.json (new actions on existing armatures)."""
    from ..core.results.joints import read_joints

    objs = armature.players_from_result(scene, read_joints(path))
    scene.spacetime.result_path = str(path)
    return objs


class SPACETIME_OT_load_result(bpy.types.Operator):
    """Key one armature per player from a result.json (a rerun adds a new action and keeps the old one)"""

    bl_idname = "spacetime.load_result"
    bl_label = "Load Result"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def execute(self, context):
        objs = load_result(context.scene, Path(bpy.path.abspath(self.filepath)))
        self.report({"INFO"}, f"Keyed {len(objs)} player armature(s)")
        return {"FINISHED"}


def weights_of(props):
    """The weight set the Estimate panel shows."""
    from ..core.estimate.tuning import weights_of as weights_of_settings

    return weights_of_settings(panel_settings(props))


def set_weights(props, weights) -> None:
    """Show a weight set's weights on the Estimate panel (every weight of the set, the flow weight too)."""
    show_settings(props, panel_settings(props).with_weights(weights))


class SPACETIME_OT_load_weights(bpy.types.Operator):
    """Set the Estimate panel's weights from a weight set (a weights.json from `addon.cli tune`, the shipped set or
    Table I of the paper)"""

    bl_idname = "spacetime.load_weights"
    bl_label = "Load Weights"
    bl_options = {"REGISTER", "UNDO"}
    filepath: bpy.props.StringProperty(subtype="FILE_PATH")
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})
    preset: bpy.props.EnumProperty(items=[("FILE", "File", "A weights.json"), ("default", "Shipped", "The shipped weights"),
                                          ("paper", "Table I", "The paper's weights")], default="FILE")

    def invoke(self, context, event):
        if self.preset != "FILE":
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def execute(self, context):
        from ..core.estimate.tuning import load_weights

        if self.preset == "FILE" and not self.filepath:
            raise SpacetimeError("choose a weights.json (Estimate panel > Load Weights)")
        weights = load_weights(self.preset if self.preset != "FILE" else bpy.path.abspath(self.filepath))
        set_weights(context.scene.spacetime, weights)
        self.report({"INFO"}, f"weights: {self.preset if self.preset != 'FILE' else self.filepath}")
        return {"FINISHED"}


class SPACETIME_OT_save_weights(bpy.types.Operator):
    """Write the Estimate panel's weights to a weights.json (for `estimate --weights` or another scene)"""

    bl_idname = "spacetime.save_weights"
    bl_label = "Save Weights"
    filepath: bpy.props.StringProperty(subtype="FILE_PATH", default="weights.json")
    filter_glob: bpy.props.StringProperty(default="*.json", options={"HIDDEN"})

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def execute(self, context):
        from ..core.estimate.tuning import save_weights

        if not self.filepath:
            raise SpacetimeError("choose where to write the weights (Estimate panel > Save Weights)")
        path = Path(bpy.path.abspath(self.filepath))
        save_weights(path, weights_of(context.scene.spacetime))
        self.report({"INFO"}, f"wrote {path}")
        return {"FINISHED"}


class SPACETIME_OT_estimate(SteppedOperator, bpy.types.Operator):
    """Fit the players of the scene's capture with the chosen stages, write result.json and key the armatures.

    With a window it runs a stage per timer tick (progress in the status bar, Esc cancels and keeps the players
    already fitted); without one it runs to the end."""

    bl_idname = "spacetime.estimate"
    bl_label = "Run All Stages"
    bl_options = {"REGISTER", "UNDO"}

    stages: EnumProperty(name="Stages", items=[("ALL", "Initial, consistency, optimisation", ""),
                                               ("INITIAL", "Initial only", ""),
                                               ("CONSISTENT", "Initial and consistency", "")], default="ALL")

    def start_steps(self, context):
        from ..core.capture.format import Capture
        from ..core.database.format import PoseDatabase
        from ..core.estimate.pipeline import estimate_steps
        from .database_ops import database_path

        props = context.scene.spacetime
        if not props.capture_path:
            raise SpacetimeError("Choose the capture folder in the Capture panel (or Import Capture) first")
        stages = {"ALL": ("initial", "consistency", "optimise"), "INITIAL": ("initial",),
                  "CONSISTENT": ("initial", "consistency")}[self.stages]
        self._settings = panel_settings(props, stages=stages, players=[p.player_id for p in props.players] or None)
        self._capture = Capture.open(bpy.path.abspath(props.capture_path))
        self._db_path = database_path(context)
        self._out = Path(bpy.path.abspath(props.result_path)) if props.result_path else self._capture.root / "result.json"
        self._results, self._warnings = {}, []
        return estimate_steps(self._capture, PoseDatabase.load(self._db_path), self._settings,
                              warnings=self._warnings, results=self._results)

    def finish_steps(self, context, _value) -> str:
        return f"Fitted {self._write(context)} player(s) into {self._out}"

    def cancel_steps(self, context) -> str:
        return f"Cancelled: kept {self._write(context)} player(s) in {self._out}"

    def _write(self, context) -> int:
        """Write and load the players fitted so far; how many."""
        from ..core.results.joints import write_joints
        from ..core.estimate.pipeline import to_joints_file

        for line in self._warnings:
            self.report({"WARNING"}, line)
        if not self._results:
            if self._warnings:  # every player was tried and none is seen by two cameras
                raise SpacetimeError("No player is seen by two cameras in any frame: nothing to fit (check the "
                                     "capture's masks and the player list in the Players section)")
            return 0
        joints = to_joints_file(self._results, self._settings, self._db_path, time.monotonic() - self._started,
                                self._capture.fps)
        if self._warnings:
            joints.extra["warnings"] = list(self._warnings)
        write_joints(self._out, joints)
        return len(load_result(context.scene, self._out))


class SPACETIME_OT_export_players(bpy.types.Operator):
    """Export every player armature (BVH, FBX or glTF) and the joints JSON into a folder"""

    bl_idname = "spacetime.export_players"
    bl_label = "Export Players"

    directory: StringProperty(subtype="DIR_PATH")
    file_format: EnumProperty(name="Format", items=[("bvh", "BVH", "Y up, CMU bone names"),
                                                   ("bvh-mixamo", "BVH (Mixamo names)", ""),
                                                   ("fbx", "FBX", ""), ("glb", "glTF binary", "")], default="bvh")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def execute(self, context):
        from ..core import atomic
        from ..core.results.joints import check_player_id

        if not self.directory.strip():  # bpy.path.abspath("") is the working directory: never export there silently
            raise SpacetimeError("Choose a folder to export into: the file browser's folder is empty")
        out = Path(bpy.path.abspath(self.directory))
        objs = [o for o in bpy.data.objects if o.type == "ARMATURE" and o.get(armature.PLAYER_PROP)]
        if not objs:
            raise SpacetimeError("No player armatures: run Estimate or Load Result (Estimate panel) first")
        atomic.check_output(out, "Export folder", folder=True)
        for obj in objs:
            check_player_id(str(obj[armature.PLAYER_PROP]), f"armature {obj.name!r}")
        out.mkdir(parents=True, exist_ok=True)
        fmt, naming = (self.file_format.split("-") + ["cmu"])[:2]
        for obj in objs:
            armature.export_armature(obj, out / f"player_{obj[armature.PLAYER_PROP]}.{fmt}", fmt, naming=naming)
        result = context.scene.spacetime.result_path
        source = Path(bpy.path.abspath(result)) if result else None
        if source is not None and source.is_file() and source.resolve() != (out / "result.json").resolve():
            atomic.write_bytes(out / "result.json", source.read_bytes())  # the joints beside the animation files
        self.report({"INFO"}, f"Exported {len(objs)} player(s) to {out}")
        return {"FINISHED"}


class SPACETIME_OT_reoptimise_segment(bpy.types.Operator):
    """Optimise again the segment around the current frame of one player (after a flip fix), from the stored result"""

    bl_idname = "spacetime.reoptimise_segment"
    bl_label = "Re-optimise Segment"
    bl_options = {"REGISTER", "UNDO"}

    player: StringProperty(name="Player", default="1")

    @reports_errors
    def execute(self, context):
        import shutil

        from ..core.results.joints import frame_runs, read_joints
        from ..core.results.edits import resume
        from .database_ops import database_path

        props = context.scene.spacetime
        if not props.result_path or not props.capture_path:
            raise SpacetimeError("The scene needs a capture (Capture panel) and a result: run Estimate or Load Result (Estimate panel) first")
        path = Path(bpy.path.abspath(props.result_path))
        track = read_joints(path).players.get(self.player)
        if track is None:
            raise SpacetimeError(f"{path} has no player {self.player}")
        if not self.player.isdigit():
            raise SpacetimeError(f"player {self.player!r} is not one of a capture's (numbered) players: nothing to "
                                 f"re-optimise it against")
        frame = context.scene.frame_current
        segment = next((track.frames[r] for r in frame_runs(track.frames)
                        if track.frames[r][0] <= frame <= track.frames[r][-1]), None)
        if segment is None:
            raise SpacetimeError(f"player {self.player} is not fitted at frame {frame}")
        settings = panel_settings(props, stages=("optimise",), players=[int(self.player)])
        n = 1
        while (backup := path.with_name(f"{path.stem}.before-reoptimise-{n}{path.suffix}")).exists():
            n += 1
        shutil.copy2(path, backup)
        resume(Path(bpy.path.abspath(props.capture_path)), path, path, database_path(context), settings,
               frames_of={self.player: segment})
        load_result(context.scene, path)
        self.report({"INFO"}, f"Re-optimised player {self.player}, frames {segment[0]}-{segment[-1]} (before: {backup.name})")
        return {"FINISHED"}


class SPACETIME_OT_overlays(bpy.types.Operator):
    """Draw every player's fitted skeleton over each camera's footage at the current frame (images to judge a fit)"""

    bl_idname = "spacetime.overlays"
    bl_label = "Skeleton Overlays"

    @reports_errors
    def execute(self, context):
        import cv2

        from ..core import atomic
        from ..core.capture.format import Capture
        from ..core.results.joints import read_joints
        from ..core.results.overlay import draw_skeleton

        props = context.scene.spacetime
        frame = context.scene.frame_current
        if not props.result_path or not props.capture_path:
            raise SpacetimeError("The scene needs a capture (Capture panel) and a result: run Estimate or Load Result (Estimate panel) first")
        capture = Capture.open(bpy.path.abspath(props.capture_path))
        result_path = Path(bpy.path.abspath(props.result_path))
        result = read_joints(result_path)
        written = []
        for cam in capture.cameras:
            image = capture.read_footage(cam.name, frame)
            if image is None:
                continue
            for pid, track in result.players.items():
                pose = track.at(frame)
                if pose is not None:
                    image = draw_skeleton(image, cam, pose)
            path = result_path.parent / "overlays" / f"{cam.name}_{frame:06d}.png"
            ok, data = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            atomic.write_bytes(path, data.tobytes())
            img = bpy.data.images.load(str(path), check_existing=True)
            img.reload()
            written.append(path)
        if not written:
            self.report({"WARNING"}, "no camera has footage for this frame")
            return {"CANCELLED"}
        self.report({"INFO"}, f"Wrote {len(written)} overlay image(s) in {written[0].parent} (see the Image Editor)")
        return {"FINISHED"}


CLASSES = (SPACETIME_OT_load_result, SPACETIME_OT_load_weights, SPACETIME_OT_save_weights, SPACETIME_OT_estimate, SPACETIME_OT_export_players, SPACETIME_OT_reoptimise_segment,
           SPACETIME_OT_overlays)


class SPACETIME_OT_billboard_preview(bpy.types.Operator):
    """Build articulated billboards on the player armatures, textured from the capture cameras' footage, and show
    the set of the camera nearest to the scene camera (render from a new camera for a free viewpoint)"""

    bl_idname = "spacetime.billboard_preview"
    bl_label = "Billboard Preview"
    bl_options = {"REGISTER", "UNDO"}

    @reports_errors
    def execute(self, context):
        from ..core.capture.format import Capture
        from . import billboard_preview

        scene = context.scene
        if not scene.spacetime.capture_path:
            raise SpacetimeError("The scene needs its capture folder: Import Capture (Capture panel) first")
        created = billboard_preview.build_preview(scene, Capture.open(bpy.path.abspath(scene.spacetime.capture_path)))
        if not created:
            self.report({"WARNING"}, "no billboards: the preview needs player armatures and cameras with footage")
            return {"CANCELLED"}
        nearest = billboard_preview.show_nearest(scene, scene.camera) if scene.camera else None
        self.report({"INFO"}, f"{len(created)} billboard planes; showing {nearest or 'all'}")
        return {"FINISHED"}


CLASSES = CLASSES + (SPACETIME_OT_billboard_preview,)
