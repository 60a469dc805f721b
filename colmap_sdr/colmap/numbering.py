"""Image ids in name order: the same database from the same images, whatever order pycolmap's
extraction threads finish in."""

from __future__ import annotations

import contextlib
import logging
import sqlite3
from pathlib import Path

import pycolmap

logger = logging.getLogger(__name__)

_CAMERA = int(pycolmap.SensorType.CAMERA)  # sensor_type of an image in frame_data, pose_priors


def number_in_name_order(database_path: Path, names: list[str]) -> None:
    """Renumber the images ``names`` (and their frames and pose priors) so that their ids, the
    same set as before, follow the names' sorted order.

    pycolmap writes an image, its frame and pose prior when an extraction thread finishes it,
    in any order. Only rows of ``names`` move (they have no matches yet); frames holding several
    images (rigs, which extraction does not write) leave the database alone.
    """
    camera = f"sensor_type = {_CAMERA}"
    with contextlib.closing(sqlite3.connect(database_path)) as connection, connection:
        connection.execute("CREATE TEMP TABLE new_names (name TEXT PRIMARY KEY)")
        connection.executemany("INSERT OR IGNORE INTO new_names VALUES (?)", [(n,) for n in names])
        rows = connection.execute(
            f"SELECT i.name, i.image_id, d.frame_id FROM images i JOIN new_names USING (name) "
            f"JOIN frame_data d ON d.data_id = i.image_id AND d.{camera} ORDER BY i.name"
        ).fetchall()
        single = {frame for frame, in connection.execute(
            "SELECT frame_id FROM frame_data GROUP BY frame_id HAVING COUNT(*) = 1")}
        if any(frame not in single for _, _, frame in rows):
            logger.warning("%s: a frame holds several images; ids left as is", database_path)
            return
        old_ids = [image for _, image, _ in rows]  # in name order
        images = dict(zip(old_ids, sorted(old_ids)))
        frame_of = {image: frame for _, image, frame in rows}
        frames = dict(zip((frame_of[i] for i in old_ids), sorted(frame_of.values())))
        prior_of = dict(connection.execute(
            f"SELECT p.corr_data_id, p.pose_prior_id FROM pose_priors p JOIN images i "
            f"ON i.image_id = p.corr_data_id AND p.corr_{camera} JOIN new_names USING (name)"
        ).fetchall())
        priors = dict(zip((prior_of[i] for i in old_ids if i in prior_of),
                          sorted(prior_of.values())))
        if all(old == new for m in (images, frames, priors) for old, new in m.items()):
            return
        # Keys move in two passes, via ids past every used one; every WHERE hits an index.
        shift = 1 + connection.execute(
            "SELECT MAX((SELECT MAX(image_id) FROM images), (SELECT MAX(frame_id) FROM frames), "
            "(SELECT IFNULL(MAX(pose_prior_id), 0) FROM pose_priors))").fetchone()[0]
        for table, column, mapping, where in (
            ("images", "image_id", images, ""),
            ("keypoints", "image_id", images, ""),
            ("descriptors", "image_id", images, ""),
            ("frame_data", "data_id", images, f" AND {camera}"),
            ("pose_priors", "corr_data_id", images, f" AND corr_{camera}"),
            ("frames", "frame_id", frames, ""),
            ("pose_priors", "pose_prior_id", priors, ""),
        ):
            moved = [(old, new) for old, new in mapping.items() if old != new]
            sql = f"UPDATE {table} SET {column} = ? WHERE {column} = ?{where}"
            connection.executemany(sql, [(old + shift, old) for old, _ in moved])
            connection.executemany(sql, [(new, old + shift) for old, new in moved])
        # Each of these frames holds its one image (checked above).
        connection.executemany(
            f"UPDATE frame_data SET frame_id = ? WHERE data_id = ? AND {camera}",
            [(frames[frame_of[old]], images[old]) for old in old_ids],
        )
    logger.debug("numbered %d new images in name order", len(rows))
