"""Atomic writes: a file on disk is either its old version or its complete new one, never half of either.

The matching reader of JSON files, with the user-facing error, lives here too.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # someone else's live process
    return True


def remove_stale_temporaries(path: Path, suffix: str) -> None:
    """Temporaries of ``path`` left by a writer that was killed (SIGKILL, power loss) between write and rename.

    A temporary is named ``.<stem>.<pid>.<random><suffix>``; one whose process is gone is stale. Those of a live
    process (a concurrent writer) are left alone.
    """
    prefix = f".{path.stem}."
    try:
        names = os.listdir(path.parent)
    except OSError:
        return
    for name in names:
        if not (name.startswith(prefix) and name.endswith(suffix)):
            continue
        pid = name[len(prefix):].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            with contextlib.suppress(OSError):
                os.unlink(path.parent / name)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds.

    The temporary keeps the target's extension (writers such as cv2 and Blender's exporters choose the format
    from it), carries the writer's pid so that a later write can tell a killed writer's leftovers (removed) from a
    concurrent one's, and ends with the permissions of a normal new file (mkstemp makes 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = suffix if suffix is not None else path.suffix
    remove_stale_temporaries(path, suffix)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.{os.getpid()}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if os.path.exists(tmp):
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, data, indent: int | None = 1) -> None:
    write_text(path, json.dumps(data, indent=indent) + "\n")


def read_json(path: str | os.PathLike, error: type[Exception], problem: str = "is not valid JSON"):
    """The parsed JSON of ``path``; a file that is not UTF-8 JSON raises ``error`` saying so."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:  # ValueError: JSONDecodeError, or an integer of 4,301+ digits
        raise error(f"{path} {problem}: {exc}") from None
    except RecursionError:
        raise error(f"{path} {problem}: nested too deeply") from None


MAX_NAME_BYTES = 200  # the file system allows 255; the temporary beside it adds a prefix and a random suffix


def check_output(path: str | os.PathLike, what: str, folder: bool = False, protect: str | os.PathLike | None = None) -> Path:
    """Check before any work that ``path`` can be written, and say in one line why not.

    ``folder``: the output is a folder (made if missing), else a file. ``protect``: a capture folder whose own
    metadata, masks and footage must never be overwritten by an output.
    """
    from .errors import SpacetimeError

    if not str(path).strip():
        raise SpacetimeError(f"{what} is empty: give a {'folder' if folder else 'file'} to write")
    path = Path(path)
    if len(path.name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        raise SpacetimeError(f"{what}: the name {path.name[:40]}... is longer than {MAX_NAME_BYTES} bytes")
    if "\x00" in str(path):
        raise SpacetimeError(f"{what}: {path!r} contains a NUL character")
    if path.is_dir() and not folder:
        raise SpacetimeError(f"{what} {path} is a folder: give a file name, for example {path / 'result.json'}")
    if path.exists() and folder and not path.is_dir():
        raise SpacetimeError(f"{what} {path} is a file, not a folder")
    ancestor = path if folder and path.is_dir() else path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise SpacetimeError(f"{what} {path}: {ancestor} is a file, so no folder can be made there")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise SpacetimeError(f"{what} {path}: no permission to write in {ancestor}")
    if protect is not None:
        root = Path(protect).resolve()
        target = path.resolve()
        owned = [root / "capture.json", root / "masks", root / "footage"]
        if any(target == p or p in target.parents for p in owned):
            raise SpacetimeError(f"{what} {path} would overwrite the capture's own files in {root}: write elsewhere")
    return path
