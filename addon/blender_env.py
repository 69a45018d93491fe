"""Where a headless bpy keeps its user configuration, and saving without being cut in half by Ctrl-C.

No bpy import here: this runs before bpy is first imported.
"""
from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from pathlib import Path


def use_private_blender_config() -> None:
    """Point bpy's user configuration at one folder per user, reused by every run.

    Left alone, bpy writes into ~/.config/blender (the user's own Blender); a fresh temporary folder per run, as
    before, left one empty folder behind per export. An explicit BLENDER_USER_RESOURCES wins.
    """
    if "BLENDER_USER_RESOURCES" in os.environ:
        return
    user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    path = Path(tempfile.gettempdir()) / f"spacetime-blender-{user}"
    path.mkdir(mode=0o700, exist_ok=True)
    os.environ["BLENDER_USER_RESOURCES"] = str(path)


@contextlib.contextmanager
def interrupts_deferred():
    """Hold SIGINT back while Blender writes a file: an interrupt inside its writer can crash or hang bpy.

    The interrupt is delivered (as KeyboardInterrupt) as soon as the block ends, so the command still stops, and
    the atomic write around the block then drops the temporary file.
    """
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
