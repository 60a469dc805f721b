"""A full disk named: whether a file system is full, and a write that failed for want of space
turned into one error naming the path."""

from __future__ import annotations

import contextlib
import errno
import os
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from .scratch import SCRATCH_NAME

# A write that fails for want of space fills its file system to the last block (the kernel
# writes what fits first), so less than this left after a failure means the disk is full.
FULL_DISK_BYTES = 1 << 20


def full_disk(paths: Iterable[str | Path | None]) -> Path | None:
    """The first of ``paths`` (None entries skipped) on a file system that is full, or None.

    Full: less free space than :data:`FULL_DISK_BYTES`, or than a hundredth of a smaller file
    system. A path that does not exist is taken by its nearest existing folder.
    """
    for path in paths:
        if path is None:
            continue
        probe = Path(path)
        while not probe.exists() and probe.parent != probe:
            probe = probe.parent
        try:
            stat = os.statvfs(probe)
        except OSError:
            continue
        # Root may write into the blocks a file system reserves for it (ext4: 5 %).
        free = (stat.f_bfree if _is_root() else stat.f_bavail) * stat.f_frsize
        if free < min(FULL_DISK_BYTES, stat.f_blocks * stat.f_frsize / 100):
            return Path(path)
    return None


def _is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


_SQLITE_FULL = 13


@contextlib.contextmanager
def full_disk_named(folder: Path) -> Iterator[None]:
    """Turn a failed write for want of space in the block into ``OSError(ENOSPC)`` naming the
    path: Python's own writes name none, a copy names its source first, SQLite says "database
    or disk is full". The path is the file written when known (``folder`` for a file in its
    scratch folder), else the first full one of ``folder`` and the system's temporary folder,
    else ``folder``."""
    try:
        yield
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        path = exc.filename2 or exc.filename or _full_or(folder)
        # A private copy in the run's scratch folder is no path the user knows.
        scratch = os.path.abspath(folder / SCRATCH_NAME)
        if os.path.abspath(path).startswith(scratch + os.sep):
            path = folder
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from exc
    except sqlite3.Error as exc:
        full = getattr(exc, "sqlite_errorcode", None) == _SQLITE_FULL or "disk is full" in str(exc)
        if not full:
            raise
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(_full_or(folder))) from exc


def _full_or(folder: Path) -> Path:
    return full_disk([folder, tempfile.gettempdir()]) or folder
