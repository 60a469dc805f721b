"""Focal lengths of cameras without a prior (no EXIF), estimated from the view graph before the
mapper reads rays and lines.

COLMAP gives a camera without a focal-length prior the guess ``1.2 * max(width, height)``; the
rays :mod:`.database` normalises through it, and so the relative poses, rotations and lines,
are biased by that guess until bundle adjustment. :func:`calibrated_database` runs
``pycolmap.calibrate_view_graph`` on a private copy of the database first: it estimates the
focal length of every camera without a prior from the pairs' fundamental matrices (a robust fit
of the calibrated F to the essential manifold), and re-verifies each UNCALIBRATED or CALIBRATED
pair with the new intrinsics. Measured on pycolmap 4.2.1 by diffing a database before and after,
it changes, in place:

* ``cameras``: the focal length parameter(s) of the cameras it calibrated, and
  ``prior_focal_length`` set to 1 for every camera in a pair (the principal point and the
  distortion parameters are kept);
* ``two_view_geometries``: every UNCALIBRATED or CALIBRATED pair is re-estimated from its
  matches with the new intrinsics (its ``config``, ``E``, ``F``, ``H``, the relative pose
  ``qvec``/``tvec`` and the inlier matches, re-selected with a 1 px RANSAC threshold): it
  becomes CALIBRATED (F dropped), stays UNCALIBRATED when E explains too few of F's inliers, or
  becomes DEGENERATE when its F does not fit the calibration or the re-estimation fails.
  Planar, panoramic and other pairs are not read. So the relative poses stored in the input
  are replaced by re-estimated ones.

The focal length cannot be seen in F when the optical axes of the cameras meet (a ring of
cameras all looking at the object's centre, as Middlebury's temple, or COLMAP's synthetic
scenes): F is then nearly the same for any focal length, and pycolmap's estimate is noise
(templeSparseRing: 692 px from the guess 768 px, the truth being 1523 px). So the estimate is
kept only when the pairs see it: scaling the estimated focal lengths by 1.5 up or down must
raise the pairs' median distance to the essential manifold, (s1 - s2) / (s1 + s2) of the
singular values of K2^T F K1, at least twofold (the "observability"; about 30 on a tilted
synthetic scene and 15 on fountain-P11, below 1 on the temple). Otherwise the input is mapped
with its guess, which bundle adjustment still refines.

The user's database is never written: the copy lives in the current scratch folder
(:func:`.scratch.scratch_directory`) and is deleted when the block ends.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import sqlite3
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..core.status import Status
from .child import Child, run_in_child
from .signals import signals_kept
from .scratch import copy_database, read_only_uri, scratch_directory
from .output import active_log_base

__all__ = ["FocalCalibration", "calibrated_database", "cameras_without_focal_prior"]

logger = logging.getLogger(__name__)

_UNCALIBRATED = int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)
_CALIBRATED = int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED)


class CalibrationOutcome(str, enum.Enum):
    """What the focal-length calibration did (its value is the report's word)."""

    NOT_NEEDED = "not needed"  # every camera has a focal prior
    DISABLED = "disabled"  # calibrate_unknown_focal off
    CALIBRATED = "calibrated"  # the estimate is mapped from, on a calibrated copy
    FAILED = "failed"  # pycolmap's calibration raised or returned False: the input is mapped
    # The pairs do not see the focal length: the estimate is not used, the input is mapped.
    UNOBSERVABLE = "unobservable"
    # The estimate is within 2 % of the input's focal lengths: the input is mapped.
    CONFIRMED = "confirmed"
    # Matches that refer past an image's keypoints, which the view graph then refuses.
    SKIPPED = "skipped"


# The solver status of each outcome, as every other result reports it; None where no
# calibration ran.
_OUTCOME_STATUS = {
    CalibrationOutcome.CALIBRATED: Status.SOLVED,
    CalibrationOutcome.CONFIRMED: Status.SOLVED,
    CalibrationOutcome.UNOBSERVABLE: Status.SOLVED,
    CalibrationOutcome.FAILED: Status.NUMERICAL_ERROR,
}


@dataclass(frozen=True)
class FocalCalibration:
    """What :func:`calibrated_database` did; ``to_dict`` is the mapper report's
    ``focal_calibration``."""

    database_path: Path  # the database to map from: the calibrated copy, or the input
    outcome: CalibrationOutcome
    # {"camera_id", "focal_before_px", "focal_after_px"} per camera without a focal prior.
    cameras: list[dict[str, Any]] = field(default_factory=list)
    num_pairs: int = 0  # UNCALIBRATED or CALIBRATED pairs before calibration
    num_pairs_upgraded: int = 0  # UNCALIBRATED pairs that became CALIBRATED
    num_pairs_rejected: int = 0  # epipolar pairs calibration turned DEGENERATE (or other)
    # Rise of the pairs' median essential-manifold residual when the estimated focal lengths
    # are scaled by 1.5 or 1 / 1.5 (the smaller); below 2 the estimate is "unobservable".
    observability: float = float("nan")
    message: str = ""  # why calibration failed or was skipped
    seconds: float = 0.0

    @property
    def status(self) -> Status | None:
        """How the calibration solve ended (the one :class:`Status` of every result); None
        when none ran (not needed, disabled, skipped)."""
        return _OUTCOME_STATUS.get(self.outcome)

    def to_dict(self) -> dict[str, Any]:
        """Plain types, without the path (a scratch copy gone after the run)."""
        values = asdict(self)
        del values["database_path"]
        values["outcome"] = self.outcome.value
        values["status"] = self.status.name if self.status is not None else None
        return values


def cameras_without_focal_prior(database_path: str | Path) -> list[int]:
    """Ids of the cameras of images in the database whose ``prior_focal_length`` is 0, read
    without writing the database (an SQLite read-only connection)."""
    uri = read_only_uri(Path(database_path))
    with contextlib.closing(sqlite3.connect(uri, uri=True, timeout=10.0)) as connection:
        rows = connection.execute(
            "SELECT camera_id FROM cameras WHERE prior_focal_length = 0 AND camera_id IN "
            "(SELECT camera_id FROM images) ORDER BY camera_id"
        ).fetchall()
    return [int(row[0]) for row in rows]


# The estimate is kept only when the pairs see it: scaling every calibrated focal length by
# this factor, up or down, must raise the pairs' median essential-manifold residual at least
# _MIN_OBSERVABILITY-fold. When the optical axes meet (a ring of cameras around an object) F
# barely depends on the focal length and the estimate is noise.
_OBSERVABILITY_STEP = 1.5
_MIN_OBSERVABILITY = 2.0
# An estimate this close to the database's focal lengths (relative) confirms them: the pairs,
# verified with those, are not re-verified (measured on pycolmap's synthetic 60-frame
# database, whose guess is the true focal length: 70 s of re-verification for an unchanged
# estimate).
_MAX_UNCHANGED_FOCAL_CHANGE = 0.02


@dataclass(frozen=True)
class _Pair:
    fundamental: np.ndarray  # F of the pair as verified (x2' F x1 = 0, pixels)
    cameras: tuple[int, int]
    principal_points: tuple[np.ndarray, np.ndarray]


def _fundamental_pairs(database: pycolmap.Database) -> list[_Pair]:
    """The verified pairs with a fundamental matrix, and their cameras."""
    cameras = {camera.camera_id: camera for camera in database.read_all_cameras()}
    camera_of = {image.image_id: image.camera_id for image in database.read_all_images()}
    pairs = []
    for pair_id, geometry in zip(*database.read_two_view_geometries()):
        if int(geometry.config) not in (_UNCALIBRATED, _CALIBRATED):
            continue
        fundamental = np.asarray(geometry.F, dtype=np.float64)
        if fundamental.shape != (3, 3) or not np.isfinite(fundamental).all() \
                or not fundamental.any():
            continue
        ids = tuple(camera_of[i] for i in pycolmap.pair_id_to_image_pair(pair_id))
        pairs.append(_Pair(fundamental, ids, tuple(
            np.array([cameras[c].principal_point_x, cameras[c].principal_point_y])
            for c in ids)))
    return pairs


def _essential_residual(pairs: list[_Pair], focal_lengths: dict[int, float]) -> float:
    """Median over the pairs of (s1 - s2) / (s1 + s2), the singular values of K2^T F K1:
    0 for a fundamental matrix that the focal lengths turn into an essential matrix."""
    residuals = []
    for pair in pairs:
        k1, k2 = (np.array([[focal_lengths[c], 0.0, pp[0]], [0.0, focal_lengths[c], pp[1]],
                            [0.0, 0.0, 1.0]])
                  for c, pp in zip(pair.cameras, pair.principal_points))
        s = np.linalg.svd(k2.T @ pair.fundamental @ k1, compute_uv=False)
        if s[0] + s[1] > 0:
            residuals.append((s[0] - s[1]) / (s[0] + s[1]))
    return float(np.median(residuals)) if residuals else float("nan")


def _observability(pairs: list[_Pair], focal_lengths: dict[int, float],
                   calibrated: list[int]) -> float:
    """How much the residual rises when the calibrated focal lengths are all scaled by
    _OBSERVABILITY_STEP up or down (the smaller rise; NaN without pairs)."""
    at = _essential_residual(pairs, focal_lengths)
    rises = []
    for factor in (_OBSERVABILITY_STEP, 1 / _OBSERVABILITY_STEP):
        scaled = {c: f * factor if c in calibrated else f for c, f in focal_lengths.items()}
        rises.append(_essential_residual(pairs, scaled) / max(at, 1e-12))
    return float(min(rises))


def _match_past_keypoints(database: pycolmap.Database) -> str:
    """The first pair whose matches or inlier matches refer past an image's keypoints, as
    "name1 / name2", else "". pycolmap's calibration reads them unchecked (a crash)."""
    images = {image.image_id: image for image in database.read_all_images()}
    counts = {i: int(database.num_keypoints_for_image(i)) for i in images}
    pair_ids, matches = database.read_all_matches()
    geometry_ids, geometries = database.read_two_view_geometries()
    pairs = zip([*pair_ids, *geometry_ids], [*matches, *(g.inlier_matches for g in geometries)])
    for pair_id, indices in pairs:
        indices = np.asarray(indices, dtype=np.int64).reshape(-1, 2)
        ids = pycolmap.pair_id_to_image_pair(pair_id)
        if indices.size and any(
            i not in counts or indices[:, k].min() < 0 or indices[:, k].max() >= counts[i]
            for k, i in enumerate(ids)
        ):
            return " / ".join(images[i].name if i in images else f"image {i}" for i in ids)
    return ""


def _calibrate_view_graph(database_path: str, random_seed: int, reestimate: bool = True) -> bool:
    """pycolmap's calibration of the database at ``database_path`` (in the child process);
    ``reestimate`` re-verifies every epipolar pair with the new intrinsics (RANSAC per pair:
    69 of the 70 s on a 60-image synthetic database), without it only the focal lengths are
    estimated."""
    options = pycolmap.ViewGraphCalibrationOptions()
    options.random_seed = random_seed
    options.reestimate_relative_pose = reestimate
    return bool(pycolmap.calibrate_view_graph(database_path, options))


def _run_calibration(copy: Path, random_seed: int, child: Child | None,
                     reestimate: bool) -> tuple[bool, str]:
    """:func:`_calibrate_view_graph` of ``copy`` in a child process: (succeeded, why not)."""
    # In a child process, as extraction and matching: Ctrl-C and SIGTERM stop it at once (the
    # C++ call would run to its end), a crash in C++ is a failed calibration. A signal is
    # delivered after the block, so that the handler's exception (the CLI's SIGTERM one) is not
    # taken for a failed calibration.
    with signals_kept():
        try:
            call = (_calibrate_view_graph, str(copy), random_seed, reestimate)
            succeeded = bool(
                child.run(*call, what="focal calibration") if child is not None
                else run_in_child(*call, what="focal calibration", log_base=active_log_base())
            )
            return succeeded, "" if succeeded else "pycolmap.calibrate_view_graph returned False"
        except Exception as exc:  # RuntimeError, ValueError from C++ checks; a crash
            return False, f"{type(exc).__name__}: {exc}"


def _failed(path: Path, message: str, num_pairs: int, start: float,
            cameras: list[dict[str, Any]] | None = None) -> FocalCalibration:
    """A failed calibration (warned about): the input is mapped with its focal lengths."""
    logger.warning("focal calibration failed (%s); mapping with the database's focal lengths",
                   message)
    return FocalCalibration(database_path=path, outcome=CalibrationOutcome.FAILED, cameras=list(cameras or []),
                            num_pairs=num_pairs, message=message,
                            seconds=time.perf_counter() - start)


def _focal_lengths(database: pycolmap.Database) -> dict[int, float]:
    return {
        camera.camera_id: float(camera.mean_focal_length())
        for camera in database.read_all_cameras()
    }


def _configs(database: pycolmap.Database) -> dict[int, int]:
    pair_ids, geometries = database.read_two_view_geometries()
    return {int(p): int(g.config) for p, g in zip(pair_ids, geometries)}


@contextlib.contextmanager
def calibrated_database(
    database_path: str | Path, *, enabled: bool = True, random_seed: int = 0,
    child: Child | None = None,
) -> Iterator[FocalCalibration]:
    """The database to map from: a calibrated private copy when some camera lacks a focal prior.

    Parameters
    ----------
    database_path : str or Path
        A COLMAP database; it is not modified.
    enabled : bool
        False maps from the input as it is (outcome "disabled").
    random_seed : int
        Seed of the re-verification's RANSAC (-1: unseeded).
    child : Child, optional
        A started child process to calibrate in (the mapper's, which refines later); by default
        a new one.

    Yields
    ------
    FocalCalibration
        ``database_path`` is the calibrated copy (deleted when the block ends), or the input
        when no camera lacks a focal prior, calibration is disabled, or pycolmap's calibration
        failed (then a warning is logged and ``outcome`` is "failed").
    """
    path = Path(database_path)
    if not enabled:
        yield FocalCalibration(database_path=path, outcome=CalibrationOutcome.DISABLED)
        return
    unknown = cameras_without_focal_prior(path)
    if not unknown:
        logger.info("focal calibration: every camera has a focal-length prior, not needed")
        yield FocalCalibration(database_path=path, outcome=CalibrationOutcome.NOT_NEEDED)
        return
    start = time.perf_counter()
    with scratch_directory("colmap_sdr_calibration_") as folder:
        copy = copy_database(path, Path(folder))
        yield _calibrate(path, copy, unknown, random_seed, start, child)


def _calibrate(path: Path, copy: Path, unknown: list[int], random_seed: int,
               start: float, child: Child | None) -> FocalCalibration:
    with pycolmap.Database.open(copy) as database:
        before, configs_before = _focal_lengths(database), _configs(database)
        pairs = _fundamental_pairs(database)
        inconsistent = _match_past_keypoints(database)
    if inconsistent:
        # Reading the view graph refuses such a database with the reason; no warning here.
        logger.info("focal calibration: the matches of %s refer past an image's keypoints; "
                    "not calibrated", inconsistent)
        return FocalCalibration(database_path=path, outcome=CalibrationOutcome.SKIPPED,
                                message=f"matches of {inconsistent} past the keypoints",
                                seconds=time.perf_counter() - start)
    logger.info("focal calibration: %d camera(s) without a focal-length prior, calibrating a "
                "copy of %s", len(unknown), path)
    # First the focal lengths alone (a fraction of a second); the pairs are re-verified with
    # them only when they are seen and differ from the guess.
    succeeded, message = _run_calibration(copy, random_seed, child, reestimate=False)
    epipolar = [p for p, c in configs_before.items() if c in (_UNCALIBRATED, _CALIBRATED)]
    if not succeeded:
        return _failed(path, message, len(epipolar), start)
    with pycolmap.Database.open(copy) as database:
        after = _focal_lengths(database)
    cameras = [
        {"camera_id": camera_id, "focal_before_px": before[camera_id],
         "focal_after_px": after[camera_id]}
        for camera_id in unknown
    ]
    for entry in cameras:
        logger.info("focal calibration: camera %d focal %.1f -> %.1f px (x%.3f)",
                    entry["camera_id"], entry["focal_before_px"], entry["focal_after_px"],
                    entry["focal_after_px"] / entry["focal_before_px"])
    observability = _observability(pairs, after, unknown)
    change = max(abs(e["focal_after_px"] / e["focal_before_px"] - 1.0) for e in cameras)
    upgraded = rejected = 0
    if not observability >= _MIN_OBSERVABILITY:
        # NaN: no residual to compare (every pair a pure rotation, say).
        rise = (f"rises only {observability:.2f}-fold" if np.isfinite(observability)
                else "cannot be compared")
        logger.warning(
            "focal calibration: the pairs barely see the focal length (their residual %s "
            "when it is scaled by %.1f; optical axes that meet, as on a ring around an "
            "object?); the estimate is not used, mapping with the database's focal lengths",
            rise, _OBSERVABILITY_STEP)
        outcome, copy = CalibrationOutcome.UNOBSERVABLE, path
    elif change < _MAX_UNCHANGED_FOCAL_CHANGE:
        logger.info("focal calibration: the estimate is within %.1f %% of the database's focal "
                    "lengths; mapping with those, the pairs as verified", 100 * change)
        outcome, copy = CalibrationOutcome.CONFIRMED, path
    else:
        # A fresh copy (its old write-ahead log removed with it): the first pass already
        # marked the pairs CALIBRATED.
        for suffix in ("", "-wal", "-shm"):
            copy.with_name(copy.name + suffix).unlink(missing_ok=True)
        copy = copy_database(path, copy.parent)
        succeeded, message = _run_calibration(copy, random_seed, child, reestimate=True)
        if not succeeded:
            return _failed(path, message, len(epipolar), start, cameras)
        with pycolmap.Database.open(copy) as database:
            after, configs_after = _focal_lengths(database), _configs(database)
        for entry in cameras:
            entry["focal_after_px"] = after[entry["camera_id"]]
        upgraded = sum(configs_before[p] == _UNCALIBRATED
                       and configs_after.get(p) == _CALIBRATED for p in epipolar)
        rejected = sum(configs_after.get(p) not in (_UNCALIBRATED, _CALIBRATED)
                       for p in epipolar)
        outcome = CalibrationOutcome.CALIBRATED
    seconds = time.perf_counter() - start
    logger.info("focal calibration: %s; %d of %d epipolar pairs upgraded to CALIBRATED, %d "
                "rejected; observability %.2f ... done in %.2f s", outcome.value, upgraded,
                len(epipolar), rejected, observability, seconds)
    return FocalCalibration(
        database_path=copy, outcome=outcome, cameras=cameras, num_pairs=len(epipolar),
        num_pairs_upgraded=upgraded, num_pairs_rejected=rejected, observability=observability,
        seconds=seconds,
    )
