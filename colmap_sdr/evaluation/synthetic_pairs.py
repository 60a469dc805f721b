"""The pairs of a synthetic collection (:mod:`.synthetic_collection`, whose docstring says how
they are made): retrieval-style pairs of frames, their true and false matches, and verified
two-view geometries with the relative pose refined from the truth on the inliers
(:mod:`.synthetic_two_view`), written into the database.

The functions take the collection's ``SyntheticCollectionOptions`` as ``options`` (typed as
their base class: importing that class here would make the two modules import each other).
"""

from __future__ import annotations

import numpy as np
import pycolmap
import scipy.sparse
import scipy.spatial

from ..core.options import Options
from .synthetic_two_view import refine_relative_poses, sampson_errors_px, skew

_Config = pycolmap.TwoViewGeometryConfiguration
_PAIRS_PER_TRANSACTION = 2000

# A frame as synthetic_collection._write_frames writes it: its point ids (sorted), the index of
# each one's keypoint, its keypoints.
Frame = tuple[np.ndarray, np.ndarray, np.ndarray]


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
                 translations: np.ndarray, options: Options,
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
                         options: Options) -> list[pycolmap.TwoViewGeometry]:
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
             centre2: np.ndarray, options: Options,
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
