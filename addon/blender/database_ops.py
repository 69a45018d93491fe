"""Operators of the Database section: build a pose database, add fitted poses to one.

Both run the builder's generators through :class:`.modal.SteppedOperator`: with a window a timer renders frames
in slices, the status bar shows progress and ETA, and Esc cancels (finished clips of a build are kept, so building
again continues); without one they run to the end.
"""
from __future__ import annotations

from pathlib import Path

import bpy
from bpy.props import CollectionProperty, StringProperty

from ..core.database.assemble import result_sequences
from ..core.database.build_plan import DEFAULT_CLIPS, BuildConfig
from ..core.database.format import DEFAULT_DATABASE, PoseDatabase
from ..core.errors import SpacetimeError
from . import database_build
from .modal import SteppedOperator


def database_path(context) -> Path:
    chosen = context.scene.spacetime.database_path
    return Path(bpy.path.abspath(chosen)) if chosen else DEFAULT_DATABASE


class _DatabaseSteps(SteppedOperator):
    """The builder's generators report progress and a last line through callbacks."""

    progress_unit = "frames"
    _message = ""

    def on_log(self, line: str) -> None:
        self._message = line

    def finish_steps(self, context, _value) -> str:
        return self._message or "done"

    def cancel_steps(self, context) -> str:
        return f"Cancelled after {self._done} of {self._total} frames; finished clips are kept"


class SPACETIME_OT_build_database(_DatabaseSteps, bpy.types.Operator):
    """Render a pose database from BVH motion capture (the shipped CMU clips when none are chosen) on the template body"""

    bl_idname = "spacetime.build_database"
    bl_label = "Build Pose Database"

    files: CollectionProperty(type=bpy.types.OperatorFileListElement, options={"HIDDEN", "SKIP_SAVE"})
    directory: StringProperty(subtype="DIR_PATH", options={"SKIP_SAVE"})
    filter_glob: StringProperty(default="*.bvh", options={"HIDDEN"})
    choose_files: bpy.props.BoolProperty(name="Choose BVH files", default=False, options={"SKIP_SAVE"},
                                         description="Pick the BVH clips instead of using the shipped CMU clips")

    def invoke(self, context, event):
        if self.choose_files:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def start_steps(self, context):
        chosen = [str(Path(self.directory) / f.name) for f in self.files if f.name]
        config = BuildConfig(clips=chosen or DEFAULT_CLIPS)
        return database_build.build_steps(config, database_path(context), progress=self.on_progress, log=self.on_log)


class SPACETIME_OT_add_poses(_DatabaseSteps, bpy.types.Operator):
    """Add the fitted players of a result.json to the pose database (the paper's hand-added poses; good fits grow it)"""

    bl_idname = "spacetime.add_poses_to_database"
    bl_label = "Add Poses to Database"

    filepath: StringProperty(subtype="FILE_PATH", description="result.json with the fitted players")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    players: StringProperty(name="Players", description="Comma-separated player ids (empty: all)")

    def invoke(self, context, event):
        if not self.filepath:
            context.window_manager.fileselect_add(self)  # Blender calls execute once a file is chosen
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def start_steps(self, context):
        from ..core.database.bvh import file_checksum

        result_path = Path(bpy.path.abspath(self.filepath))
        players = [p.strip() for p in self.players.split(",") if p.strip()] or None
        return database_build.append_steps(database_path(context), result_sequences(result_path, players),
                                           file_checksum(result_path), progress=self.on_progress, log=self.on_log)


_summaries: dict = {}


def database_summary(path: Path) -> str:
    """One line about the database at ``path``, cached per header version (panels redraw often)."""
    header = path / "header.json"
    if not header.is_file():
        return "not built yet"
    key = (str(path), header.stat().st_mtime_ns)
    if key not in _summaries:
        try:
            db = PoseDatabase.load(path, verify=False)
            _summaries[key] = f"{db.n_entries} entries: {db.n_poses} poses x {db.n_views} views, {len(db.clip_n_poses)} clips"
        except SpacetimeError as exc:
            _summaries[key] = f"unusable: {exc}"
    return _summaries[key]


CLASSES = (SPACETIME_OT_build_database, SPACETIME_OT_add_poses)
