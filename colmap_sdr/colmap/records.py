"""The records of a COLMAP database the mapper can use, checked before any work.

pycolmap reads a database whose records do not hold together (an image whose camera is gone, a
verified pair of a deleted image, a camera with a focal length of 0, keypoints shorter than
their row count, a relative pose of NaNs) and the mapper then fails
deep inside a stage with a KeyError or a division by zero. :func:`record_problem` names the
first such record, read over SQLite without pycolmap's writes;
:func:`colmap_sdr.colmap.database.check_database` refuses the database with it.
"""

from __future__ import annotations

import sqlite3

import numpy as np
import pycolmap

__all__ = ["blob_problem", "camera_problem", "image_pairs", "record_problem"]


# pycolmap's pair_id of the images id1 < id2 is id1 * kMaxNumImages + id2.
_MAX_NUM_IMAGES = 2**31 - 1


def image_pairs(pair_ids: np.ndarray) -> np.ndarray:
    """The (k, 2) image ids of pycolmap pair ids, as ``pycolmap.pair_id_to_image_pair``."""
    pair_ids = np.asarray(pair_ids, dtype=np.int64).reshape(-1)
    return np.stack([pair_ids // _MAX_NUM_IMAGES, pair_ids % _MAX_NUM_IMAGES], axis=1)


def record_problem(connection: sqlite3.Connection) -> str:
    """The first record of the database at ``connection`` the mapper cannot use, in words, or
    "" if none: a camera :func:`camera_problem` refuses, an image whose camera is not in the
    database, or a verified pair of an image that is not."""
    images = connection.execute(
        "SELECT image_id, name, camera_id FROM images ORDER BY image_id").fetchall()
    users: dict[int, list[str]] = {}
    for _, name, camera_id in images:
        users.setdefault(camera_id, []).append(name)
    camera_ids = set()
    for camera_id, model, width, height, params in connection.execute(
            "SELECT camera_id, model, width, height, params FROM cameras ORDER BY camera_id"):
        camera_ids.add(camera_id)
        problem = camera_problem(camera_id, model, width, height, params)
        if problem:
            names = users.get(camera_id, [])
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            return (f"{problem} (used by {len(names)} image{'s' if len(names) != 1 else ''}"
                    f"{': ' + shown if names else ''})")
    image_ids = []
    for image_id, name, camera_id in images:
        if camera_id not in camera_ids:
            return (f"image {name} (image_id {image_id}) has camera_id {camera_id}, which the "
                    "cameras table does not hold")
        image_ids.append(image_id)
    # Only the verified pairs: the mapper reads no other table by pair (the matches of an image
    # deleted with its verified pairs were measured harmless).
    rows = connection.execute("SELECT pair_id FROM two_view_geometries ORDER BY pair_id")
    pairs = image_pairs(np.fromiter((row[0] for row in rows), dtype=np.int64))
    unknown = ~np.isin(pairs, np.asarray(image_ids, dtype=np.int64))
    if unknown.any():
        row = int(np.flatnonzero(unknown.any(axis=1))[0])
        first, second = (int(i) for i in pairs[row])
        missing = first if unknown[row, 0] else second
        return (f"the verified pair of image_ids {first} and {second} refers to image_id "
                f"{missing}, which the images table does not hold "
                f"({int(unknown.any(axis=1).sum())} such pair(s))")
    return blob_problem(connection)


def blob_problem(connection: sqlite3.Connection) -> str:
    """The first keypoints, matches or verified pair whose data does not hold together, in
    words, or "": data of another size than its rows and columns say (pycolmap stops on it
    with its own check text), a pair of an image with itself, or a relative pose that is not
    finite. Reads the data's lengths, not the data, except the poses."""
    for table, key in (("keypoints", "image_id"), ("matches", "pair_id"),
                       ("two_view_geometries", "pair_id")):
        row = connection.execute(
            f"SELECT {key}, rows, cols, length(data) FROM {table} "  # noqa: S608 (fixed names)
            "WHERE COALESCE(length(data), 0) != rows * cols * 4 LIMIT 1").fetchone()
        if row:
            what = (f"image_id {row[0]}" if key == "image_id"
                    else "the pair of image_ids {} and {}".format(*image_pairs(row[0])[0]))
            return (f"the {table} of {what} hold {row[3] or 0} bytes of data, not the "
                    f"{row[1]} x {row[2]} values of 4 bytes its rows and columns say")
    for pair_id, qvec, tvec in connection.execute(
            "SELECT pair_id, qvec, tvec FROM two_view_geometries"):
        first, second = (int(i) for i in image_pairs(pair_id)[0])
        if first == second:
            return f"a verified pair joins image_id {first} with itself"
        pose = [np.frombuffer(b, dtype=np.float64) for b in (qvec, tvec) if b]
        if any(not np.all(np.isfinite(v)) for v in pose):
            return (f"the verified pair of image_ids {first} and {second} has a relative pose "
                    "that is not finite")
    return ""


def camera_problem(camera_id: int, model: int, width: int, height: int,
                   blob: bytes | None) -> str:
    """What makes a camera record unusable, in words, or "" if nothing: a model pycolmap does
    not know, a size that is not positive, a parameter count other than the model's, a
    parameter that is not finite, or a focal length that is not positive."""
    models = {int(m.value): m for name, m in pycolmap.CameraModelId.__members__.items()
              if name != "INVALID"}
    if model not in models:
        return f"camera {camera_id} has the model id {model}, which pycolmap does not know"
    name = models[model].name
    # SQLite may hold a size as a float; pycolmap reads it as an integer.
    if not all(isinstance(v, (int, float)) and v >= 1 and float(v).is_integer()
               for v in (width, height)):
        return f"camera {camera_id} ({name}) is {width} x {height} px"
    blob = blob or b""
    expected = pycolmap.Camera.create_from_model_id(camera_id, models[model], 1.0, int(width),
                                                    int(height))
    count = len(expected.params)
    labels = [label.strip() for label in expected.params_info.split(",")]
    if len(labels) != count:
        labels = [f"params[{k}]" for k in range(count)]
    if len(blob) != 8 * count:
        return (f"camera {camera_id} ({name}) has {len(blob) / 8:g} parameters but its model "
                f"takes {count} ({', '.join(labels)})")
    params = np.frombuffer(blob, dtype=np.float64)
    for index in expected.focal_length_idxs():
        # Under a pixel is no camera: its rays overflow the two-view geometry.
        if not (np.isfinite(params[index]) and params[index] >= 1.0):
            return (f"camera {camera_id} ({name}) has the focal length {labels[index]} = "
                    f"{params[index]:g}, which must be a positive number of at least 1 px")
    bad = np.flatnonzero(~np.isfinite(params))
    if bad.size:
        return (f"camera {camera_id} ({name}) has the parameter {labels[bad[0]]} = "
                f"{params[bad[0]]}, which is not finite")
    return ""
