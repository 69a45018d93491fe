"""Silencing what C libraries print at start-up (bpy, MediaPipe's absl and TensorFlow Lite), which Python's
``contextlib.redirect_stdout`` cannot reach: they write to the file descriptor, not to ``sys.stdout``."""
from __future__ import annotations

import contextlib
import os


@contextlib.contextmanager
def fd_muted(stream):
    """Send what C code writes to ``stream``'s file descriptor to /dev/null for a while (library start-up chatter)."""
    try:
        fd = stream.fileno()
    except (AttributeError, OSError, ValueError):  # no real file behind it (an embedded interpreter): nothing to mute
        yield
        return
    stream.flush()
    saved = os.dup(fd)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        stream.flush()
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)
