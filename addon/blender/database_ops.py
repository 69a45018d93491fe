"""Operators of the Database section: build a pose database, add fitted poses to one.

Both run the builder's generators. With a window they are modal: a timer
renders frames in slices of about a tenth of a second, the status bar shows
progress and ETA, and Esc cancels (finished clips of a build are kept, so
building again continues). Without a window (``blender -b``, the bpy module)
they run to the end in ``execute``.
"""
from __future__ import annotations

import time
from pathlib import Path

import bpy
from bpy.props import CollectionProperty, StringProperty

from ..core.database.format import PoseDatabase
from ..core.errors import SpacetimeError
from . import database_build

SLICE_SECONDS = 0.1


def database_path(context) -> Path:
    chosen = context.scene.spacetime.database_path
    return Path(bpy.path.abspath(chosen)) if chosen else database_build.default_database_path()


class _SteppedOperator:
    """Runs ``self.make_steps(context)`` (a generator calling ``self.on_progress``) modal or to the end."""

    _steps = None
    _timer = None
    _done = 0
    _total = 0
    _started = 0.0
    _message = ""

    def on_progress(self, done: int, total: int) -> None:
        self._done, self._total = done, total

    def on_log(self, line: str) -> None:
        self._message = line

    def execute(self, context):
        if context.window is not None and not bpy.app.background:
            return self._start_modal(context)
        try:
            database_build.run_to_end(self.make_steps(context))
        except SpacetimeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self.report({"INFO"}, self._message or "done")
        return {"FINISHED"}

    def _start_modal(self, context):
        try:
            self._steps = self.make_steps(context)
        except SpacetimeError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.01, window=context.window)
        self._started = time.monotonic()
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type == "ESC":
            self._steps.close()  # the generators' finally blocks free Blender objects and keep finished chunks
            return self._finish(context, {"WARNING"}, f"Cancelled after {self._done} of {self._total} frames; "
                                                      "finished clips are kept", {"CANCELLED"})
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        deadline = time.monotonic() + SLICE_SECONDS
        try:
            while time.monotonic() < deadline:
                next(self._steps)
        except StopIteration:
            return self._finish(context, {"INFO"}, self._message or "done", {"FINISHED"})
        except SpacetimeError as exc:
            return self._finish(context, {"ERROR"}, str(exc), {"CANCELLED"})
        if self._total:
            elapsed = time.monotonic() - self._started
            eta = elapsed * (self._total - self._done) / max(self._done, 1)
            context.window_manager.progress_update(int(1000 * self._done / self._total))
            context.workspace.status_text_set(f"{self.bl_label}: {self._done}/{self._total} frames, ETA {eta:.0f} s (Esc cancels)")
        return {"RUNNING_MODAL"}

    def _finish(self, context, level, message, result):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        self.report(level, message)
        return result


class SPACETIME_OT_build_database(_SteppedOperator, bpy.types.Operator):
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

    def make_steps(self, context):
        chosen = [str(Path(self.directory) / f.name) for f in self.files if f.name]
        config = database_build.BuildConfig(clips=chosen or database_build.DEFAULT_CLIPS)
        return database_build.build_steps(config, database_path(context), progress=self.on_progress, log=self.on_log)


class SPACETIME_OT_add_poses(_SteppedOperator, bpy.types.Operator):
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

    def make_steps(self, context):
        from ..core.database.bvh import file_checksum

        result_path = Path(bpy.path.abspath(self.filepath))
        players = [p.strip() for p in self.players.split(",") if p.strip()] or None
        return database_build.append_steps(database_path(context), database_build.result_sequences(result_path, players),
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
