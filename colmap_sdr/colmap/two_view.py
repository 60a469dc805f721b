"""The relative pose of a verified pair that COLMAP stored none for (seed Table 1, step 3).

Epipolar pairs go through the essential matrix E (stored, or ``K2^T F K1`` from the fundamental
matrix and the intrinsics) and the cheirality check of its four decompositions; planar and
panoramic pairs through their homography (pycolmap's decomposition).
"""

from __future__ import annotations

import numpy as np
import pycolmap

_Config = pycolmap.TwoViewGeometryConfiguration
# Configurations whose relative pose can be recovered from E or F.
EPIPOLAR_CONFIGS = frozenset({_Config.CALIBRATED, _Config.UNCALIBRATED})
# Configurations without a usable two-view model.
REJECTED_CONFIGS = frozenset({_Config.UNDEFINED, _Config.DEGENERATE, _Config.WATERMARK})


def _homogeneous(points: np.ndarray) -> np.ndarray:
    """Rays (x, y, 1) of normalised image points (K, 2)."""
    return np.column_stack([points, np.ones(len(points))])


def _depths(rotation: np.ndarray, translation: np.ndarray, rays1: np.ndarray, rays2: np.ndarray):
    """Depths of each correspondence in camera 1 and camera 2 for the pose ``x2 = R x1 + t``.

    Solves ``d2 * r2 = d1 * R r1 + t`` in the least-squares sense for ``(d1, d2)`` per point
    (the midpoint triangulation of the two rays).
    """
    a = rays1 @ rotation.T  # R r1 per row
    b = rays2
    # Normal equations of min || d1 a - d2 b + t ||^2 over (d1, d2).
    aa = np.einsum("ij,ij->i", a, a)
    bb = np.einsum("ij,ij->i", b, b)
    ab = np.einsum("ij,ij->i", a, b)
    at = a @ translation
    bt = b @ translation
    det = aa * bb - ab * ab
    safe = np.where(np.abs(det) > 1e-12, det, np.inf)
    d1 = (ab * bt - bb * at) / safe
    d2 = (aa * bt - ab * at) / safe
    return d1, d2


def pose_from_essential(
    essential: np.ndarray, points1: np.ndarray, points2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, int]:
    """Relative pose ``cam2_from_cam1`` from an essential matrix, chosen by cheirality.

    COLMAP's E satisfies ``x2^T E x1 = 0`` with ``E = [t]_x R`` for ``x2 = R x1 + t`` (the seed's
    (4.1) with the roles of i and j swapped). Its SVD ``U diag(1, 1, 0) V^T`` gives the four
    candidates ``(U W V^T or U W^T V^T, +-u_3)``; the one with the most correspondences in front of
    both cameras is kept.

    Parameters
    ----------
    essential : ndarray, shape (3, 3)
    points1, points2 : ndarray, shape (K, 2)
        Normalised image points (``K^-1`` applied, undistorted) in camera 1 and camera 2.

    Returns
    -------
    rotation : ndarray, shape (3, 3)
    translation : ndarray, shape (3,)
        Unit translation.
    num_in_front : int
        Correspondences with positive depth in both cameras for the chosen pose.
    """
    essential = np.asarray(essential, dtype=np.float64)
    if essential.shape != (3, 3) or not np.all(np.isfinite(essential)):
        raise ValueError(f"essential.shape={essential.shape} but expected a finite (3, 3) matrix")
    if points1.shape != points2.shape or points1.ndim != 2 or points1.shape[1] != 2:
        raise ValueError(f"{points1.shape=} and {points2.shape=} but expected equal (K, 2)")
    u, _, vt = np.linalg.svd(essential)
    # Proper rotations need det(U) = det(V) = 1; flipping the sign of a singular vector pair
    # leaves E unchanged up to sign, which the epipolar constraint ignores.
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rays1, rays2 = _homogeneous(points1), _homogeneous(points2)
    best = None
    for rotation in (u @ w @ vt, u @ w.T @ vt):
        for translation in (u[:, 2], -u[:, 2]):
            d1, d2 = _depths(rotation, translation, rays1, rays2)
            count = int(np.count_nonzero((d1 > 0) & (d2 > 0)))
            if best is None or count > best[2]:
                best = (rotation, translation.copy(), count)
    return best


def essential_from_fundamental(
    fundamental: np.ndarray, calibration1: np.ndarray, calibration2: np.ndarray
) -> np.ndarray:
    """``E = K2^T F K1`` for COLMAP's ``x2^T F x1 = 0`` on pixel coordinates."""
    return calibration2.T @ fundamental @ calibration1


def recover_pose(geometry, calibrations: np.ndarray, i: int, j: int, swapped: bool,
                 points1: np.ndarray, points2: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Relative pose of edge (i, j) when the database stores none, or None if it has no model.

    Epipolar pairs go through E (stored, or ``K2^T F K1``) and its cheirality check; planar and
    panoramic pairs, whose E is unreliable or degenerate, through their homography (pycolmap's
    decomposition, also chosen by cheirality; a panoramic pair gets a near-zero translation).
    """
    if geometry.config in EPIPOLAR_CONFIGS:
        essential = _essential_of(geometry, calibrations, i, j, swapped)
        if essential is None:
            return None
        rotation, translation, _ = pose_from_essential(essential, points1, points2)
        return rotation, translation
    homography = geometry.H
    if homography is None or not np.any(homography):
        return None
    homography = np.asarray(homography, dtype=np.float64)
    if swapped:
        # x2 ~ H x1 becomes x1 ~ H^-1 x2 when the cameras swap roles.
        homography = np.linalg.inv(homography)
    rays1, rays2 = _homogeneous(points1), _homogeneous(points2)
    pose = pycolmap.pose_from_homography_matrix(
        homography, calibrations[i], calibrations[j], rays1, rays2
    )["cam2_from_cam1"]
    rotation = np.asarray(pose.rotation.matrix(), dtype=np.float64)
    return rotation, np.asarray(pose.translation, dtype=np.float64)


def _essential_of(geometry, calibrations: np.ndarray, i: int, j: int, swapped: bool):
    """E of the edge (i, j) with image i as camera 1, from the stored E or from F and K."""
    essential = geometry.E
    # COLMAP stores E for calibrated pairs; an uncalibrated pair has only F, unless a writer
    # (e.g. pycolmap.synthesize_dataset) stored both.
    if essential is not None and np.any(essential):
        essential = np.asarray(essential, dtype=np.float64)
        # x2^T E x1 = 0 becomes x1^T E^T x2 = 0 when the cameras swap roles.
        return essential.T if swapped else essential
    fundamental = geometry.F
    if fundamental is not None and np.any(fundamental):
        fundamental = np.asarray(fundamental, dtype=np.float64)
        if swapped:
            fundamental = fundamental.T
        return essential_from_fundamental(fundamental, calibrations[i], calibrations[j])
    return None
