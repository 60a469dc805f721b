"""Rotations as 3x3 matrices: the nearest rotation to a matrix, and angles between rotations."""

from __future__ import annotations

import numpy as np


def project_to_so3(matrices: np.ndarray) -> np.ndarray:
    """Nearest rotation (in Frobenius norm) to each 3x3 matrix of a (..., 3, 3) stack."""
    u, _, vt = np.linalg.svd(matrices)
    det = np.linalg.det(u @ vt)
    # Flip the last singular vector where needed so that the product is a proper rotation.
    u[..., :, 2] *= det[..., None]
    return u @ vt


def rotation_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle in degrees of ``a_k b_k^T`` for two (k, 3, 3) stacks of rotations."""
    # From the chordal distance ||a - b||_F = 2 sqrt(2) sin(theta / 2): unlike the arccos of the
    # trace it stays accurate for tiny angles.
    chordal = np.linalg.norm((a - b).reshape(-1, 9), axis=1)
    return angle_deg_from_chordal(chordal)


def aligned_rotation_errors_deg(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-camera angle between two (k, 3, 3) stacks of ``cam_from_world`` rotations after the gauge.

    Both stacks may live in different world frames: the global rotation ``G`` minimising
    ``sum_k ||estimated_k G - truth_k||_F^2`` (the SO(3) projection of ``sum_k estimated_k^T
    truth_k``) is applied first.
    """
    if estimated.shape != truth.shape or estimated.shape[1:] != (3, 3):
        raise ValueError(f"{estimated.shape=} and {truth.shape=} but expected equal (k, 3, 3)")
    gauge = project_to_so3(np.einsum("kji,kjl->il", estimated, truth)[None])[0]
    return rotation_angles_deg(estimated @ gauge, truth)


def angle_deg_from_chordal(chordal: np.ndarray) -> np.ndarray:
    """Angle theta of rotations at Frobenius distance ``2 sqrt(2) sin(theta / 2)``, in degrees."""
    return np.degrees(2.0 * np.arcsin(np.clip(chordal / (2.0 * np.sqrt(2.0)), 0.0, 1.0)))


def chordal_from_angle_deg(angle_deg: float) -> float:
    """Frobenius distance ``||A - B||_F = 2 sqrt(2) sin(theta / 2)`` of rotations theta apart."""
    return 2.0 * np.sqrt(2.0) * np.sin(np.radians(angle_deg) / 2.0)
