"""Synthetic image collections at scale, written into a COLMAP database.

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
from typing import Literal

import numpy as np
import pycolmap
from threadpoolctl import threadpool_limits

from ..core.options import Options, check_number, coerce_options
from .synthetic_city import CityOptions, PointIndex, build_city, grid_blocks, visible_points
from .synthetic_pairs import Frame, _retrieval_pairs, _write_pairs
from .synthetic_path import camera_path

__all__ = ["SyntheticCollection", "SyntheticCollectionOptions", "write_synthetic_collection"]

logger = logging.getLogger(__name__)


@dataclass(kw_only=True)
class SyntheticCollectionOptions(Options):
    """What a synthetic collection holds."""

    num_frames: int = 500
    random_seed: int = 0
    camera_model: Literal["SIMPLE_RADIAL", "PINHOLE"] = "SIMPLE_RADIAL"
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
