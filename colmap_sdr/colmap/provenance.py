"""What built a database that ``build_database`` extends: the extraction and matching settings,
the random seed and each image's fingerprint, kept beside it (``.database.db.colmap-sdr.json``).

A rerun into the same output folder (``reconstruct --overwrite``, or the same command after a
failed run) reuses the features and verified pairs the database holds. Without this record a
changed setting would be ignored silently: images keep the cameras of the old
``--camera_model``, an image replaced under the same name keeps the old image's features, and
pairs verified under other matching options are not verified again. With it, what changed is
applied before any new work:

- extraction settings (camera model and parameters, single camera, image size, features per
  image): every image is extracted again, in a cleared database;
- an image's content (size and modification time, then SHA-256 where those differ): that image's
  rows (features, matches, pairs, frame, pose prior) are deleted and it is extracted again; the
  listing decodes it again first (:func:`unchanged_images`), and one that no longer decodes (a
  truncated copy) is skipped by name and its rows deleted;
- matching settings or the random seed: all matches and verified pairs are deleted and matched
  again; the features are kept.

The record is written before extraction starts, so a run that is interrupted leaves a record
that matches what the database holds, and the rerun resumes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import sqlite3
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pycolmap

from ..errors import ReconstructionError
from .scratch import read_only_uri

logger = logging.getLogger(__name__)

RECORD_VERSION = 1

# pair_id = MAX_IMAGE_ID * smaller id + larger id (COLMAP's Database::ImagePairToPairId).
_MAX_IMAGE_ID = 2147483647

_CAMERA = int(pycolmap.SensorType.CAMERA)

# The options fields that change what extraction or matching writes (threads and device do not).
EXTRACTION_FIELDS = ("model_name", "single_camera", "camera_params", "max_image_size_px",
                     "max_num_features", "camera_per_folder")
# Fields added after records were first written, with the value the earlier records meant: a
# record holds them only when they differ from it, so that an earlier database is not taken as
# built otherwise.
LATER_FIELDS = {"camera_per_folder": False}
MATCHING_FIELDS = ("matcher", "vocab_tree_path", "sequential_overlap", "vocabtree_num_images",
                   "guided_matching", "min_num_inliers", "max_error_px")


@contextlib.contextmanager
def read_only_connection(database_path: Path) -> Iterator[sqlite3.Connection]:
    """An SQLite connection that cannot change ``database_path`` in any way.

    Until its record is checked, a database in the output folder may be the user's:
    ``pycolmap.Database.open`` would add the tables of a newer schema, change its
    ``user_version`` and rewrite its header. A write-ahead-log database without its -wal/-shm
    files is open nowhere, and even a read-only connection would create them: it is read as
    immutable. Otherwise a read-only connection creates nothing and sees what a writer
    committed.

    Raises
    ------
    ValueError
        A query failed: not an SQLite file, or not a COLMAP database.
    """
    path = Path(database_path)
    connection = sqlite3.connect(read_only_uri(path), uri=True)
    try:
        yield connection
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{path} cannot be read as a COLMAP database ({exc})") from exc
    finally:
        connection.close()


def record_path(database_path: Path) -> Path:
    """Where the record of ``database_path`` lives (a hidden file beside it)."""
    return database_path.with_name(f".{database_path.name}.colmap-sdr.json")


def _settings(options: Any, fields: tuple[str, ...]) -> dict[str, Any]:
    return {name: getattr(options, name) for name in fields
            if name not in LATER_FIELDS or getattr(options, name) != LATER_FIELDS[name]}


def _sha256(path: Path) -> str:
    with path.open("rb") as file:
        return hashlib.file_digest(file, "sha256").hexdigest()


def _fingerprint(path: Path, previous: dict[str, Any] | None) -> dict[str, Any]:
    """Size, modification time and SHA-256 of an image file; the hash is taken again only when
    the size or time differs from ``previous`` (as rsync decides)."""
    stat = path.stat()
    if previous and previous.get("size") == stat.st_size and previous.get("mtime_ns") == stat.st_mtime_ns:
        return previous
    return {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns, "sha256": _sha256(path)}


@dataclass(frozen=True)
class Changes:
    """What must go from a database before it is extended with the current settings."""

    everything: str = ""  # why every image is extracted again ("" if not)
    images: tuple[str, ...] = ()  # images whose content changed
    matches: str = ""  # why every pair is matched again ("" if not)
    # Images held but not used now: in the folder still, but no longer readable.
    dropped: tuple[str, ...] = ()

    @property
    def any(self) -> bool:
        return bool(self.everything or self.images or self.matches or self.dropped)


def _differences(old: dict[str, Any], new: dict[str, Any]) -> str:
    def value(settings: dict[str, Any], key: str) -> Any:
        return settings.get(key, LATER_FIELDS.get(key))

    keys = [*new, *(k for k in old if k not in new)]
    return ", ".join(f"{k} {value(old, k)!r} -> {value(new, k)!r}" for k in keys
                     if value(old, k) != value(new, k))


def _read_record(database_path: Path) -> dict[str, Any] | None:
    """The database's record, None when there is none of this version or it does not parse."""
    path = record_path(database_path)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    return record if isinstance(record, dict) and record.get("version") == RECORD_VERSION else None


def unchanged_images(database_path: Path, image_path: Path,
                     held: Iterable[str]) -> frozenset[str]:
    """The images among ``held`` (names the database holds) whose file has the size and
    modification time the record noted: those a rerun need not decode again to know they are
    readable. An image changed since (a truncated copy, say) is decoded again, as is every
    image when the record is missing.
    """
    images = (_read_record(database_path) or {}).get("images") or {}
    unchanged = set()
    for name in held:
        previous = images.get(name)
        try:
            stat = (image_path / name).stat()
        except OSError:
            continue
        if (isinstance(previous, dict) and previous.get("size") == stat.st_size
                and previous.get("mtime_ns") == stat.st_mtime_ns):
            unchanged.add(name)
    return frozenset(unchanged)


def plan_changes(
    database_path: Path,
    image_path: Path,
    names: list[str],
    extraction: Any,
    matching: Any,
    random_seed: int,
) -> tuple[Changes, dict[str, Any]]:
    """Compare the database's record with the current run.

    Returns
    -------
    changes : Changes
        What :func:`apply_changes` must delete.
    record : dict
        The record that describes the database once this run is done (write it with
        :func:`write_record` before extracting).

    Raises
    ------
    ReconstructionError
        The database holds images but no readable record (written by another program or an
        older colmap-sdr): its features cannot be trusted and are not deleted either.
    """
    old = _read_record(database_path)
    old_images: dict[str, Any] = (old or {}).get("images") or {}
    record = {
        "version": RECORD_VERSION,
        "extraction": _settings(extraction, EXTRACTION_FIELDS),
        "matching": {**_settings(matching, MATCHING_FIELDS), "random_seed": random_seed},
        "images": {name: _fingerprint(image_path / name, old_images.get(name)) for name in names},
    }
    if not database_path.exists():
        return Changes(), record
    with read_only_connection(database_path) as connection:
        held = [n for n, in connection.execute("SELECT name FROM images")]
    if not held:
        return Changes(), record
    if old is None:
        raise ReconstructionError(
            f"{database_path} holds {len(held)} images but no record of the settings that "
            "built it (another program or an older colmap-sdr wrote it); delete it to build it "
            "again, or map it as it is with 'colmap-sdr mapper'"
        )
    everything = _differences(old.get("extraction") or {}, record["extraction"])
    if everything:
        return Changes(everything=everything), record
    changed = tuple(sorted(
        n for n in held if n in record["images"] and n in old_images
        and old_images[n].get("sha256") != record["images"][n]["sha256"]
    ))
    # An image the record does not know (held before it was added to the folder's list?) cannot
    # be compared: it is extracted again.
    changed += tuple(sorted(n for n in held if n in record["images"] and n not in old_images))
    matches = _differences(old.get("matching") or {}, record["matching"])
    dropped = tuple(sorted(n for n in held if n not in record["images"]))
    return Changes(images=changed, matches=matches, dropped=dropped), record


def write_record(database_path: Path, record: dict[str, Any]) -> None:
    """Write the record beside the database (atomically: a temporary file renamed)."""
    path = record_path(database_path)
    temporary = path.with_name(path.name + ".tmp")
    temporary.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    temporary.replace(path)


def apply_changes(database_path: Path, changes: Changes) -> None:
    """Delete from the database what :func:`plan_changes` found stale, in one transaction."""
    if not changes.any:
        return
    with contextlib.closing(sqlite3.connect(database_path)) as connection, connection:
        if changes.everything:
            logger.warning("extraction settings changed (%s): every image is extracted again",
                           changes.everything)
            for (table,) in connection.execute(
                    "SELECT name FROM sqlite_master WHERE type = 'table' AND name != 'sqlite_sequence'"
            ).fetchall():
                connection.execute(f"DELETE FROM {table}")
            return
        if changes.images:
            logger.warning("%d images changed since they were extracted (e.g. %s): extracted and "
                           "matched again", len(changes.images), changes.images[0])
        if changes.dropped:
            logger.warning("%d images of the database are skipped now (e.g. %s): their features "
                           "and pairs are deleted", len(changes.dropped), changes.dropped[0])
        if changes.images or changes.dropped:
            _delete_images(connection, changes.images + changes.dropped)
        if changes.matches:
            logger.warning("matching settings changed (%s): every pair is matched again",
                           changes.matches)
            connection.execute("DELETE FROM matches")
            connection.execute("DELETE FROM two_view_geometries")


def _delete_images(connection: sqlite3.Connection, names: tuple[str, ...]) -> None:
    """Delete the images ``names`` with every row that refers to them, and the cameras (with
    their rigs) no image uses any more."""
    connection.execute("CREATE TEMP TABLE gone (image_id INTEGER PRIMARY KEY)")
    connection.executemany(
        "INSERT INTO gone SELECT image_id FROM images WHERE name = ?", [(n,) for n in names])
    gone = "(SELECT image_id FROM gone)"
    for table in ("matches", "two_view_geometries"):
        connection.execute(
            f"DELETE FROM {table} WHERE pair_id / {_MAX_IMAGE_ID} IN {gone} "
            f"OR pair_id % {_MAX_IMAGE_ID} IN {gone}")
    for table in ("keypoints", "descriptors"):
        connection.execute(f"DELETE FROM {table} WHERE image_id IN {gone}")
    connection.execute(
        f"DELETE FROM pose_priors WHERE corr_sensor_type = {_CAMERA} AND corr_data_id IN {gone}")
    frames = [f for f, in connection.execute(
        f"SELECT frame_id FROM frame_data WHERE sensor_type = {_CAMERA} AND data_id IN {gone}")]
    connection.execute(f"DELETE FROM frame_data WHERE sensor_type = {_CAMERA} AND data_id IN {gone}")
    connection.executemany(
        "DELETE FROM frames WHERE frame_id = ? AND NOT EXISTS "
        "(SELECT 1 FROM frame_data WHERE frame_id = ?)", [(f, f) for f in frames])
    connection.execute(f"DELETE FROM images WHERE image_id IN {gone}")
    unused = [c for c, in connection.execute(
        "SELECT camera_id FROM cameras WHERE camera_id NOT IN (SELECT camera_id FROM images)")]
    for camera in unused:
        rigs = [r for r, in connection.execute(
            "SELECT rig_id FROM rigs WHERE ref_sensor_id = ? AND ref_sensor_type = ?",
            (camera, _CAMERA))]
        for rig in rigs:
            connection.execute("DELETE FROM rig_sensors WHERE rig_id = ?", (rig,))
            connection.execute("DELETE FROM rigs WHERE rig_id = ?", (rig,))
        connection.execute("DELETE FROM cameras WHERE camera_id = ?", (camera,))
    connection.execute("DROP TABLE gone")


__all__ = ["Changes", "apply_changes", "plan_changes", "read_only_connection", "record_path",
           "unchanged_images", "write_record"]
