"""Progress of long jobs, shared by the command line, the database builder, the benchmark and the operators.

A terminal gets one line that redraws itself (a bar, the count and an ETA). Anything else (a log file, CI, a
pipe) gets a plain line now and then: at most one every ``log_every`` seconds and at the end, so a long build
writes a few dozen short lines instead of one line of thousands of carriage returns.
"""
from __future__ import annotations

import sys
import time


class TextProgress:
    """Progress with ETA on a stream (stderr by default); call it with (done, total)."""

    def __init__(self, label: str, stream=None, log_every: float = 10.0):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.start = time.monotonic()
        self._last = 0.0
        self.log_every = log_every
        isatty = getattr(self.stream, "isatty", None)
        self.interactive = bool(isatty and isatty())

    def __call__(self, done: int, total: int, note: str = "") -> None:
        """``note`` says what is being done now (e.g. which player and stage)."""
        now = time.monotonic()
        finished = done >= total
        if not finished and now - self._last < (0.2 if self.interactive else self.log_every):
            return
        self._last = now
        frac = done / total if total else 1.0
        elapsed = now - self.start
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        if self.interactive:
            bar = "#" * int(frac * 30)
            end = "\n" if finished else ""
            tail = f" {note[:40]:<40}" if note else ""
            self.stream.write(f"\r{self.label} [{bar:<30}] {done}/{total} {elapsed:5.1f}s ETA {eta:5.1f}s{tail}{end}")
        else:
            self.stream.write(f"{self.label}: {done}/{total} ({100 * frac:.0f} %), {elapsed:.0f} s"
                              + ("" if finished else f", about {eta:.0f} s left") + (f"; {note}" if note else "") + "\n")
        self.stream.flush()
