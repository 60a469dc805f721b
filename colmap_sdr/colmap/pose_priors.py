"""Position priors where COLMAP keeps them: the database's pose priors (``pycolmap.PosePrior``),
written by feature extraction from EXIF GPS or by the user, in one local metric frame.

WGS84 priors (latitude and longitude in degrees, altitude in metres) are taken to East-North-Up
coordinates about their centroid (pycolmap's ``GPSTransform`` on the WGS84 ellipsoid); the
origin is kept (:attr:`ImagePriors.origin_wgs84`), so positions in that frame go back to WGS84
with :meth:`ImagePriors.to_wgs84`. Cartesian priors are taken as they are (metres). A prior's
covariance is read as metric, in the axes of that frame (ENU for WGS84 priors), as COLMAP's
pose-prior bundle adjustment reads it; NaN where the prior has none.
"""

from __future__ import annotations

import logging
import sqlite3
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..core.linalg import is_symmetric_positive_definite
from ..errors import ReconstructionError
from .scratch import copy_database, scratch_directory

logger = logging.getLogger(__name__)

WGS84 = pycolmap.PosePriorCoordinateSystem.WGS84
CARTESIAN = pycolmap.PosePriorCoordinateSystem.CARTESIAN


@dataclass(frozen=True)
class ImagePriors:
    """The position priors of a database's images, in one metric frame.

    ``frame`` is "ENU" (WGS84 priors, about ``origin_wgs84``: latitude, longitude in degrees,
    altitude in metres) or "CARTESIAN" (the priors' own frame); empty arrays when the
    database holds no position prior.
    """

    image_ids: np.ndarray  # (k,) COLMAP image ids
    image_names: tuple[str, ...]
    positions_m: np.ndarray  # (k, 3)
    covariances_m2: np.ndarray  # (k, 3, 3), NaN where a prior has none
    frame: str = "CARTESIAN"
    origin_wgs84: tuple[float, float, float] | None = None

    @property
    def num_priors(self) -> int:
        return int(self.image_ids.size)

    def to_wgs84(self, positions_m: np.ndarray) -> np.ndarray:
        """Positions (m, 3) of the ENU frame as latitude, longitude (deg) and altitude (m)."""
        if self.origin_wgs84 is None:
            raise ValueError("the priors are Cartesian: there is no WGS84 frame to go back to")
        transform = pycolmap.GPSTransform(pycolmap.GPSTransformEllipsoid.WGS84)
        return np.asarray(transform.enu_to_ellipsoid(np.asarray(positions_m, dtype=np.float64)
                                                     .reshape(-1, 3), *self.origin_wgs84))


def no_priors() -> ImagePriors:
    return ImagePriors(np.zeros(0, dtype=np.int64), (), np.zeros((0, 3)), np.zeros((0, 3, 3)))


def _check(prior: pycolmap.PosePrior, name: str) -> None:
    """One sentence for a prior the solve cannot use."""
    if not np.all(np.isfinite(prior.position)):
        raise ReconstructionError(f"the position prior of image {name!r} is not finite "
                                  f"({np.asarray(prior.position).tolist()}); fix or delete it, "
                                  "or map without priors")
    covariance = np.asarray(prior.position_covariance, dtype=np.float64)
    if np.all(np.isfinite(covariance)) and not is_symmetric_positive_definite(covariance):
        raise ReconstructionError(f"the position covariance of image {name!r} is not "
                                  "symmetric positive definite; fix or delete it, or map "
                                  "without trusting the covariances")


def _count_pose_priors(path: Path) -> int | None:
    """Rows of the database's pose prior table (0 without one), None when a write-ahead log
    may hold more. Read as immutable: a read-only connection would still create the
    -wal and -shm files of a WAL database, and the input folder is never written."""
    if path.with_name(path.name + "-wal").exists():
        return None
    try:
        uri = f"{path.resolve().as_uri()}?mode=ro&immutable=1"  # as_uri escapes ? and #
        with closing(sqlite3.connect(uri, uri=True)) as connection:
            return int(connection.execute("SELECT COUNT(*) FROM pose_priors").fetchone()[0])
    except sqlite3.Error:
        return 0


def read_position_priors(database_path: str | Path) -> ImagePriors:
    """The position priors of the database's images (module docstring).

    Raises
    ------
    ReconstructionError
        A prior for an image the database does not hold, a prior that is not finite, a
        covariance that is not symmetric positive definite, or priors in more than one
        coordinate system (one sentence each).
    """
    path = Path(database_path)
    if _count_pose_priors(path) == 0:
        return no_priors()
    # pycolmap upgrades an older database's schema when it opens it: read a private copy,
    # the input is never written.
    with scratch_directory("colmap_sdr_priors_") as folder, \
            pycolmap.Database.open(copy_database(path, Path(folder))) as database:
        images = {image.data_id: image for image in database.read_all_images()}
        # A prior whose position is all NaN has none (pycolmap's default: a gravity-only
        # prior, say); one partly NaN or infinite is refused by _check.
        priors = [prior for prior in database.read_all_pose_priors()
                  if not np.all(np.isnan(np.asarray(prior.position, dtype=np.float64)))]
    found = []
    for prior in priors:
        image = images.get(prior.corr_data_id)
        if image is None:
            raise ReconstructionError(
                f"the database has a pose prior (id {prior.pose_prior_id}) for image id "
                f"{prior.corr_data_id.id}, which it does not hold; delete it or map without "
                "priors")
        _check(prior, image.name)
        found.append((image.image_id, image.name, prior))
    if not found:
        return no_priors()
    found.sort(key=lambda item: item[0])
    systems = {prior.coordinate_system for _, _, prior in found}
    if len(systems) > 1:
        names = ", ".join(sorted(system.name for system in systems))
        raise ReconstructionError(f"the database's position priors are in more than one "
                                  f"coordinate system ({names}); convert them to one")
    system = systems.pop()
    ids = np.array([image_id for image_id, _, _ in found], dtype=np.int64)
    names = tuple(name for _, name, _ in found)
    positions = np.array([np.asarray(prior.position, dtype=np.float64) for _, _, prior in found])
    covariances = np.array([np.asarray(prior.position_covariance, dtype=np.float64)
                            for _, _, prior in found])
    if system == WGS84:
        # The centroid of the latitudes, longitudes and altitudes: an ENU frame a few km wide
        # at most is as good about it as about any point of the set.
        origin = tuple(float(v) for v in positions.mean(axis=0))
        transform = pycolmap.GPSTransform(pycolmap.GPSTransformEllipsoid.WGS84)
        enu = np.asarray(transform.ellipsoid_to_enu(positions, *origin))
        logger.info("position priors: %d WGS84 prior(s), in ENU about latitude %.7f, "
                    "longitude %.7f, altitude %.2f m", ids.size, *origin)
        return ImagePriors(ids, names, enu, covariances, "ENU", origin)
    if system != CARTESIAN:
        logger.warning("position priors: %d prior(s) in an undefined coordinate system, read "
                       "as Cartesian metres", ids.size)
    logger.info("position priors: %d Cartesian prior(s)", ids.size)
    return ImagePriors(ids, names, positions, covariances, "CARTESIAN")


@dataclass(frozen=True)
class PriorAlignment:
    """A similarity from a model's frame to the priors': ``rotation`` (3, 3), the model's
    centres moved (n, 3), and per prior whether it lies within the RANSAC threshold."""

    rotation: np.ndarray
    moved: np.ndarray
    inliers: np.ndarray


def align_to_priors(centres: np.ndarray, prior_nodes: np.ndarray, prior_positions: np.ndarray,
                    max_error_m: float) -> PriorAlignment | None:
    """The centres (n, 3; any frame and scale) taken to the priors of ``prior_nodes`` (their
    rows) by a robust similarity: pycolmap's LO-RANSAC with inliers within ``max_error_m``,
    or, where it finds none, the least-squares similarity of all (every prior an inlier).
    None with fewer than two priors or no similarity at all."""
    centres = np.asarray(centres, dtype=np.float64)
    source = centres[np.asarray(prior_nodes, dtype=np.int64)]
    target = np.asarray(prior_positions, dtype=np.float64)
    if target.shape[0] < 2:
        return None
    inliers = np.ones(target.shape[0], dtype=bool)
    sim = None
    if target.shape[0] >= 3:
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = float(max_error_m)
        ransac.random_seed = 0
        found = pycolmap.estimate_sim3d_robust(source, target, ransac)
        if found is not None:
            sim = found["tgt_from_src"]
            inliers = np.asarray(found["inlier_mask"], dtype=bool)
    if sim is None:
        sim = pycolmap.estimate_sim3d(source, target)
    if sim is None:
        return None
    rotation = np.asarray(sim.rotation.matrix())
    moved = sim.scale * centres @ rotation.T + np.asarray(sim.translation)
    return PriorAlignment(rotation, moved, inliers)
