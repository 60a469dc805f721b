"""Read a COLMAP database into a :class:`~colmap_sdr.core.view_graph.ViewGraph` (seed Table 1,
steps 1-3), and check a database a user supplies.

It reads cameras, images, keypoints and verified two-view geometries, normalises the inlier image
points through each camera model (undistortion included, ``pycolmap.Camera.cam_from_img``) and
takes the relative pose of every verified pair, either as stored (``cam2_from_cam1``) or
recovered by :mod:`.two_view` (from E, F and the intrinsics by cheirality, or from the
homography of planar and panoramic pairs).

The input database is never written: pycolmap's ``Database.open`` creates missing tables and
migrates old schemas in place, so it is opened on a private copy (:mod:`.scratch`).
"""

from __future__ import annotations

import contextlib
import logging
import sqlite3
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..core.checks import check_path
from ..core.options import Options, check_bool, check_number, coerce_options
from ..core.rigs import RigLayout
from ..core.so3 import project_to_so3
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from .duplicates import find_duplicates
from .records import record_problem
from .rigs import read_rig_layout
from .scratch import copy_database, read_only_uri, scratch_directory
# essential_from_fundamental and pose_from_essential are public here as before the split.
from .two_view import (
    EPIPOLAR_CONFIGS,
    REJECTED_CONFIGS,
    essential_from_fundamental,
    pose_from_essential,
    recover_pose,
)

__all__ = [
    "ViewGraphOptions", "check_database", "essential_from_fundamental", "pose_from_essential",
    "read_view_graph",
]

logger = logging.getLogger(__name__)


@dataclass(kw_only=True)
class ViewGraphOptions(Options):
    """How to turn a COLMAP database into a view graph."""

    # Verified pairs with fewer inlier matches than this are dropped (COLMAP's verification
    # default is 15).
    min_num_inliers: int = 30
    # Use the stored cam2_from_cam1 when present; False recovers every pose from E or F.
    use_stored_relative_pose: bool = True
    # Include pairs that COLMAP labels planar, panoramic, multi-model or rig: their pose is the
    # stored one, else the decomposition of their homography; False keeps only E/F pairs.
    include_planar_and_panoramic: bool = True

    def __post_init__(self) -> None:
        check_number(self, "min_num_inliers", low=2, integer=True)
        check_bool(self, "use_stored_relative_pose", "include_planar_and_panoramic")


def _keypoints(database: pycolmap.Database, image, camera) -> tuple[np.ndarray, np.ndarray]:
    """An image's keypoints in pixels and normalised through its camera, each (k, 2)."""
    keypoints = np.asarray(database.read_keypoints(image.image_id), dtype=np.float64)
    if keypoints.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pixels = np.ascontiguousarray(keypoints[:, :2])
    if not np.all(np.isfinite(pixels)):
        # Damaged features: every pair of the image would fail pose recovery and the image
        # would be left out for a reason that is not its own.
        bad = int(np.count_nonzero(~np.isfinite(pixels).all(axis=1)))
        raise ValueError(  # a damaged record, as check_database's
            f"the database is damaged: {bad} of the {pixels.shape[0]} keypoints of image "
            f"{image.name} are not finite numbers; extract its features again"
        )
    return pixels, np.asarray(camera.cam_from_img(pixels), dtype=np.float64)


def read_view_graph(database_path: str | Path,
                    options: ViewGraphOptions | Mapping[str, Any] | None = None, *,
                    check: bool = True) -> ViewGraph:
    """Read the verified view graph of a COLMAP database.

    Parameters
    ----------
    database_path : str or Path
        A COLMAP database (from pycolmap, the COLMAP GUI or CLI). It is not modified.
    options : ViewGraphOptions or dict, optional
    check : bool
        Check the database first (:func:`check_database`); False for one the caller has
        checked already (its records take seconds to check on thousands of images).

    Returns
    -------
    ViewGraph
        One node per image (sorted by ``image_id``), one edge per verified pair kept, with the
        relative pose ``cam2_from_cam1`` (unit translation) and the normalised inlier points.
        An image that repeats another's picture (:mod:`.duplicates`) keeps no edge and is
        marked in ``duplicate_of``.

    Raises
    ------
    FileNotFoundError
        The database does not exist.
    ValueError
        Not a COLMAP database pycolmap reads, or a record it cannot use (:func:`check_database`).
    ReconstructionError
        No verified pair survives the options.
    """
    check_path(database_path, "database_path")  # before check_database, which check=False skips
    options = coerce_options(options, ViewGraphOptions)
    path = Path(database_path)
    if check:
        check_database(path)
    start = time.perf_counter()
    with scratch_directory("colmap_sdr_db_") as folder:
        copy = copy_database(path, Path(folder))
        with pycolmap.Database.open(copy) as database:
            graph = _read(database, options)
    logger.info(
        "read_view_graph: %d images, %d edges, %d correspondences ... done in %.2f s",
        graph.num_nodes, graph.num_edges, graph.points1.shape[0], time.perf_counter() - start,
    )
    if graph.num_edges == 0:
        copies = int(np.count_nonzero(graph.duplicate_of >= 0))
        raise ReconstructionError(
            f"no verified image pair of {path} has {options.min_num_inliers} inliers"
            + (f" once the {copies} image(s) that copy another are left out (no baseline)"
               if copies else "")
            + "; check the matcher settings or lower min_num_inliers"
        )
    return graph


def _check_match_indices(indices: np.ndarray, num_keypoints: int, name: str,
                         pair: tuple[str, str]) -> None:
    """Refuse matches that point past an image's keypoints (features changed after matching,
    or a database written by hand): pycolmap's triangulation would read past the end too."""
    if indices.size and (indices.min() < 0 or indices.max() >= num_keypoints):
        bad = int(indices.max() if indices.max() >= num_keypoints else indices.min())
        raise ReconstructionError(
            f"the database is inconsistent: the verified pair {pair[0]} / {pair[1]} refers to "
            f"keypoint {bad} of {name}, which has {num_keypoints} keypoints (were its features "
            "changed after matching?); match it again"
        )


def _read(database: pycolmap.Database, options: ViewGraphOptions) -> ViewGraph:
    cameras = {camera.camera_id: camera for camera in database.read_all_cameras()}
    images = sorted(database.read_all_images(), key=lambda image: image.image_id)
    node_of = {image.image_id: k for k, image in enumerate(images)}
    keypoints_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def keypoints_of(node: int) -> tuple[np.ndarray, np.ndarray]:
        if node not in keypoints_cache:
            image = images[node]
            keypoints_cache[node] = _keypoints(database, image, cameras[image.camera_id])
        return keypoints_cache[node]

    def points_of(node: int) -> np.ndarray:
        return keypoints_of(node)[1]

    calibrations = np.array([cameras[im.camera_id].calibration_matrix() for im in images])
    calibrations = calibrations.reshape(len(images), 3, 3)
    pair_ids, geometries = database.read_two_view_geometries()
    duplicate_of = find_duplicates(pair_ids, geometries, node_of,
                                   lambda node: keypoints_of(node)[0],
                                   [image.name for image in images], options.min_num_inliers)
    records = []
    skipped = {"config": 0, "inliers": 0, "no_pose": 0, "copy": 0}
    for pair_id, geometry in zip(pair_ids, geometries):
        nodes = [node_of.get(i) for i in pycolmap.pair_id_to_image_pair(pair_id)]
        # A repeat's pairs repeat its original's, and the pair between them has no baseline:
        # none is read (the refinement poses the repeat beside its original).
        if any(node is not None and duplicate_of[node] >= 0 for node in nodes):
            skipped["copy"] += 1
            continue
        record = _pair_record(pair_id, geometry, node_of, images, points_of, calibrations, options)
        if isinstance(record, str):
            skipped[record] += 1
        else:
            records.append(record)
    if any(skipped.values()):
        logger.info(
            "read_view_graph: dropped %d pairs by configuration, %d with too few inliers, "
            "%d without a recoverable pose, %d of images that repeat another",
            skipped["config"], skipped["inliers"], skipped["no_pose"], skipped["copy"],
        )
    return _view_graph(images, calibrations, records, duplicate_of,
                       read_rig_layout(database, images))


def _pair_record(pair_id: int, geometry: pycolmap.TwoViewGeometry, node_of: dict[int, int],
                 images: list[pycolmap.Image], points_of: Callable[[int], np.ndarray],
                 calibrations: np.ndarray, options: ViewGraphOptions) -> tuple | str:
    """One verified pair as an edge ``(i, j, rotation, translation, points1, points2)``,
    ``i < j``, or the reason it is dropped: "config", "inliers" or "no_pose"."""
    config = geometry.config
    if config in REJECTED_CONFIGS or (
        not options.include_planar_and_panoramic and config not in EPIPOLAR_CONFIGS
    ):
        return "config"
    matches = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
    if matches.shape[0] < options.min_num_inliers:
        return "inliers"
    id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
    if id1 not in node_of or id2 not in node_of:
        return "config"
    i, j = node_of[id1], node_of[id2]
    pose = geometry.cam2_from_cam1 if options.use_stored_relative_pose else None
    if i > j:
        # Keep edges as (i < j) with image i as camera 1.
        i, j = j, i
        matches = matches[:, ::-1]
        if pose is not None:
            pose = pose.inverse()
        swapped = True
    else:
        swapped = False
    for node, column in ((i, 0), (j, 1)):
        _check_match_indices(matches[:, column], points_of(node).shape[0], images[node].name,
                             (images[i].name, images[j].name))
    p1 = points_of(i)[matches[:, 0]]
    p2 = points_of(j)[matches[:, 1]]
    finite = np.all(np.isfinite(p1), axis=1) & np.all(np.isfinite(p2), axis=1)
    p1, p2 = p1[finite], p2[finite]
    if p1.shape[0] < options.min_num_inliers:
        return "inliers"
    if pose is not None:
        rotation = np.asarray(pose.rotation.matrix(), dtype=np.float64)
        translation = np.asarray(pose.translation, dtype=np.float64)
    else:
        recovered = recover_pose(geometry, calibrations, i, j, swapped, p1, p2)
        if recovered is None:
            return "no_pose"
        rotation, translation = recovered
    if not np.all(np.isfinite(rotation)):
        return "no_pose"
    # The stored quaternion is normalised only to float32-like precision (1e-5 seen on pure
    # rotations COLMAP labels PANORAMIC): the nearest rotation.
    rotation = project_to_so3(rotation)
    norm = np.linalg.norm(translation)
    if not np.isfinite(norm) or norm == 0.0:
        # Pure rotation: the line stage flags the edge, the rotation is still valid.
        translation = np.zeros(3)
    else:
        translation = translation / norm
    return i, j, rotation, translation, p1, p2


def _view_graph(images: list[pycolmap.Image], calibrations: np.ndarray,
                records: list[tuple], duplicate_of: np.ndarray, rig: RigLayout) -> ViewGraph:
    """The view graph of the pairs' records (:func:`_pair_record`), edges in node order."""
    records.sort(key=lambda r: (r[0], r[1]))
    counts = np.array([r[4].shape[0] for r in records], dtype=np.int64)
    offsets = np.zeros(len(records) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    m = len(records)
    return ViewGraph(
        image_ids=np.array([im.image_id for im in images], dtype=np.int64),
        image_names=tuple(im.name for im in images),
        camera_ids=np.array([im.camera_id for im in images], dtype=np.int64),
        calibrations=calibrations,
        edges=np.array([(r[0], r[1]) for r in records], dtype=np.int64).reshape(m, 2),
        relative_rotations=np.array([r[2] for r in records]).reshape(m, 3, 3),
        relative_translations=np.array([r[3] for r in records]).reshape(m, 3),
        num_inliers=counts,
        points_offsets=offsets,
        points1=np.concatenate([r[4] for r in records]) if m else np.zeros((0, 2)),
        points2=np.concatenate([r[5] for r in records]) if m else np.zeros((0, 2)),
        duplicate_of=duplicate_of,
        rig=rig,
    )


_REQUIRED_TABLES = ("cameras", "images", "keypoints", "matches", "two_view_geometries")
# The columns pycolmap reads from those tables, in every COLMAP schema since 3.6 (the relative
# pose qvec/tvec of a verified pair is what the mapper needs): a database without one of them
# would fail deep inside pycolmap.
_REQUIRED_COLUMNS = {
    "cameras": ("camera_id", "model", "width", "height", "params"),
    "images": ("image_id", "name", "camera_id"),
    "keypoints": ("image_id", "rows", "cols", "data"),
    "matches": ("pair_id", "rows", "cols", "data"),
    "two_view_geometries": ("pair_id", "rows", "cols", "data", "config", "F", "E", "H", "qvec", "tvec"),
}


def _version_number(text: str) -> int:
    """COLMAP's version as it stores it in a database's user_version (4.2.1 -> 4020100)."""
    parts = [int(p) for p in text.split(".")[:3]] + [0, 0, 0]
    return parts[0] * 1_000_000 + parts[1] * 10_000 + parts[2] * 100


def _version_text(number: int) -> str:
    return f"{number // 1_000_000}.{number // 10_000 % 100}.{number // 100 % 100}"


def check_database(database_path: str | Path, *, min_num_images: int | None = None) -> None:
    """Check that ``database_path`` is a COLMAP database pycolmap can read, without writing it.

    Beyond the schema, its records must be ones pycolmap can use: every image's camera is in
    the database, every verified pair joins two of its images, and every camera has finite
    parameters, as many as its model takes, and a positive focal length. The mapper would
    otherwise fail on them mid-run (a KeyError, a division by zero).

    Parameters
    ----------
    database_path : str or Path
    min_num_images : int, optional
        The least number of images the run needs (the mapper's ``min_num_images``).

    Raises
    ------
    FileNotFoundError
        No file there.
    ValueError
        Not an SQLite file, not a COLMAP database, written by a newer COLMAP than pycolmap's,
        a record pycolmap cannot use, or fewer images than ``min_num_images``.
    ReconstructionError
        Another process holds a lock on it (a COLMAP still writing it).
    """
    check_path(database_path, "database_path")
    path = Path(database_path)
    with _read_only(path) as connection:
        rows = connection.execute("SELECT name FROM sqlite_master WHERE type='table'")
        tables = {row[0] for row in rows}
        columns = {
            table: {row[1] for row in connection.execute(f"PRAGMA table_info({table})")}
            for table in _REQUIRED_COLUMNS if table in tables
        }
        # The header's copy of user_version lags behind changes still in the -wal file.
        theirs = connection.execute("PRAGMA user_version").fetchone()[0]
        ours = _version_number(pycolmap.COLMAP_version.split()[-1])
        if theirs > ours:
            raise ValueError(
                f"{path} was written by COLMAP {_version_text(theirs)}, newer than the COLMAP "
                f"{_version_text(ours)} of this pycolmap; upgrade pycolmap or rebuild the database"
            )
        missing = [name for name in _REQUIRED_TABLES if name not in tables]
        if missing:
            raise ValueError(
                f"{path} is no COLMAP database pycolmap reads: it lacks the table(s) "
                f"{', '.join(missing)}"
            )
        for table, needed in _REQUIRED_COLUMNS.items():
            lacking = [c for c in needed if c not in columns[table]]
            if lacking:
                raise ValueError(
                    f"{path} is no COLMAP database pycolmap reads: its table {table} lacks the "
                    f"column(s) {', '.join(lacking)}"
                )
        problem = record_problem(connection)
        num_images = connection.execute("SELECT COUNT(*) FROM images").fetchone()[0]
    if problem:
        raise ValueError(f"{path} holds a record pycolmap cannot use: {problem}; fix or remove "
                         "the record, or build the database again")
    if min_num_images is not None and num_images < min_num_images:
        raise ValueError(f"min_num_images={min_num_images} but {path} holds {num_images} images; "
                         "lower min_num_images or add images")


@contextlib.contextmanager
def _read_only(path: Path) -> Iterator[sqlite3.Connection]:
    """A read-only SQLite connection to the database at ``path``, which it never writes;
    SQLite's errors become one sentence naming the file."""
    if not path.is_file():
        raise FileNotFoundError(f"no COLMAP database at {path}")
    with path.open("rb") as file:
        header = file.read(100)
    if len(header) < 100 or not header.startswith(b"SQLite format 3\x00"):
        raise ValueError(f"{path} is not an SQLite database, so not a COLMAP database")
    uri = read_only_uri(path)
    try:
        with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=1.0)) as connection:
            yield connection
    except sqlite3.OperationalError as exc:
        if "locked" in str(exc) or "busy" in str(exc):
            raise ReconstructionError(
                f"{path} is locked by another process (is COLMAP still writing it?); retry when "
                "it is done"
            ) from exc
        raise ValueError(f"{path} cannot be read as an SQLite database ({exc})") from exc
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{path} is not a readable SQLite database ({exc})") from exc
