"""Rotation averaging over the frames of multi-camera rigs (:mod:`colmap_sdr.core.rigs`).

Image i of frame f (sensor s) has R_i = R_s R_f. A verified pair (i, j) measures
R_ij = R_j R_i^T = R_t R_g R_f^T R_s^T, so with the sensors' rotations known it measures the
frames' relative rotation

    R_fg = R_g R_f^T = R_t^T R_ij R_s,

and a pair within one frame measures only the calibration (R_t R_s^T), not the frames: it is
no edge to average. Several pairs between the same two frames (a stereo rig has up to four)
give several readings of one R_fg; they are combined into one edge by a robust mean
(:func:`frame_edges`), so that the averaging of section 4.1 runs on the frame graph unchanged.
The sensors' rotations of a rig whose calibration is unknown come from an averaging of the
images first (:func:`estimate_sensor_rotations`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.rigs import RigLayout
from ..core.so3 import project_to_so3, rotation_angles_deg

# The readings of one frame pair within this angle of their medoid are averaged; the rest are
# taken as outliers of that pair (a wrong two-view pose among right ones).
READING_AGREEMENT_DEG = 5.0


@dataclass(frozen=True)
class FrameEdges:
    """The frame graph of a view graph: one edge per pair of frames with a verified image pair
    between them, its relative rotation R_fg (frame f < g), and, per image edge, its frame
    edge (-1 for a pair inside one frame)."""

    edges: np.ndarray  # (p, 2) int64 frame pairs, f < g
    relative_rotations: np.ndarray  # (p, 3, 3)
    edge_of: np.ndarray  # (m,) int64 row of ``edges`` of each image edge, -1 within a frame
    # (m,) angle (deg) between each image edge's reading of R_fg and the combined one (0 for
    # a frame pair of one reading), NaN within a frame.
    reading_errors_deg: np.ndarray


def _robust_mean(readings: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The weighted chordal mean of the readings within READING_AGREEMENT_DEG of their medoid
    (the reading with the smallest summed angle to the others), projected to SO(3)."""
    if readings.shape[0] == 1:
        return readings[0]
    k = readings.shape[0]
    angles = rotation_angles_deg(readings[:, None], readings[None, :]).reshape(k, k)
    medoid = readings[np.argmin(angles.sum(axis=1))]
    close = rotation_angles_deg(readings, medoid[None]) <= READING_AGREEMENT_DEG
    return project_to_so3(np.einsum("k,kab->ab", weights[close], readings[close]))


def frame_edges(layout: RigLayout, edges: np.ndarray, relative_rotations: np.ndarray,
                num_inliers: np.ndarray) -> FrameEdges:
    """The frame graph of image ``edges`` (m, 2) with their ``relative_rotations``
    cam2_from_cam1 (module docstring); each frame pair's readings are combined by
    :func:`_robust_mean`, weighted by their inlier counts."""
    frames = layout.frames
    f, g = frames[edges[:, 0]], frames[edges[:, 1]]
    sensor_i = layout.sensor_rotations[edges[:, 0]]
    sensor_j = layout.sensor_rotations[edges[:, 1]]
    # R_fg of every pair, its frames in the pair's order.
    readings = np.einsum("mba,mbc,mcd->mad", sensor_j, relative_rotations, sensor_i)
    swap = f > g
    readings[swap] = np.transpose(readings[swap], (0, 2, 1))
    lo, hi = np.minimum(f, g), np.maximum(f, g)
    between = lo != hi
    keys, edge_of = np.unique(np.column_stack([lo, hi])[between], axis=0, return_inverse=True)
    edge_of = edge_of.reshape(-1)
    of_image_edge = np.full(edges.shape[0], -1, dtype=np.int64)
    of_image_edge[between] = edge_of
    rows = np.flatnonzero(between)
    order = np.argsort(edge_of, kind="stable")
    starts = np.searchsorted(edge_of[order], np.arange(keys.shape[0] + 1))
    combined = np.empty((keys.shape[0], 3, 3))
    weights = np.asarray(num_inliers, dtype=np.float64)
    reading_errors = np.full(edges.shape[0], np.nan)
    for row in range(keys.shape[0]):
        members = rows[order[starts[row]:starts[row + 1]]]
        combined[row] = _robust_mean(readings[members], weights[members])
        reading_errors[members] = (0.0 if members.size == 1 else rotation_angles_deg(
            readings[members], combined[row][None]))
    return FrameEdges(keys.astype(np.int64).reshape(-1, 2), combined, of_image_edge,
                      reading_errors)


def image_rotations(layout: RigLayout, frame_rotations: np.ndarray) -> np.ndarray:
    """R_i = R_s R_f of every node (n, 3, 3) from its frame's rotation (num_frames, 3, 3;
    NaN rows stay NaN)."""
    return np.einsum("kab,kbc->kac", layout.sensor_rotations, frame_rotations[layout.frames])


def pair_errors_deg(layout: RigLayout, rotations: np.ndarray, edges: np.ndarray,
                    relative_rotations: np.ndarray) -> np.ndarray:
    """The angle between each image pair's relative rotation and R_j R_i^T of ``rotations``
    (NaN where a node has none)."""
    predicted = np.einsum("mab,mcb->mac", rotations[edges[:, 1]], rotations[edges[:, 0]])
    return rotation_angles_deg(predicted, relative_rotations)


def estimate_sensor_rotations(layout: RigLayout, rotations: np.ndarray) -> np.ndarray:
    """R_s of every node (n, 3, 3) whose sensor pose is unknown, from images' rotations
    (n, 3, 3, NaN where none) averaged without the rig: per sensor, the robust mean over its
    frames of R_i R_f^T, R_f read from the frame's nodes of known sensors (R_s^T R_i); the
    known rows are kept. A sensor seen in no frame beside a known one keeps the identity."""
    estimated = layout.sensor_rotations.copy()
    has = np.all(np.isfinite(rotations), axis=(1, 2))
    frame_rotation = np.full((layout.num_frames, 3, 3), np.nan)
    reference = layout.known & has
    readings = layout.frame_rotations(np.where(has[:, None, None], rotations, np.eye(3)))
    for frame in np.unique(layout.frames[reference]):
        members = reference & (layout.frames == frame)
        frame_rotation[frame] = _robust_mean(readings[members], np.ones(int(members.sum())))
    for sensor in np.unique(layout.sensor_ids[~layout.known]):
        nodes = np.flatnonzero((layout.sensor_ids == sensor) & ~layout.known & has)
        nodes = nodes[np.all(np.isfinite(frame_rotation[layout.frames[nodes]]), axis=(1, 2))]
        if not nodes.size:
            continue
        per_frame = np.einsum("kab,kcb->kac", rotations[nodes],
                              frame_rotation[layout.frames[nodes]])
        estimated[layout.sensor_ids == sensor] = _robust_mean(per_frame,
                                                              np.ones(nodes.size))
    return estimated
