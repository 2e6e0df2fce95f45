"""Atomic, verified file writes: write beside the target, check what landed, then rename.

A write goes to a temporary file in the target's folder, is flushed to disk (`fsync`), and is
read back and checked (non-empty, and whatever the caller's `verify` asks) before it is renamed
over the target. Any failure (a full disk, a short write, an interrupt) removes the temporary
file, leaves an existing target untouched, and raises `OSError` naming the target.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


def _fsync(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # pragma: no cover - folders that cannot be opened (some platforms)
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems without directory fsync
        pass
    finally:
        os.close(fd)


def _naming(path: Path, e: Exception) -> OSError:
    """An `OSError` that names the final `path` (not the temporary file) and the cause."""
    if isinstance(e, OSError) and e.errno is not None:
        return OSError(e.errno, f"cannot write {str(path)!r}: {e.strerror}")
    return OSError(f"cannot write {str(path)!r}: {e}")


@contextlib.contextmanager
def atomic_path(path, verify=None):
    """Yield a temporary path beside `path` (same suffix) for the caller to write.

    On leaving the block the temporary file is flushed to disk, must be non-empty and pass
    `verify(tmp)` (a callable that raises `OSError` or `ValueError` on a bad file), and only then
    is renamed over `path`. On any failure the temporary file is removed and `path` is left as it
    was; `OSError`s (from the block, the checks or the rename) are raised naming `path`.
    """
    path = Path(os.fspath(path))
    parent = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=parent)
    except OSError as e:
        raise _naming(path, e) from e
    os.close(fd)
    try:
        try:
            yield tmp
        except OSError as e:
            raise _naming(path, e) from e
        try:
            _fsync(tmp)
            if os.path.getsize(tmp) == 0:
                raise OSError("nothing was written (0 bytes; is the disk full?)")
            if verify is not None:
                verify(tmp)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        except (OSError, ValueError) as e:
            raise _naming(path, e) from e
        _fsync_dir(parent)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _can_create(folder: Path) -> bool:
    """Whether a file can be created in `folder` (an unnamed scratch file, removed at once;
    permission bits alone do not tell for root or read-only mounts)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def check_output_dir(path) -> Path:
    """Raise `ValueError` unless the folder that would hold `path` exists and is writable,
    and `path` itself is not a folder. Returns `path` as a `Path`."""
    path = Path(os.fspath(path))
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise ValueError(f"output directory {str(parent)!r} is a file, not a directory")
    if not parent.is_dir():
        raise ValueError(f"output directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK) or not _can_create(parent):
        raise ValueError(f"output directory {str(parent)!r} is not writable")
    if path.is_dir():
        raise ValueError(f"output path {str(path)!r} is a directory")
    return path


def check_output_folder(path) -> Path:
    """Raise `ValueError` unless `path` is a writable folder, or one that can be created
    (its nearest existing ancestor is a writable folder). Creates nothing; returns a `Path`."""
    path = Path(os.fspath(path))
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"output folder {str(path)!r} is a file, not a folder")
        if not os.access(path, os.W_OK | os.X_OK) or not _can_create(path):
            raise ValueError(f"output folder {str(path)!r} is not writable")
        return path
    ancestor = path.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ValueError(f"cannot create output folder {str(path)!r}: {str(ancestor)!r} is a file")
    if not os.access(ancestor, os.W_OK | os.X_OK) or not _can_create(ancestor):
        raise ValueError(f"cannot create output folder {str(path)!r}: {str(ancestor)!r} is not writable")
    return path


def write_bytes(path, data: bytes) -> None:
    """Write `data` to `path` atomically; the bytes on disk are read back and compared."""
    data = bytes(data)
    if not data:
        raise ValueError(f"refusing to write an empty file to {str(path)!r}")

    def verify(tmp):
        with open(tmp, "rb") as f:
            if f.read() != data:
                raise OSError("the bytes read back differ from those written")

    with atomic_path(path, verify) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()


def write_json(path, data, *, indent: int = 2) -> None:
    """Write `data` as JSON to `path` atomically; the file is read back and parsed first."""
    text = json.dumps(data, indent=indent) + "\n"
    encoded = text.encode("utf-8")

    def verify(tmp):
        with open(tmp, "rb") as f:
            raw = f.read()
        if raw != encoded:
            raise OSError("the JSON read back differs from what was written")
        json.loads(raw)

    with atomic_path(path, verify) as tmp, open(tmp, "wb") as f:
        f.write(encoded)
        f.flush()
