"""Synthetic image collections at scale, written into a COLMAP database (issue 13).

pycolmap's ``synthesize_dataset`` makes every point visible in every frame, so its databases
grow with frames x points (200 frames and 8000 points came out at 3 GB) and every pair overlaps.
This generator makes collections shaped like real street-level ones instead:

- One camera (PINHOLE or SIMPLE_RADIAL, with a focal-length prior) walked through a grid of
  city blocks (:mod:`.synthetic_city`): a random walk along the streets with revisits, looking
  ahead, then aside, then ahead again. Each point is seen only by the frames near it, through
  occlusion by the buildings, a maximum depth and facade orientation, so tracks are a few to a
  few dozen views long.
- A few thousand keypoints per image: the detected projections (``keypoint_noise_px`` Gaussian
  noise) plus uniform clutter keypoints that belong to no point, in random order.
- Retrieval-style pairs: each image is matched with its ``num_partners`` images sharing the most
  points (hloc's ``pairs_from_retrieval`` with ``num_matched``; the union of both directions);
  an image that shares points with fewer is paired with the nearest other frames too, as
  retrieval still returns its ``num_partners`` (those pairs get only false matches). A true
  correspondence is a match when the two rays to its point are at most
  ``max_match_view_angle_deg`` apart (wider viewpoint changes defeat SIFT); each pair's matches
  add ``outlier_match_ratio`` of random wrong correspondences between distinct keypoints, and
  at least ``min_outlier_matches`` (a matcher's false matches between any two images).
- Verified two-view geometries. The relative pose is **not** estimated by pycolmap's two-view
  estimation: ``estimate_calibrated_two_view_geometry`` measured 30 ms per pair of 530 matches
  on this 2-core machine (and ``refine_relative_pose`` alone 6 ms), which is 6 minutes for the
  12 000 pairs of 500 frames and an hour for 5000 frames. Instead each pair's pose is what
  RANSAC's local optimisation converges to from a correct sample: the matches within
  ``max_epipolar_error_px`` (Sampson error) of the true relative pose are the inliers, and
  ``gauss_newton_steps`` Gauss-Newton steps on their Sampson errors, started at the true pose and
  batched over many pairs (:mod:`.synthetic_two_view`), give the estimate; its
  error therefore follows from the keypoint noise, the number of inliers and the pair's
  geometry, as an estimated pose's does, not from a noise level picked by hand. The inliers are
  then re-selected against the estimate (so an outlier that happens to lie near its epipolar
  line is kept, as RANSAC keeps it). Pairs with fewer than ``min_num_inliers`` inliers are
  written DEGENERATE without inliers, as COLMAP's verification writes them; the others
  CALIBRATED with E, F, ``cam2_from_cam1`` (unit translation) and the inlier subset of the
  matches. Planar pairs are not labelled PLANAR (the facades make many pairs nearly planar).
  Measured on 200 frames: median rotation error of the pairs 0.09 deg, translation direction
  0.14 deg (90th percentiles 0.67 and 0.89 deg).

Everything is drawn from one ``numpy.random.Generator`` seeded by ``random_seed``. BLAS runs one
thread meanwhile: the generator makes millions of tiny matrix products, and OpenBLAS's threads
made a 120-frame collection 7 times slower on a busy 2-core machine (288 s against 42 s, the
same database). The true cameras come back as a ``pycolmap.Reconstruction`` (cameras, rig,
frames and posed images; no 3D points) for :func:`.evaluate.evaluate_reconstruction`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap
import scipy.sparse
import scipy.spatial
from threadpoolctl import threadpool_limits

from ..core.options import Options, check_choice, check_number, coerce_options
from .synthetic_city import CityOptions, PointIndex, build_city, grid_blocks, visible_points
from .synthetic_path import camera_path
from .synthetic_two_view import refine_relative_poses, sampson_errors_px, skew

__all__ = ["SyntheticCollection", "SyntheticCollectionOptions", "write_synthetic_collection"]

logger = logging.getLogger(__name__)

_Config = pycolmap.TwoViewGeometryConfiguration
_PAIRS_PER_TRANSACTION = 2000


@dataclass(kw_only=True)
class SyntheticCollectionOptions(Options):
    """What a synthetic collection holds."""

    num_frames: int = 500
    random_seed: int = 0
    camera_model: str = "SIMPLE_RADIAL"  # or "PINHOLE"
    image_width_px: int = 1024
    image_height_px: int = 768
    focal_length_px: float = 870.0  # written as a prior (has_prior_focal_length)
    radial_distortion: float = -0.02  # SIMPLE_RADIAL's k (PINHOLE has none)
    keypoint_noise_px: float = 0.7  # Gaussian, per coordinate
    max_keypoints_per_image: int = 4000  # detected projections and clutter together
    num_clutter_keypoints: int = 1000  # per image, of no 3D point
    num_partners: int = 40  # retrieval: each image's best-overlapping images
    max_match_view_angle_deg: float = 45.0  # between the two rays to a matched point
    outlier_match_ratio: float = 0.25  # wrong correspondences among a pair's matches
    # A matcher's false matches between any two images, overlapping or not: the least number
    # of wrong correspondences of a pair.
    min_outlier_matches: int = 20
    max_epipolar_error_px: float = 4.0  # Sampson error of an inlier (COLMAP's max_error)
    min_num_inliers: int = 15  # fewer: the pair is DEGENERATE (COLMAP's default)
    gauss_newton_steps: int = 2  # of the relative pose on its inliers (2 converge from the truth)
    city: CityOptions = field(default_factory=CityOptions)

    def __post_init__(self) -> None:
        check_number(self, "num_frames", low=3, integer=True)
        check_number(self, "random_seed", low=0, integer=True)
        check_choice(self, "camera_model", ("PINHOLE", "SIMPLE_RADIAL"))
        check_number(self, "image_width_px", "image_height_px", low=16, integer=True)
        check_number(self, "focal_length_px", low=0.0, low_open=True)
        check_number(self, "radial_distortion", low=-0.2, high=0.2)
        check_number(self, "keypoint_noise_px", low=0.0)
        check_number(self, "num_clutter_keypoints", low=0, integer=True)
        check_number(self, "max_keypoints_per_image", low=self.num_clutter_keypoints + 1,
                     integer=True)
        check_number(self, "num_partners", "min_num_inliers", low=1, integer=True)
        check_number(self, "min_outlier_matches", low=0, integer=True)
        check_number(self, "max_match_view_angle_deg", low=0.0, high=180.0, low_open=True)
        check_number(self, "outlier_match_ratio", low=0.0, high=1.0, high_open=True)
        check_number(self, "max_epipolar_error_px", low=0.0, low_open=True)
        check_number(self, "gauss_newton_steps", low=0, integer=True)


@dataclass(frozen=True)
class SyntheticCollection:
    """A written collection: its truth and what the database holds.

    Attributes
    ----------
    database_path : Path
    truth : pycolmap.Reconstruction
        The true camera and posed images (names as in the database), no 3D points.
    num_blocks : int
        City blocks along each side of the street grid.
    keypoints_per_image : ndarray, shape (N,)
    partners_per_image : ndarray, shape (N,)
        Images each image has matches with.
    verified_partners_per_image : ndarray, shape (N,)
        Images each image has a CALIBRATED two-view geometry with.
    inliers_per_pair : ndarray, shape (P,)
        Inlier matches of each CALIBRATED pair.
    track_lengths : ndarray, shape (T,)
        Frames that detect each point seen by at least two.
    num_matched_pairs : int
    seconds : float
        Time to generate and write everything.
    """

    database_path: Path
    truth: pycolmap.Reconstruction
    num_blocks: int
    keypoints_per_image: np.ndarray
    partners_per_image: np.ndarray
    verified_partners_per_image: np.ndarray
    inliers_per_pair: np.ndarray
    track_lengths: np.ndarray
    num_matched_pairs: int
    seconds: float

    def summary(self) -> dict[str, float]:
        """Counts and medians for a table or a JSON file."""
        return {
            "num_images": int(len(self.keypoints_per_image)),
            "num_blocks": self.num_blocks,
            "num_matched_pairs": self.num_matched_pairs,
            "num_verified_pairs": int(len(self.inliers_per_pair)),
            "median_keypoints_per_image": float(np.median(self.keypoints_per_image)),
            "median_partners_per_image": float(np.median(self.partners_per_image)),
            "median_verified_partners_per_image": float(np.median(self.verified_partners_per_image)),
            "median_inliers_per_pair": float(np.median(self.inliers_per_pair))
            if len(self.inliers_per_pair) else 0.0,
            "num_tracks": int(len(self.track_lengths)),
            "median_track_length": float(np.median(self.track_lengths)),
            "p90_track_length": float(np.percentile(self.track_lengths, 90)),
            "max_track_length": int(self.track_lengths.max()),
            "seconds": self.seconds,
        }


def write_synthetic_collection(database_path: str | Path,
                               options: SyntheticCollectionOptions | dict | None = None,
                               ) -> SyntheticCollection:
    """Generate a synthetic collection and write it into a new COLMAP database.

    Parameters
    ----------
    database_path : str or Path
        Where the database is created; must not exist yet.
    options : SyntheticCollectionOptions or dict, optional
        The defaults (500 frames) when None.

    Returns
    -------
    SyntheticCollection

    Raises
    ------
    FileExistsError
        Something is at ``database_path`` already.

    Examples
    --------
    >>> write_synthetic_collection("database.db", {"num_frames": 500}).summary()[
    ...     "median_partners_per_image"]  # doctest: +SKIP
    44.0
    """
    options = coerce_options(options, SyntheticCollectionOptions)
    path = Path(database_path)
    if path.exists():
        raise FileExistsError(f"{path} exists; a synthetic collection is written to a new database")
    with threadpool_limits(limits=1, user_api="blas"):
        return _write(path, options)


def _write(path: Path, options: SyntheticCollectionOptions) -> SyntheticCollection:
    start = time.perf_counter()
    rng = np.random.default_rng(options.random_seed)
    camera = _camera(options)
    num_blocks = grid_blocks(options.num_frames, options.city)
    city = build_city(num_blocks, options.city, rng)
    centres, rotations = camera_path(options.num_frames, num_blocks, options.city, rng)
    translations = -np.einsum("nij,nj->ni", rotations, centres)
    names = [f"frame{k + 1:06d}.jpg" for k in range(options.num_frames)]
    logger.info("synthetic collection: %d frames in %d x %d blocks, %d points",
                options.num_frames, num_blocks, num_blocks, len(city.points))
    with pycolmap.Database.open(path) as database:
        with pycolmap.DatabaseTransaction(database):
            frames = _write_frames(database, camera, city, centres, rotations, names, options, rng)
        logger.info("synthetic collection: keypoints of %d frames ... done in %.1f s",
                    len(names), time.perf_counter() - start)
        pairs = _retrieval_pairs([f[0] for f in frames], len(city.points), centres,
                                 options.num_partners)
        inliers, verified = _write_pairs(database, camera, city, frames, pairs, centres,
                                         rotations, translations, options, rng)
    observed = np.bincount(np.concatenate([f[0] for f in frames]), minlength=len(city.points))
    partners = np.bincount(pairs.ravel(), minlength=options.num_frames)
    verified_partners = np.bincount(pairs[verified].ravel(), minlength=options.num_frames)
    seconds = time.perf_counter() - start
    logger.info("synthetic collection: %d pairs, %d verified ... done in %.1f s",
                len(pairs), int(verified.sum()), seconds)
    return SyntheticCollection(
        database_path=path,
        truth=_truth(camera, names, rotations, translations),
        num_blocks=num_blocks,
        keypoints_per_image=np.array([len(f[2]) for f in frames]),
        partners_per_image=partners,
        verified_partners_per_image=verified_partners,
        inliers_per_pair=inliers,
        track_lengths=observed[observed >= 2],
        num_matched_pairs=len(pairs),
        seconds=seconds,
    )


def _camera(options: SyntheticCollectionOptions) -> pycolmap.Camera:
    camera = pycolmap.Camera.create_from_model_name(
        1, options.camera_model, options.focal_length_px, options.image_width_px,
        options.image_height_px)
    if options.camera_model == "SIMPLE_RADIAL":
        camera.params = [options.focal_length_px, options.image_width_px / 2,
                         options.image_height_px / 2, options.radial_distortion]
    camera.has_prior_focal_length = True
    return camera


Frame = tuple[np.ndarray, np.ndarray, np.ndarray]  # point ids (sorted), their keypoints, keypoints


def _write_frames(database: pycolmap.Database, camera: pycolmap.Camera, city, centres: np.ndarray,
                  rotations: np.ndarray, names: list[str], options: SyntheticCollectionOptions,
                  rng: np.random.Generator, visible: Callable | None = None) -> list[Frame]:
    """Write the camera, the rig, one frame and image per pose and its keypoints; returns per
    frame the detected point ids, the index of each one's keypoint, and the keypoints;
    ``visible(centre, rotation)``: a frame's point ids and exact pixels (default: the city's)."""
    camera_id = database.write_camera(camera)
    rig = pycolmap.Rig()
    rig.add_ref_sensor(camera.sensor_id)
    rig_id = database.write_rig(rig)
    size = (options.image_width_px, options.image_height_px)
    if visible is None:
        index = PointIndex(city, cell_m=10.0)
        corners = np.array([[0.0, 0.0], [size[0], 0.0], [0.0, size[1]], [size[0], size[1]]])
        half_fov = float(np.arctan(np.linalg.norm(camera.cam_from_img(corners), axis=1).max()))
        max_points = options.max_keypoints_per_image - options.num_clutter_keypoints

        def visible(centre, rotation):  # noqa: E306 - the city's rules, bound to its index
            return visible_points(city, index, centre, rotation, camera.img_from_cam, size,
                                  half_fov, max_points, options.city, rng)
    frames = []
    for name, centre, rotation in zip(names, centres, rotations):
        image = pycolmap.Image(name=name, camera_id=camera_id)
        image.image_id = database.write_image(image)
        frame = pycolmap.Frame()
        frame.rig_id = rig_id
        frame.add_data_id(image.data_id)
        database.write_frame(frame)
        ids, pixels = visible(centre, rotation)
        pixels = pixels + rng.normal(0.0, options.keypoint_noise_px, pixels.shape)
        clutter = rng.uniform((0.0, 0.0), size, (options.num_clutter_keypoints, 2))
        keypoints = np.vstack([pixels, clutter])
        keypoints = np.clip(keypoints, 0.0, np.array(size) - 1e-3).astype(np.float32)
        order = rng.permutation(len(keypoints))
        keypoints = keypoints[order]
        position = np.empty(len(order), dtype=np.int32)
        position[order] = np.arange(len(order), dtype=np.int32)
        database.write_keypoints(image.image_id, keypoints)
        frames.append((ids.astype(np.int32), position[:len(ids)], keypoints))
    return frames


def _retrieval_pairs(point_ids: list[np.ndarray], num_points: int, centres: np.ndarray,
                     num_partners: int) -> np.ndarray:
    """Frame index pairs ``(i, j)``, ``i < j``: each frame with the ``num_partners`` frames that
    share the most points with it, both directions united, sorted.

    Retrieval returns its ``num_partners`` images even when fewer overlap: a frame that shares
    points with fewer frames is paired with the nearest other frames as well (near-misses such
    as the same street seen the other way), which get only false matches.
    """
    rows = np.repeat(np.arange(len(point_ids)), [len(p) for p in point_ids])
    visibility = scipy.sparse.csr_matrix(
        (np.ones(len(rows), dtype=np.int32), (rows, np.concatenate(point_ids))),
        shape=(len(point_ids), num_points))
    shared = (visibility @ visibility.T).tocsr()
    shared.sort_indices()  # the stable sort below then breaks ties by image order
    nearest = scipy.spatial.cKDTree(centres)
    wanted = min(num_partners, len(centres) - 1)
    pairs = []
    for i in range(shared.shape[0]):
        cols = shared.indices[shared.indptr[i]:shared.indptr[i + 1]]
        counts = shared.data[shared.indptr[i]:shared.indptr[i + 1]]
        counts, cols = counts[cols != i], cols[cols != i]
        cols = cols[np.argsort(-counts, kind="stable")[:wanted]]
        if len(cols) < wanted:
            _, near = nearest.query(centres[i], k=min(len(centres), 2 * wanted + 1))
            near = near[(near != i) & ~np.isin(near, cols)]
            cols = np.concatenate([cols, near[:wanted - len(cols)]])
        pairs.append(np.column_stack([np.minimum(cols, i), np.maximum(cols, i)]))
    return np.unique(np.vstack(pairs), axis=0)


def _write_pairs(database: pycolmap.Database, camera: pycolmap.Camera, city, frames: list[Frame],
                 pairs: np.ndarray, centres: np.ndarray, rotations: np.ndarray,
                 translations: np.ndarray, options: SyntheticCollectionOptions,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Matches and two-view geometry of every pair, in chunks (one transaction and one batched
    pose refinement each); returns the inlier counts of the verified pairs and a mask of the
    verified ones among ``pairs``."""
    verified = np.zeros(len(pairs), dtype=bool)
    inliers_per_pair = []
    for first in range(0, len(pairs), _PAIRS_PER_TRANSACTION):
        chunk = range(first, min(first + _PAIRS_PER_TRANSACTION, len(pairs)))
        matched = []
        for k in chunk:
            i, j = (int(v) for v in pairs[k])
            matches = _matches(frames[i], frames[j], city.points, centres[i], centres[j],
                               options, rng)
            if len(matches):
                rays1 = _rays(camera, frames[i][2][matches[:, 0]])
                rays2 = _rays(camera, frames[j][2][matches[:, 1]])
                rotation = rotations[j] @ rotations[i].T
                translation = translations[j] - rotation @ translations[i]
                matched.append((k, matches, rays1, rays2, rotation, translation))
        geometries = _two_view_geometries(matched, camera, options)
        with pycolmap.DatabaseTransaction(database):
            for (k, matches, *_), geometry in zip(matched, geometries):
                i, j = (int(v) + 1 for v in pairs[k])
                database.write_matches(i, j, matches)
                database.write_two_view_geometry(i, j, geometry)
                if geometry.config == _Config.CALIBRATED:
                    verified[k] = True
                    inliers_per_pair.append(len(geometry.inlier_matches))
    return np.array(inliers_per_pair, dtype=np.int64), verified


def _two_view_geometries(matched: list, camera: pycolmap.Camera,
                         options: SyntheticCollectionOptions) -> list[pycolmap.TwoViewGeometry]:
    """The verified geometry of each matched pair (see the module docstring): inliers at the
    true pose, the pose refined on them, inliers again at the refined pose."""
    focal, threshold = options.focal_length_px, options.max_epipolar_error_px
    poses = [(rotation, translation / np.linalg.norm(translation))
             for *_, rotation, translation in matched]
    masks = [np.abs(sampson_errors_px(r, t, rays1, rays2, focal)) <= threshold
             for (_, _, rays1, rays2, *_), (r, t) in zip(matched, poses)]
    refine = [n for n, mask in enumerate(masks)
              if np.count_nonzero(mask) >= max(options.min_num_inliers, 5)]
    if refine and options.gauss_newton_steps:
        refined = refine_relative_poses(
            np.array([poses[n][0] for n in refine]), np.array([poses[n][1] for n in refine]),
            [matched[n][2][masks[n]] for n in refine], [matched[n][3][masks[n]] for n in refine],
            focal, options.gauss_newton_steps)
        for n, rotation, translation in zip(refine, *refined):
            poses[n] = (rotation, translation)
            masks[n] = np.abs(sampson_errors_px(rotation, translation, matched[n][2],
                                                matched[n][3], focal)) <= threshold
    calibration_inv = np.linalg.inv(camera.calibration_matrix())
    geometries = []
    for (_, matches, *_), (rotation, translation), mask in zip(matched, poses, masks):
        geometry = pycolmap.TwoViewGeometry()
        if np.count_nonzero(mask) < options.min_num_inliers:
            geometry.config = _Config.DEGENERATE  # as COLMAP's verification writes a failed pair
        else:
            geometry.config = _Config.CALIBRATED
            geometry.cam2_from_cam1 = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation)
            essential = skew(translation) @ rotation
            geometry.E = essential
            geometry.F = calibration_inv.T @ essential @ calibration_inv
            geometry.inlier_matches = np.ascontiguousarray(matches[mask])
        geometries.append(geometry)
    return geometries


def _matches(frame1: Frame, frame2: Frame, points: np.ndarray, centre1: np.ndarray,
             centre2: np.ndarray, options: SyntheticCollectionOptions,
             rng: np.random.Generator) -> np.ndarray:
    """The true correspondences SIFT would find and the random wrong ones, shuffled (M, 2)."""
    max_cos = np.cos(np.deg2rad(options.max_match_view_angle_deg))
    outliers_per_inlier = options.outlier_match_ratio / (1.0 - options.outlier_match_ratio)
    shared, a, b = np.intersect1d(frame1[0], frame2[0], assume_unique=True, return_indices=True)
    rays1, rays2 = centre1 - points[shared], centre2 - points[shared]
    cos = np.einsum("ij,ij->i", rays1, rays2) / (
        np.linalg.norm(rays1, axis=1) * np.linalg.norm(rays2, axis=1))
    keep = cos >= max_cos
    true = np.column_stack([frame1[1][a[keep]], frame2[1][b[keep]]])
    count = max(int(round(len(true) * outliers_per_inlier)), options.min_outlier_matches)
    if count:
        # Distinct keypoints on both sides, none already matched: one-to-one as a
        # cross-checked matcher gives.
        free1 = np.ones(len(frame1[2]), dtype=bool)
        free1[true[:, 0]] = False
        free2 = np.ones(len(frame2[2]), dtype=bool)
        free2[true[:, 1]] = False
        free1, free2 = np.flatnonzero(free1), np.flatnonzero(free2)
        count = min(count, len(free1), len(free2))
        wrong = np.column_stack([rng.choice(free1, count, replace=False),
                                 rng.choice(free2, count, replace=False)])
        true = np.vstack([true, wrong])
    return true[rng.permutation(len(true))].astype(np.uint32)


def _rays(camera: pycolmap.Camera, keypoints: np.ndarray) -> np.ndarray:
    """Homogeneous normalised image points (K, 3), distortion removed."""
    normalised = camera.cam_from_img(np.ascontiguousarray(keypoints, dtype=np.float64))
    return np.column_stack([normalised, np.ones(len(normalised))])


def _truth(camera: pycolmap.Camera, names: list[str], rotations: np.ndarray,
           translations: np.ndarray) -> pycolmap.Reconstruction:
    """The true cameras as a reconstruction (image ids as in the database)."""
    truth = pycolmap.Reconstruction()
    truth.add_camera_with_trivial_rig(camera)
    for k, (name, rotation, translation) in enumerate(zip(names, rotations, translations)):
        image = pycolmap.Image(name=name, camera_id=camera.camera_id, image_id=k + 1)
        truth.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation))
    return truth
