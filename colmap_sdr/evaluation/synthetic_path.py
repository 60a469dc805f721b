"""The camera path of a synthetic collection through the street grid of :mod:`.synthetic_city`
(numpy and scipy only).

The path is a random walk through the grid's intersections (straight on more often than
turning), its corners rounded, with a smooth sideways drift between the sidewalks; along it the
camera looks ahead for a while, then to one side, then ahead again.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d

from ..core.so3 import project_to_so3
from .synthetic_city import CityOptions

__all__ = ["camera_path"]

# Directions of the walk on the grid: east, north, west, south.
_STEPS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]])
# Where the camera looks relative to the walking direction (deg) and how often each is chosen.
_LOOK_OFFSETS_DEG = np.array([0.0, 35.0, -35.0, 80.0, -80.0])
_LOOK_WEIGHTS = np.array([0.4, 0.15, 0.15, 0.15, 0.15])


def camera_path(num_frames: int, num_blocks: int, options: CityOptions,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres and ``cam_from_world`` rotations of a walk through the street grid.

    Returns
    -------
    centres : ndarray, shape (N, 3)
    rotations : ndarray, shape (N, 3, 3)
        COLMAP's convention: camera x right, y down, z the viewing direction.
    """
    step_m = 0.5
    increments = options.frame_spacing_m * np.clip(
        1.0 + 0.3 * _smooth_noise(num_frames, 10, rng), 0.2, None)
    arc = np.concatenate([[0.0], np.cumsum(increments[1:])])
    # Rounding the corners shortens the walk a little: walk 10 % and a block further.
    corners = _grid_walk(1.1 * arc[-1] + 2 * options.block_pitch_m, num_blocks, options, rng)
    dense = _densify(corners, step_m)
    # The sideways drift between the sidewalks is added before the corners are rounded: an
    # offset of a rounded corner towards its inside would fold the path over itself.
    tangent = np.gradient(dense, axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    normal = np.column_stack([-tangent[:, 1], tangent[:, 0]])
    drift = (options.street_width_m / 2 - 5.0) * np.tanh(
        _smooth_noise(len(dense), int(30 / step_m), rng))
    dense = dense + drift[:, None] * normal
    window = max(1, int(round(2 * options.corner_radius_m / step_m)))
    dense = uniform_filter1d(dense, window, axis=0, mode="nearest")
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    start = options.corner_radius_m  # skip the start, where the smoothing pulls the path inward
    arc = arc + start
    xy = np.column_stack([np.interp(arc, length, dense[:, k]) for k in range(2)])
    ahead = np.column_stack([np.interp(arc + 0.5, length, dense[:, k]) for k in range(2)])
    behind = np.column_stack([np.interp(arc - 0.5, length, dense[:, k]) for k in range(2)])
    heading = np.arctan2(*(ahead - behind)[:, ::-1].T)
    z = options.camera_height_m + 0.05 * _smooth_noise(num_frames, 5, rng)
    yaw = heading + np.deg2rad(_look_offsets_deg(num_frames, options.look_segment_frames, rng)
                               + rng.normal(0.0, 3.0, num_frames))
    pitch = np.deg2rad(4.0 + 3.0 * _smooth_noise(num_frames, 15, rng)
                       + rng.normal(0.0, 1.0, num_frames))
    roll = np.deg2rad(rng.normal(0.0, 1.5, num_frames))
    return np.column_stack([xy, z]), _rotations(yaw, pitch, roll)


def _smooth_noise(count: int, window: int, rng: np.random.Generator) -> np.ndarray:
    """Gaussian noise averaged over ``window`` samples, rescaled to unit standard deviation."""
    noise = uniform_filter1d(rng.normal(size=count + 2 * window), max(window, 1), mode="wrap")
    noise = noise[window:window + count]
    return noise / max(float(noise.std()), 1e-12) if count > 1 else noise


def _grid_walk(length_m: float, num_blocks: int, options: CityOptions,
               rng: np.random.Generator) -> np.ndarray:
    """Intersections of a random walk of at least ``length_m`` (straight on: 1/2, turns: 1/4)."""
    node = rng.integers(0, num_blocks + 1, 2)
    heading = int(rng.integers(4))
    nodes = [node.copy()]
    walked = 0.0
    while walked < length_m:
        choices, weights = [], []
        for turn, weight in ((0, 0.5), (1, 0.25), (-1, 0.25)):
            candidate = (heading + turn) % 4
            target = node + _STEPS[candidate]
            if np.all((target >= 0) & (target <= num_blocks)):
                choices.append(candidate)
                weights.append(weight)
        if not choices:  # a dead end: turn back
            choices, weights = [(heading + 2) % 4], [1.0]
        heading = int(rng.choice(choices, p=np.array(weights) / np.sum(weights)))
        node = node + _STEPS[heading]
        nodes.append(node.copy())
        walked += options.block_pitch_m
    return options.block_pitch_m * np.array(nodes, dtype=np.float64)


def _densify(corners: np.ndarray, step_m: float) -> np.ndarray:
    """Points every ``step_m`` along the polyline through ``corners``."""
    pieces = []
    for a, b in zip(corners[:-1], corners[1:]):
        count = max(int(np.ceil(np.linalg.norm(b - a) / step_m)), 1)
        pieces.append(a + np.linspace(0.0, 1.0, count, endpoint=False)[:, None] * (b - a))
    pieces.append(corners[-1:])
    return np.vstack(pieces)


def _look_offsets_deg(count: int, segment_frames: float, rng: np.random.Generator) -> np.ndarray:
    """Where the camera looks relative to the walking direction: segments of one choice each,
    smoothed so the camera turns over a few frames."""
    offsets = np.empty(count)
    k = 0
    while k < count:
        run = 1 + int(rng.geometric(1.0 / segment_frames))
        offsets[k:k + run] = rng.choice(_LOOK_OFFSETS_DEG, p=_LOOK_WEIGHTS)
        k += run
    return uniform_filter1d(offsets, 7, mode="nearest")


def _rotations(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """``cam_from_world`` rotations of cameras looking along (yaw, pitch) in a z-up world."""
    forward = np.column_stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                               np.sin(pitch)])
    right = np.column_stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)])
    down = np.cross(forward, right)
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = c * right + s * down, -s * right + c * down  # roll about the viewing direction
    return project_to_so3(np.stack([right, down, forward], axis=1))
