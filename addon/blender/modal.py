"""What every operator shares: errors reported in one line, and one runner for work that is a generator.

Building a database, preparing footage and the estimate are generators that yield as they go. With a window,
:class:`SteppedOperator` runs theirs modal: a timer advances it in slices of about a tenth of a second, the status
bar shows its progress and ETA, and Esc closes it (its ``finally`` blocks clean up). Without a window
(``blender -b``, the bpy module) it runs to the end in ``execute``.
"""
from __future__ import annotations

import functools
import math
import time

import bpy

from ..core.errors import SpacetimeError

SLICE_SECONDS = 0.1  # work per timer tick: Blender stays responsive, the overhead of a tick stays small
TIMER_SECONDS = 0.01


def error_text(exc: Exception) -> str:
    """One line for an error a user can act on (a SpacetimeError, or an OSError: what the system said, and where)."""
    if isinstance(exc, OSError) and not isinstance(exc, SpacetimeError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return f"{where}{exc.strerror or exc}"
    return str(exc)


def reports_errors(method):
    """An operator's ``execute``, ``invoke`` or ``modal`` whose SpacetimeError or OSError becomes one ERROR report
    and ``{"CANCELLED"}``."""

    def guarded(self, context, *event):
        try:
            return method(self, context, *event)
        except (SpacetimeError, OSError) as exc:
            self.report({"ERROR"}, error_text(exc))
            return {"CANCELLED"}

    # Blender checks the number of arguments of an operator's functions: (self, context) or (self, context, event)
    if method.__code__.co_argcount == 2:
        def run(self, context):
            return guarded(self, context)
    else:
        def run(self, context, event):
            return guarded(self, context, event)
    return functools.wraps(method)(run)


class SteppedOperator:
    """Mixin for an operator whose work is a generator.

    Subclasses define ``start_steps(context)``, which checks the input (raising SpacetimeError) and returns the
    generator, and ``finish_steps(context, value)``, which gets the generator's return value once it has ended and
    returns the report. ``cancel_steps(context)`` returns the report after Esc. The generator yields None,
    (done, total) or (done, total, note); one that reports through a callback can call ``on_progress`` instead.
    """

    progress_unit = ""  # what ``done`` counts, for the status bar ("frames")
    _steps = None
    _timer = None
    _value = None
    _done = 0
    _total = 0
    _note = ""
    _started = 0.0

    def start_steps(self, context):
        raise NotImplementedError

    def finish_steps(self, context, value) -> str:
        raise NotImplementedError

    def cancel_steps(self, context) -> str:
        return f"Cancelled after {self._done} of {self._total} {self.progress_unit}".rstrip()

    def on_progress(self, done: int, total: int, note: str = "") -> None:
        self._done, self._total, self._note = done, total, note

    @reports_errors
    def execute(self, context):
        self._steps = self.start_steps(context)
        self._started = time.monotonic()
        if context.window is None or bpy.app.background:
            self._advance(math.inf)
            self.report({"INFO"}, self.finish_steps(context, self._value))
            return {"FINISHED"}
        wm = context.window_manager
        self._timer = wm.event_timer_add(TIMER_SECONDS, window=context.window)
        wm.progress_begin(0, 1000)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    @reports_errors
    def modal(self, context, event):
        if event.type == "ESC":
            self._steps.close()
            self._end(context)
            self.report({"WARNING"}, self.cancel_steps(context))
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            finished = self._advance(time.monotonic() + SLICE_SECONDS)
        except BaseException:
            self._end(context)
            raise
        if finished:
            self._end(context)
            self.report({"INFO"}, self.finish_steps(context, self._value))
            return {"FINISHED"}
        if self._total:
            elapsed = time.monotonic() - self._started
            eta = elapsed * (self._total - self._done) / max(self._done, 1)
            context.window_manager.progress_update(int(1000 * self._done / self._total))
            unit = f" {self.progress_unit}" if self.progress_unit else ""
            note = f", {self._note}" if self._note else ""
            context.workspace.status_text_set(f"{self.bl_label}: {self._done}/{self._total}{unit}{note}, "
                                              f"ETA {eta:.0f} s (Esc cancels)")
        return {"RUNNING_MODAL"}

    def _advance(self, deadline: float) -> bool:
        """Run steps until ``deadline`` (at least one); True once the generator has ended (its value kept)."""
        try:
            while True:
                progress = next(self._steps)
                if progress:
                    self.on_progress(*progress)
                if time.monotonic() >= deadline:
                    return False
        except StopIteration as end:
            self._value = end.value
            return True

    def _end(self, context) -> None:
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
