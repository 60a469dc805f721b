"""The scene of a synthetic collection: a grid of city blocks and the points each frame sees
(numpy only; the camera path through the streets is :mod:`.synthetic_path`'s, and
:mod:`.synthetic_collection` writes the database).

The streets run along the lines ``x = a * block_pitch_m`` and ``y = b * block_pitch_m``
(``a, b = 0 .. num_blocks``); a ring of blocks around that grid gives every street buildings on
both sides. Points lie on the facades (with some relief, so a facade is not exactly a plane), on
the street surface, and in the street furniture in front of the facades (visible from every
side). A frame sees a point when it projects into the image at a depth up to ``max_depth_m``,
its facade faces the camera within ``max_incidence_deg``, no building stands between them (the
blocks are taller than anything the camera can see over), and the detector picks it (a
probability falling with depth, and at most the strongest ``max_point_keypoints`` responses per
image, the same points in neighbouring frames as a real detector's would be).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.options import Options, check_number


@dataclass(kw_only=True)
class CityOptions(Options):
    """The street grid, the points on it, the camera path and what a frame sees."""

    block_pitch_m: float = 50.0  # one street's centre line to the next
    street_width_m: float = 14.0  # facade to facade
    building_height_m: float = 12.0
    # Mean number of times the path runs along each street; sets the grid's size from the path
    # length (more passes: more revisits and loop closures).
    street_passes: float = 2.0
    frame_spacing_m: float = 1.5  # mean distance between consecutive frames
    camera_height_m: float = 1.6
    corner_radius_m: float = 8.0  # corners of the path are rounded over about this radius
    facade_point_density_per_m2: float = 30.0
    facade_relief_m: float = 0.4  # points stand out of their facade by up to this much
    ground_point_density_per_m2: float = 0.5
    object_points_per_m: float = 3.0  # street furniture per metre of facade
    min_depth_m: float = 0.5
    max_depth_m: float = 30.0
    max_incidence_deg: float = 80.0  # between a facade's normal and the ray to the camera
    detection_probability: float = 0.9  # of a visible point close to the camera
    # Frames spent looking in one direction before choosing another (mean).
    look_segment_frames: float = 25.0

    def __post_init__(self) -> None:
        check_number(self, "block_pitch_m", "building_height_m", "street_passes",
                     "frame_spacing_m", "camera_height_m", "corner_radius_m",
                     "max_depth_m", "look_segment_frames", low=0.0, low_open=True)
        check_number(self, "street_width_m", low=12.0, high=self.block_pitch_m, high_open=True)
        check_number(self, "facade_point_density_per_m2", "facade_relief_m",
                     "ground_point_density_per_m2", "object_points_per_m", low=0.0)
        check_number(self, "min_depth_m", low=0.0, high=self.max_depth_m, high_open=True)
        check_number(self, "max_incidence_deg", low=0.0, high=90.0, low_open=True)
        check_number(self, "detection_probability", low=0.0, high=1.0, low_open=True)


@dataclass(frozen=True)
class City:
    """The scene: building footprints and 3D points (with what a detector would make of them).

    Attributes
    ----------
    num_blocks : int
        Blocks along each side of the grid the path walks (``num_blocks + 1`` streets each way).
    footprints : ndarray, shape (B, 4)
        ``xmin, ymin, xmax, ymax`` of every building, the ring around the grid included.
    points : ndarray, shape (M, 3)
    normals : ndarray, shape (M, 3)
        Unit normal of the surface a point lies on; zero for street furniture, which is seen
        from every side.
    strengths : ndarray, shape (M,)
        The detector's response to each point (uniform in [0, 1]); each image keeps its
        strongest.
    """

    num_blocks: int
    footprints: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    strengths: np.ndarray

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"{self.points.shape=} but expected (M, 3)")
        if self.normals.shape != self.points.shape or self.strengths.shape != self.points.shape[:1]:
            raise ValueError(f"{self.normals.shape=} and {self.strengths.shape=} but expected "
                             f"{self.points.shape} and {self.points.shape[:1]}")


def grid_blocks(num_frames: int, options: CityOptions) -> int:
    """Blocks per side so that the path passes each street about ``street_passes`` times.

    A grid of ``k x k`` blocks has ``2 k (k + 1)`` street segments of ``block_pitch_m``.
    """
    path_m = max(num_frames - 1, 1) * options.frame_spacing_m
    k = 1
    while 2 * k * (k + 1) * options.block_pitch_m * options.street_passes < path_m:
        k += 1
    return k


def build_city(num_blocks: int, options: CityOptions, rng: np.random.Generator) -> City:
    """Buildings and points of a ``num_blocks x num_blocks`` grid with its ring of blocks."""
    pitch, half = options.block_pitch_m, (options.block_pitch_m - options.street_width_m) / 2
    ring = np.arange(-1, num_blocks + 1)
    centres = pitch * (np.stack(np.meshgrid(ring, ring, indexing="ij"), -1).reshape(-1, 2) + 0.5)
    footprints = np.hstack([centres - half, centres + half])
    chunks = [_facade_points(centres, num_blocks, half, options, rng),
              _ground_points(footprints, num_blocks, options, rng)]
    points = np.vstack([c[0] for c in chunks])
    normals = np.vstack([c[1] for c in chunks])
    return City(num_blocks=num_blocks, footprints=footprints, points=points, normals=normals,
                strengths=rng.uniform(size=len(points)))


def _facade_points(centres: np.ndarray, num_blocks: int, half: float, options: CityOptions,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points on every facade that faces a street of the ring, and the furniture before it."""
    points, normals = [], []
    low, high = -0.5 * options.block_pitch_m, (num_blocks + 0.5) * options.block_pitch_m
    length, height = 2 * half, options.building_height_m
    for centre in centres:
        for normal in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
            n = np.array(normal)
            face_centre = centre + half * n
            if np.any(face_centre + n * options.street_width_m / 2 < low) or \
                    np.any(face_centre + n * options.street_width_m / 2 > high):
                continue  # faces away from every street of the ring
            along = np.array([-n[1], n[0]])
            count = rng.poisson(options.facade_point_density_per_m2 * length * height)
            s = rng.uniform(-half, half, count)
            out = options.facade_relief_m * rng.uniform(size=count) ** 2
            xy = face_centre + s[:, None] * along + out[:, None] * n
            points.append(np.column_stack([xy, rng.uniform(0.0, height, count)]))
            normals.append(np.tile([n[0], n[1], 0.0], (count, 1)))
            count = rng.poisson(options.object_points_per_m * length)
            s = rng.uniform(-half, half, count)
            out = rng.uniform(0.5, min(2.5, options.street_width_m / 2), count)
            xy = face_centre + s[:, None] * along + out[:, None] * n
            points.append(np.column_stack([xy, rng.uniform(0.0, 3.0, count)]))
            normals.append(np.zeros((count, 3)))
    return np.vstack(points), np.vstack(normals)


def _ground_points(footprints: np.ndarray, num_blocks: int, options: CityOptions,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points on the street surface between the buildings of the ring."""
    low, high = -0.5 * options.block_pitch_m, (num_blocks + 0.5) * options.block_pitch_m
    count = rng.poisson(options.ground_point_density_per_m2 * (high - low) ** 2)
    xy = rng.uniform(low, high, (count, 2))
    inside = np.zeros(count, dtype=bool)
    for box in footprints:
        inside |= np.all((xy >= box[:2]) & (xy <= box[2:]), axis=1)
    xy = xy[~inside]
    return np.column_stack([xy, np.zeros(len(xy))]), np.tile([0.0, 0.0, 1.0], (len(xy), 1))


class PointIndex:
    """The city's points binned on a square grid of the ground plane, for view queries; the
    points, normals and strengths are stored cell by cell, so a query reads contiguous runs."""

    def __init__(self, city: City, cell_m: float) -> None:
        self.cell_m = cell_m
        self.origin = city.points[:, :2].min(axis=0)
        cells = np.floor((city.points[:, :2] - self.origin) / cell_m).astype(np.int64)
        self.shape = cells.max(axis=0) + 1
        keys = cells[:, 0] * self.shape[1] + cells[:, 1]
        order = np.argsort(keys, kind="stable")
        self.ids = order
        self.points = city.points[order]
        self.normals = city.normals[order]
        self.has_normal = np.any(self.normals != 0.0, axis=1)
        self.strengths = city.strengths[order]
        self.starts = np.searchsorted(keys[order], np.arange(self.shape[0] * self.shape[1] + 1))

    def in_view(self, centre: np.ndarray, radius_m: float, forward: np.ndarray,
                half_angle_rad: float) -> np.ndarray:
        """Positions (into the sorted arrays) of the points in the cells that may hold points
        within ``radius_m`` of ``centre`` and ``half_angle_rad`` of the ground-plane viewing
        direction ``forward``."""
        low = np.floor((centre[:2] - radius_m - self.origin) / self.cell_m).astype(np.int64)
        high = np.floor((centre[:2] + radius_m - self.origin) / self.cell_m).astype(np.int64)
        low, high = np.maximum(low, 0), np.minimum(high, self.shape - 1)
        gx, gy = np.meshgrid(np.arange(low[0], high[0] + 1), np.arange(low[1], high[1] + 1),
                             indexing="ij")
        middle = self.origin + (np.column_stack([gx.ravel(), gy.ravel()]) + 0.5) * self.cell_m
        offset = middle - centre[:2]
        reach = np.hypot(offset[:, 0], offset[:, 1])
        cell_radius = self.cell_m / np.sqrt(2.0)
        # A cell may hold points in view if its centre is within the view angle widened by the
        # angle the cell subtends, or the camera is inside or next to it.
        cos_angle = offset @ forward / np.maximum(reach, 1e-9)
        widened = half_angle_rad + np.arcsin(np.clip(cell_radius / np.maximum(reach, 1e-9), 0, 1))
        keep = (reach <= radius_m + cell_radius) & (
            (reach <= cell_radius) | (cos_angle >= np.cos(np.minimum(widened, np.pi))))
        keys = (gx.ravel() * self.shape[1] + gy.ravel())[keep]
        runs = [np.arange(self.starts[k], self.starts[k + 1]) for k in keys
                if self.starts[k + 1] > self.starts[k]]
        return np.concatenate(runs) if runs else np.zeros(0, dtype=np.int64)


def visible_points(city: City, index: PointIndex, centre: np.ndarray, rotation: np.ndarray,
                   project: Callable[[np.ndarray], np.ndarray], image_size_px: tuple[int, int],
                   half_fov_rad: float, max_point_keypoints: int, options: CityOptions,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The points one frame detects and their exact projections.

    Parameters
    ----------
    city : City
    index : PointIndex
        ``city.points`` binned.
    centre : ndarray, shape (3,)
    rotation : ndarray, shape (3, 3)
        ``cam_from_world``.
    project : callable
        Camera-frame points (K, 3) with positive depth to pixels (K, 2), distortion included.
    image_size_px : (int, int)
        Width and height.
    half_fov_rad : float
        Largest angle between the viewing direction and a ray into the image (its corners'
        rays); rays further out are not projected, so a distortion model that folds them back
        into the image never makes them visible.
    max_point_keypoints : int
        The strongest this many detected points are kept.
    options : CityOptions
    rng : numpy.random.Generator

    Returns
    -------
    ids : ndarray of int64, shape (K,)
        Point indices, sorted.
    pixels : ndarray, shape (K, 2)
    """
    forward = rotation[2, :2] / max(float(np.linalg.norm(rotation[2, :2])), 1e-12)
    # The viewing direction leaves the ground plane by the pitch, which widens the ground-plane
    # angle the image spans.
    half_angle = half_fov_rad + float(np.arcsin(min(abs(rotation[2, 2]), 1.0)))
    rows = index.in_view(centre, options.max_depth_m, forward, half_angle)
    offset = index.points[rows] - centre
    depth = offset @ rotation[2]
    distance = np.sqrt(np.einsum("ij,ij->i", offset, offset))
    keep = (depth >= options.min_depth_m) & (distance <= options.max_depth_m) \
        & (depth >= np.cos(half_fov_rad) * distance)
    rows, offset, distance = rows[keep], offset[keep], distance[keep]
    # The facade must face the camera: cos(angle to the normal) >= cos(max_incidence_deg).
    facing = -np.einsum("ij,ij->i", index.normals[rows], offset)
    keep = ~index.has_normal[rows] | (
        facing >= np.cos(np.deg2rad(options.max_incidence_deg)) * distance)
    rows, offset, distance = rows[keep], offset[keep], distance[keep]
    pixels = project(offset @ rotation.T)
    width, height = image_size_px
    keep = np.all(np.isfinite(pixels), axis=1) & (pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) \
        & (pixels[:, 0] < width) & (pixels[:, 1] < height)
    keep[keep] &= ~_occluded(city, centre, index.points[rows[keep]], options.max_depth_m)
    rows, pixels, distance = rows[keep], pixels[keep], distance[keep]
    # Far points are smaller in the image and found less often.
    detect = options.detection_probability * (1.0 - (distance / options.max_depth_m) ** 2)
    keep = rng.uniform(size=len(rows)) < detect
    rows, pixels = rows[keep], pixels[keep]
    if len(rows) > max_point_keypoints:
        strongest = np.argpartition(-index.strengths[rows], max_point_keypoints)
        rows, pixels = rows[strongest[:max_point_keypoints]], pixels[strongest[:max_point_keypoints]]
    ids = index.ids[rows]
    order = np.argsort(ids)
    return ids[order], pixels[order]


def _occluded(city: City, centre: np.ndarray, points: np.ndarray, radius_m: float) -> np.ndarray:
    """Whether the ground-plane segment from ``centre`` to each point crosses a building.

    Every point is at most as high as the buildings, so a segment crossing a footprint is
    blocked (slab test against footprints shrunk by 5 cm, so a point on a facade is not hidden
    by its own building).
    """
    boxes = city.footprints
    near = np.all((boxes[:, :2] - radius_m <= centre[:2]) & (boxes[:, 2:] + radius_m >= centre[:2]),
                  axis=1)
    boxes = boxes[near]
    blocked = np.zeros(len(points), dtype=bool)
    if len(boxes) == 0 or len(points) == 0:
        return blocked
    direction = points[:, :2] - centre[:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / direction
        for box in boxes:
            t1 = (box[:2] + 0.05 - centre[:2]) * inverse
            t2 = (box[2:] - 0.05 - centre[:2]) * inverse
            t_in = np.nanmax(np.minimum(t1, t2), axis=1)
            t_out = np.nanmin(np.maximum(t1, t2), axis=1)
            blocked |= (t_out > np.maximum(t_in, 0.0)) & (t_in < 1.0)
    return blocked
