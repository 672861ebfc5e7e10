"""Durable output files: atomic writes, checksums and a lock on an output directory.

A file is written to ``NAME.tmp``, flushed to the disk (``fsync``), renamed over ``NAME``
(``os.replace``, atomic on POSIX) and the directory entry synced, so that a reader (or a
rerun after a crash, a SIGKILL or a power cut) sees either the whole old file or the
whole new one, never a part. An ``OSError`` (disk full, directory not writable) becomes
:class:`OutputError` naming the path; the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import pathlib

from .._errors import ConfigError, OutputError

try:
    import fcntl
except ModuleNotFoundError:  # not on Windows: the directory lock is then not taken
    fcntl = None

LOCK_NAME = "sweep.lock"


def output_error(path, err: OSError) -> OutputError:
    """The one-line error of a failed write of ``path``."""
    return OutputError(f"cannot write {path}: {err.strerror or err}")


def make_dir(path) -> pathlib.Path:
    """``mkdir -p path``, an ``OSError`` turned into :class:`OutputError`."""
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise output_error(path, err) from None
    return path


def fsync_dir(path) -> None:
    """Make a rename in directory ``path`` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path, data: bytes) -> str:
    """Write ``data`` to ``path`` atomically and durably; returns its sha256 (hex)."""
    path = pathlib.Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise output_error(path, err) from None
    fsync_dir(path.parent)
    return hashlib.sha256(data).hexdigest()


def sha256_file(path) -> str:
    """The sha256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def directory_lock(directory, what: str = "run"):
    """Hold an exclusive lock on ``directory/LOCK`` for the body (``fcntl.flock``).

    A second holder, in this process or another, is refused at once with a
    :class:`ConfigError` that names the directory and the pid holding it. The kernel
    drops the lock when its holder exits, however it exits (SIGKILL included), so a
    leftover lock file is harmless and stays in place (removing it could let two runs
    lock two different files).
    """
    directory = pathlib.Path(directory)
    path = directory / LOCK_NAME
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise output_error(path, err) from None
    try:
        if fcntl is not None:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
                pid = f" (pid {holder})" if holder.isdigit() else ""
                raise ConfigError(f"{directory} is in use by another {what}{pid}, which holds {path}; "
                                  f"wait for it to finish or use another output directory") from None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, str(os.getpid()).encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the flock

