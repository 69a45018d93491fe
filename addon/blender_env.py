"""Where a headless bpy keeps its user configuration, and saving without being cut in half by Ctrl-C.

No bpy import here: this runs before bpy is first imported.
"""
from __future__ import annotations

import contextlib
import os
import signal
import tempfile
from pathlib import Path

from .core.quiet import fd_muted


def private_blender_config_folder() -> Path:
    """Where a headless bpy keeps its user configuration: in a repository checkout the folder the Makefile
    exports (``.cache/blender-user``), so that every entry point, test and benchmark shares it; in an installed
    add-on, one folder per user in the temporary folder."""
    repo = Path(__file__).resolve().parent.parent
    if (repo / "Makefile").is_file() and (repo / "database_builder").is_dir():
        return repo / ".cache" / "blender-user"
    user = os.getuid() if hasattr(os, "getuid") else os.environ.get("USERNAME", "user")
    return Path(tempfile.gettempdir()) / f"spacetime-blender-{user}"


def use_private_blender_config() -> None:
    """Point bpy's user configuration at :func:`private_blender_config_folder`, reused by every run; every entry
    point (the command line, the database builder, the benchmarks, the tests) calls this before bpy is imported.

    Left alone, bpy writes into ~/.config/blender (the user's own Blender); a fresh temporary folder per run, as
    before, left one empty folder behind per export. An explicit BLENDER_USER_RESOURCES wins.
    """
    if "BLENDER_USER_RESOURCES" in os.environ:
        return
    path = private_blender_config_folder()
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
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


@contextlib.contextmanager
def blender_chatter_muted():
    """Keep Blender's own report lines ("Info: Saved copy as ...", "Info: Imported ...") out of a command's output.

    Blender prints them through C stdio on file descriptor 1, which Python's redirection does not reach; the
    command prints what it wrote itself. Errors still surface: operators raise RuntimeError.
    """
    import sys

    with fd_muted(sys.stdout):
        yield


def import_bpy():
    """``import bpy`` for a headless command: its own configuration folder, and Ctrl-C held back while Blender
    starts (an interrupt inside its start-up is swallowed there, and the command would go on and exit 0)."""
    use_private_blender_config()
    current = signal.getsignal(signal.SIGINT)
    with interrupts_deferred():
        import bpy
    # Blender's start-up sets its own SIGINT disposition in C, behind Python's back (Python still reports its
    # own handler), and Ctrl-C then kills the process outright, with no cleanup: put Python's back
    signal.signal(signal.SIGINT, current if callable(current) else signal.default_int_handler)
    return bpy


@contextlib.contextmanager
def interrupts_between_steps():
    """Ctrl-C noted, not raised, while Blender runs, and raised at the next ``checkpoint()`` (or at the end).

    An interrupt raised inside an operator is caught by Blender, which cancels the operator and carries on (the
    command would then fail with another message, or not at all); noted here, it stops the command between two
    of Blender's steps, each well under a second.
    """
    hit = []

    def note(_sig, _frame):
        hit.append(True)

    previous = signal.signal(signal.SIGINT, note)

    def checkpoint():
        signal.signal(signal.SIGINT, note)  # again: Blender may have set its own in C meanwhile
        if hit:
            raise KeyboardInterrupt

    try:
        yield checkpoint
    finally:
        signal.signal(signal.SIGINT, previous if callable(previous) else signal.default_int_handler)
    if hit:
        raise KeyboardInterrupt


def blender_layer_call(module: str, function: str, *args):
    """``addon.blender.<module>.<function>(*args)`` in this process: a Dask task of the Blender layer.

    The task names this bpy-free module, so that unpickling it on a worker imports no bpy; bpy is imported here,
    after its private configuration folder is set (a remote worker's environment need not set it). A worker runs
    tasks in a thread of its own, where Python cannot touch signal handlers: no Ctrl-C games here.
    """
    import importlib
    import sys

    if "bpy" not in sys.modules:
        # A LocalCluster's workers are spawned with their parent's sys.path: when the parent had imported bpy, that
        # holds Blender's own script folders (<bpy>/4.5/scripts/modules first), where `import bpy` finds Blender's
        # inner bpy package instead of the module and fails (no _bpy). bpy puts them back as it starts.
        sys.path[:] = [p for p in sys.path if not _in_blender_scripts(Path(p))]
    use_private_blender_config()
    return getattr(importlib.import_module(f"{__package__}.blender.{module}"), function)(*args)


def _in_blender_scripts(path: Path) -> bool:
    """Whether a folder lies in a Blender scripts tree (``.../4.5/scripts/...``, the bundled one or the user's)."""
    import re

    parts = path.parts
    return any(p == "scripts" and k and re.fullmatch(r"\d+\.\d+", parts[k - 1]) for k, p in enumerate(parts))


def import_blender_layer(module: str):
    """A module of the Blender layer (``addon.blender.<module>``) for a headless command, bpy first
    (:func:`import_bpy`), with Ctrl-C noted while they load and raised once they have: an interrupt that lands in an
    import Blender's C code runs is swallowed there, and the command would go on and exit 0."""
    import importlib

    with interrupts_between_steps() as checkpoint:
        import_bpy()
        checkpoint()
        return importlib.import_module(f"{__package__}.blender.{module}")
