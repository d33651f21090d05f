"""Atomic file writes: every output of deltaflow (HDF5 logs, index files, reports, checkpoints,
predictions, pictures, simulator outputs, archives) is written to a hidden temporary file beside its
destination, flushed to disk and renamed onto it, so that a killed process or a full disk never
leaves a complete-looking but broken file. Failures of the file system ("disk full", "exists as a
file", "permission denied") are worded here, once, naming the path and the fix.

    with atomic_path(out / "flow.npy") as tmp:   # tmp = out/.flow.npy.tmp-<pid>
        with open(tmp, "wb") as fh:
            np.save(fh, flow)
"""
from __future__ import annotations

import errno
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMP_MARK = ".tmp-"


class OutputError(OSError):
    """An output that cannot be written; the message names the path, the cause and the fix."""


def temp_path_for(path: str | Path) -> Path:
    """Hidden temporary beside ``path`` (a rename within one file system is atomic); the pid keeps
    concurrent writers apart. It has no suffix of its own, so no ``*.h5`` or ``*.npy`` pattern finds it:
    writers that pick a format by the suffix are given the format explicitly."""
    path = Path(path)
    return path.with_name(f".{path.name}{TEMP_MARK}{os.getpid()}")


def suffixed_temp_path(path: str | Path) -> Path:
    """:func:`temp_path_for` with the destination's suffix appended, for writers that choose their format by
    the suffix (matplotlib's animation writers): the pid stays in the name, so concurrent writers stay apart
    and :func:`stale_temporaries` still finds it."""
    path = Path(path)
    return path.with_name(temp_path_for(path).name + path.suffix)


def stale_temporaries(path: str | Path) -> list[Path]:
    """Temporaries of ``path`` left by killed writers (any pid)."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    return sorted(path.parent.glob(f".{path.name}{TEMP_MARK}*"))


def describe_os_error(err: OSError, path: str | Path) -> str:
    """One line naming ``path``, what went wrong and what to do."""
    path = Path(path)
    code = getattr(err, "errno", None)
    if code == errno.ENOSPC:
        return f"cannot write {path}: the disk is full (no space left on {path.parent}); free space or write elsewhere"
    if code == errno.EDQUOT:
        return f"cannot write {path}: disk quota exceeded; free space or write elsewhere"
    if code in (errno.EACCES, errno.EPERM):
        return f"cannot write {path}: permission denied; choose a folder you can write to"
    if code == errno.EROFS:
        return f"cannot write {path}: the file system is read-only; write elsewhere"
    if code == errno.EISDIR or (path.is_dir() and code != errno.ENOTDIR):
        return f"cannot write {path}: it exists as a folder; give a file name"
    if code in (errno.ENOTDIR, errno.EEXIST):
        blocking = next((p for p in [path, *path.parents] if p.exists() and not p.is_dir()), None)
        if blocking is not None and blocking != path:
            return f"cannot write {path}: {blocking} exists as a file, not a folder; remove it or choose another output"
    return f"cannot write {path}: {err.strerror or err}"


def describe_write_failure(err: Exception, path: str | Path) -> str:
    """One line for a writer that reports an OS failure as another exception (torch's zip writer)."""
    if isinstance(err, OSError):
        return describe_os_error(err, path)
    path = Path(path)
    try:
        full = shutil.disk_usage(path.parent).free < 16 << 20
    except OSError:
        full = False
    if full:
        return f"cannot write {path}: the disk is full (no space left on {path.parent}); free space or write elsewhere"
    return f"cannot write {path}: {err}"


def prepare_parent(path: str | Path) -> Path:
    """Create ``path``'s folder (and its parents), or an OutputError saying why not."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(describe_os_error(err, path)) from None
    if path.is_dir():
        raise OutputError(f"cannot write {path}: it exists as a folder; give a file name")
    return path


def prepare_dir(path: str | Path) -> Path:
    """Create the folder ``path`` (and its parents), or an OutputError saying why not."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"cannot use {path} as the output folder: it exists as a file; remove it or choose another")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(describe_os_error(err, path / "x")) from None
    return path


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit(tmp: str | Path, path: str | Path) -> Path:
    """fsync ``tmp`` and rename it onto ``path``."""
    tmp, path = Path(tmp), Path(path)
    try:
        _fsync(tmp)
        os.replace(tmp, path)
    except OSError as err:
        raise OutputError(describe_os_error(err, path)) from None
    return path


def discard(tmp: str | Path) -> None:
    Path(tmp).unlink(missing_ok=True)


@contextmanager
def atomic_path(path: str | Path, writer_errors: tuple[type[Exception], ...] = ()) -> Iterator[Path]:
    """A temporary path to write ``path``'s content to; renamed onto ``path`` when the block ends
    without an exception, deleted otherwise. OS errors inside the block become an OutputError, and so do
    ``writer_errors``: the exception types a writer reports a failed write with (torch's zip writer: a
    RuntimeError on a full disk)."""
    path = prepare_parent(path)
    tmp = temp_path_for(path)
    try:
        try:
            yield tmp
        except OutputError:
            raise
        except OSError as err:
            raise OutputError(describe_os_error(err, path)) from None
        except writer_errors as err:
            raise OutputError(describe_write_failure(err, path)) from None
        commit(tmp, path)
    finally:
        discard(tmp)


def write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)
