"""Small synthetic collections on three camera layouts, with position priors.

The scene is about 100 m across; the camera (PINHOLE, focal-length prior) follows one of

- ``"free"``: a free-flying set, centres scattered over a shell 45 to 70 m from the middle and
  10 to 40 m up, each looking at a point near the middle; points in a 60 x 60 x 15 m block;
- ``"strip"``: a lawnmower drone survey, four 100 m strips 20 m apart at 40 m, looking straight
  down (heading along the strip); points on the ground, 0 to 8 m high, 130 x 100 m;
- ``"road"``: a straight forward-driving path, 100 m along a street at 1.6 m, looking ahead;
  points on two facades 8 m either side (0 to 12 m high) and on the road.

A frame detects the points in front of it, inside the image and within ``max_depth_m`` (no
occlusion); keypoints, retrieval pairs, matches with outliers and verified two-view geometries
are made as :mod:`.synthetic_collection` makes them. Priors (:func:`write_position_priors`) are
the true centres with Gaussian noise, a fraction replaced by gross errors, as Cartesian pose
priors with their covariance.
"""

from __future__ import annotations

import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pycolmap
from threadpoolctl import threadpool_limits

from ..core.options import Options, check_number, coerce_options
from .synthetic_collection import SyntheticCollectionOptions, _camera, _truth, _write_frames
from .synthetic_pairs import _retrieval_pairs, _write_pairs

Layout = Literal["free", "strip", "road"]
LAYOUTS: tuple[str, ...] = typing.get_args(Layout)


@dataclass(kw_only=True)
class LayoutOptions(Options):
    """A layout collection: the layout, its size and the matching of
    :class:`~.synthetic_collection.SyntheticCollectionOptions` (``collection``)."""

    layout: Layout = "free"
    num_frames: int = 80
    num_points: int = 6000
    max_depth_m: float = 60.0
    random_seed: int = 0
    collection: SyntheticCollectionOptions = field(default_factory=lambda: SyntheticCollectionOptions(
        camera_model="PINHOLE", num_partners=20, max_keypoints_per_image=2000,
        num_clutter_keypoints=300))

    def __post_init__(self) -> None:
        check_number(self, "num_frames", low=8, integer=True)
        check_number(self, "num_points", low=100, integer=True)
        check_number(self, "max_depth_m", low=0.0, low_open=True)


def _look_at(centres: np.ndarray, targets: np.ndarray, up: np.ndarray) -> np.ndarray:
    """cam_from_world rotations (n, 3, 3) looking from ``centres`` at ``targets``, image y
    down along -``up`` (rows: the camera's x, y, z axes in the world)."""
    z = targets - centres
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    x = np.cross(z, np.broadcast_to(up, z.shape))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def layout_scene(layout: str, num_frames: int, num_points: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The true centres (n, 3), cam_from_world rotations (n, 3, 3) and points (p, 3) of a
    layout (module docstring), in metres, z up."""
    up = np.array([0.0, 0.0, 1.0])
    if layout == "free":
        azimuth = rng.uniform(0.0, 2 * np.pi, num_frames)
        radius = rng.uniform(45.0, 70.0, num_frames)
        height = rng.uniform(10.0, 40.0, num_frames)
        centres = np.column_stack([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
        targets = rng.uniform([-10, -10, 0], [10, 10, 8], (num_frames, 3))
        points = rng.uniform([-30, -30, 0], [30, 30, 15], (num_points, 3))
        return centres, _look_at(centres, targets, up), points
    if layout == "strip":
        per_strip = int(np.ceil(num_frames / 4))
        along = np.linspace(-50.0, 50.0, per_strip)
        centres, headings = [], []
        for strip, y in enumerate((-30.0, -10.0, 10.0, 30.0)):
            xs = along if strip % 2 == 0 else along[::-1]  # the lawnmower turns
            centres += [(x, y, 40.0) for x in xs]
            headings += [1.0 if strip % 2 == 0 else -1.0] * per_strip
        centres = np.array(centres[:num_frames]) + rng.normal(0.0, 0.3, (num_frames, 3))
        heading = np.array(headings[:num_frames])
        # Looking down, image x to the right of the flight: rows x, y, z of cam_from_world.
        x = np.column_stack([np.zeros(num_frames), -heading, np.zeros(num_frames)])
        z = np.tile([0.0, 0.0, -1.0], (num_frames, 1))
        rotations = np.stack([x, np.cross(z, x), z], axis=1)
        points = rng.uniform([-65, -50, 0], [65, 50, 8], (num_points, 3))
        return centres, rotations, points
    along = np.linspace(0.0, 100.0, num_frames)
    centres = np.column_stack([along, rng.normal(0.0, 0.05, num_frames),
                               1.6 + rng.normal(0.0, 0.02, num_frames)])
    targets = centres + np.array([30.0, 0.0, 0.0]) + rng.normal(0.0, 0.5, (num_frames, 3))
    side = rng.integers(0, 3, num_points)  # left facade, right facade, road
    x = rng.uniform(-10.0, 160.0, num_points)
    y = np.where(side == 0, 8.0, np.where(side == 1, -8.0, rng.uniform(-7.5, 7.5, num_points)))
    z = np.where(side == 2, 0.0, rng.uniform(0.0, 12.0, num_points))
    return centres, _look_at(centres, targets, up), np.column_stack([x, y, z])


def _visible(points: np.ndarray, camera: pycolmap.Camera, size: tuple[int, int],
             max_depth_m: float, max_points: int, rng: np.random.Generator):
    """``visible(centre, rotation)`` for :func:`~.synthetic_collection._write_frames`: the
    points in front, in the image and within ``max_depth_m``, at most ``max_points`` of them."""

    def visible(centre: np.ndarray, rotation: np.ndarray):
        in_camera = (points - centre) @ rotation.T
        ahead = np.flatnonzero((in_camera[:, 2] > 0.5) & (in_camera[:, 2] < max_depth_m))
        pixels = np.asarray(camera.img_from_cam(np.ascontiguousarray(in_camera[ahead])))
        inside = np.all((pixels >= 0) & (pixels < np.array(size)), axis=1)
        ids, pixels = ahead[inside], pixels[inside]
        if ids.size > max_points:
            keep = np.sort(rng.choice(ids.size, max_points, replace=False))
            ids, pixels = ids[keep], pixels[keep]
        return ids, pixels

    return visible


@dataclass(frozen=True)
class LayoutCollection:
    database_path: Path
    truth: pycolmap.Reconstruction  # true cameras, image ids as in the database
    centres: np.ndarray  # (n, 3) true centres, row k is image id k + 1
    num_verified_pairs: int


def write_layout_collection(database_path: str | Path,
                            options: LayoutOptions | dict | None = None) -> LayoutCollection:
    """A layout collection written into a new COLMAP database (no priors yet)."""
    options = coerce_options(options, LayoutOptions)
    path = Path(database_path)
    if path.exists():
        raise FileExistsError(f"{path} exists; a layout collection is written to a new database")
    collection = options.collection
    rng = np.random.default_rng(options.random_seed)
    centres, rotations, points = layout_scene(options.layout, options.num_frames,
                                              options.num_points, rng)
    translations = -np.einsum("nij,nj->ni", rotations, centres)
    camera = _camera(collection)
    size = (collection.image_width_px, collection.image_height_px)
    names = [f"{options.layout}{k + 1:04d}.jpg" for k in range(options.num_frames)]
    scene = types.SimpleNamespace(points=points)
    visible = _visible(points, camera, size, options.max_depth_m,
                       collection.max_keypoints_per_image - collection.num_clutter_keypoints, rng)
    with threadpool_limits(limits=1, user_api="blas"), pycolmap.Database.open(path) as database:
        with pycolmap.DatabaseTransaction(database):
            frames = _write_frames(database, camera, scene, centres, rotations, names,
                                   collection, rng, visible=visible)
        pairs = _retrieval_pairs([f[0] for f in frames], len(points), centres,
                                 collection.num_partners)
        _, verified = _write_pairs(database, camera, scene, frames, pairs, centres, rotations,
                                   translations, collection, rng)
    return LayoutCollection(path, _truth(camera, names, rotations, translations), centres,
                            int(verified.sum()))


def write_position_priors(database_path: str | Path, centres: np.ndarray, stddev_m: float,
                          gross_fraction: float, rng: np.random.Generator,
                          gross_range_m: tuple[float, float] = (20.0, 50.0)) -> np.ndarray:
    """Cartesian position priors of images 1 .. n: the true ``centres`` with isotropic noise of
    ``stddev_m`` (and that covariance), ``gross_fraction`` of them moved by ``gross_range_m``
    in a random direction instead. Returns the mask of the gross ones.

    The noise is drawn first: generators seeded alike give every fraction the same noise on
    the priors that stay, so settings that differ in the fraction alone compare the gross
    errors' effect and nothing else."""
    n = centres.shape[0]
    positions = centres + rng.normal(0.0, stddev_m, centres.shape)
    gross = np.zeros(n, dtype=bool)
    gross[rng.choice(n, int(round(gross_fraction * n)), replace=False)] = True
    directions = rng.normal(size=(int(gross.sum()), 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    positions[gross] = centres[gross] + directions * rng.uniform(*gross_range_m, (gross.sum(), 1))
    with pycolmap.Database.open(str(database_path)) as database:
        images = {image.image_id: image for image in database.read_all_images()}
        for k in range(n):
            prior = pycolmap.PosePrior()
            prior.corr_data_id = images[k + 1].data_id
            prior.position = positions[k]
            prior.position_covariance = stddev_m ** 2 * np.eye(3)
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            database.write_pose_prior(prior)
    return gross
