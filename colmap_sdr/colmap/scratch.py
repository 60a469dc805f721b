"""Where private copies of a user's database go, and how they are made.

The user's database is never written (pycolmap's ``Database.open`` creates missing tables and
migrates old schemas in place), so every stage that opens it works on a private copy in a
temporary folder. That folder is the system's, or, while a run holds an output folder, one
inside it (:func:`scratch_folder_in`): a run killed with SIGKILL then leaves its copies where
the next run into that folder sweeps them, not in /tmp. A child process takes its parent's
scratch folder (:func:`scratch_folder_at`). What is only read goes through an SQLite
connection that cannot change the file (:func:`read_only_uri`).
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "SCRATCH_NAME", "copy_database", "current_scratch_folder", "scratch_directory",
    "scratch_folder_at", "scratch_folder_in",
]

# The current scratch folder, None for the system's temporary folder.
_SCRATCH: contextvars.ContextVar[Path | None] = contextvars.ContextVar("scratch", default=None)
SCRATCH_NAME = ".colmap-sdr-tmp"


@contextlib.contextmanager
def scratch_folder_in(folder: Path) -> Iterator[Path]:
    """Put this block's private copies in ``folder/.colmap-sdr-tmp`` (emptied first: what is
    there was left by a run that was killed); removed at the end."""
    scratch = folder / SCRATCH_NAME
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir(parents=True)
    try:
        with scratch_folder_at(scratch):
            yield scratch
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


@contextlib.contextmanager
def scratch_folder_at(scratch: Path | None) -> Iterator[None]:
    """Put this block's private copies in the existing folder ``scratch`` (None: the system's
    temporary folder); a child process takes its parent's scratch folder this way."""
    token = _SCRATCH.set(scratch)
    try:
        yield
    finally:
        _SCRATCH.reset(token)


def current_scratch_folder() -> Path | None:
    """The scratch folder private copies go to now (None: the system's temporary folder)."""
    return _SCRATCH.get()


def scratch_directory(prefix: str) -> tempfile.TemporaryDirectory:
    """A temporary folder for a private copy, inside the current scratch folder if any."""
    return tempfile.TemporaryDirectory(prefix=prefix, dir=_SCRATCH.get())


def copy_database(path: Path, folder: Path) -> Path:
    """Copy the database and its write-ahead log (if any) into ``folder``."""
    target = folder / path.name
    shutil.copyfile(path, target)
    for suffix in ("-wal", "-shm"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            shutil.copyfile(side, folder / side.name)
    return target


def read_only_uri(database_path: Path) -> str:
    """The SQLite URI that reads ``database_path`` without changing it in any way.

    A write-ahead-log database without its -wal/-shm files is open nowhere, and even a
    read-only connection would create them: it is read as immutable. Otherwise a read-only
    connection creates nothing and meets the lock of any writer.
    """
    path = Path(database_path)
    with path.open("rb") as file:
        header = file.read(100)
    wal_mode = len(header) == 100 and header[18] == 2
    sidecars = any(os.path.lexists(path.with_name(path.name + s)) for s in ("-wal", "-shm"))
    mode = "immutable=1" if wal_mode and not sidecars else "mode=ro"
    return f"{path.resolve().as_uri()}?{mode}"  # as_uri escapes ? and # in the path
