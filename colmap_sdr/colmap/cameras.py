"""The cameras of a COLMAP database checked before any work: every camera an image uses must
map a pixel to a ray.

A camera with a NaN or zero focal length turns every keypoint of its images into NaN (or
divides by zero), and its images would then be left out as if they had no verified pair; it is
named instead, with the images that use it.
"""

from __future__ import annotations

import contextlib
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap

__all__ = ["check_cameras"]


def check_cameras(database_path: str | Path) -> None:
    """Refuse a camera of the database's images whose parameters cannot map a pixel to a ray:
    a non-finite parameter, a focal length that is not positive, or no image size.

    Read without writing the database (an SQLite read-only connection).

    Raises
    ------
    ValueError
        One sentence naming the camera, its bad parameter and the images that use it.
    """
    path = Path(database_path)
    with path.open("rb") as file:
        wal_mode = file.read(100)[18:19] == b"\x02"
    sidecars = any(path.with_name(path.name + s).exists() for s in ("-wal", "-shm"))
    # As check_database: a write-ahead-log database without its side files is read as
    # immutable, since a read-only connection would create them.
    uri = f"file:{path.resolve()}?" + ("immutable=1" if wal_mode and not sidecars else "mode=ro")
    with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=10.0)) as connection:
        cameras = connection.execute(
            "SELECT camera_id, model, width, height, params FROM cameras").fetchall()
        users: dict[int, list[str]] = {}
        for name, camera_id in connection.execute(
                "SELECT name, camera_id FROM images ORDER BY name"):
            users.setdefault(int(camera_id), []).append(str(name))
    for camera_id, model, width, height, blob in cameras:
        if int(camera_id) not in users:
            continue
        problem = _camera_problem(int(model), int(width), int(height), blob)
        if problem:
            names = users[int(camera_id)]
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise ValueError(
                f"camera {camera_id} of {path} (used by {len(names)} image"
                f"{'s' if len(names) > 1 else ''}: {shown}) has {problem}; fix its parameters "
                "in the database (a focal length must be finite and positive)")


def _camera_problem(model: int, width: int, height: int, blob: bytes | None) -> str:
    """What makes a camera row unusable ("" when nothing does)."""
    params = np.frombuffer(blob or b"", dtype=np.float64)
    try:
        focal = pycolmap.Camera(model=pycolmap.CameraModelId(model), width=max(width, 1),
                                height=max(height, 1), params=params).focal_length_idxs()
    except (ValueError, TypeError, RuntimeError):
        focal = []  # an unknown model or a wrong number of parameters: not this check's concern
    for index in focal:
        if not np.isfinite(params[index]) or params[index] <= 0:
            return f"the focal length {params[index]:g}"
    bad = np.flatnonzero(~np.isfinite(params))
    if bad.size:
        return f"the non-finite parameter {params[bad[0]]:g} (parameter {bad[0]})"
    if width <= 0 or height <= 0:
        return f"the image size {width} x {height}"
    return ""
