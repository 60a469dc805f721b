"""How located centres sit on their lines: the sign the SDR leaves free, the lines' residual
angles, and how aligned the lines are (pure numpy; read by the mapper's location stage)."""

from __future__ import annotations

import numpy as np

__all__ = ["line_alignment", "line_residuals_deg", "orient_by_lines"]


def orient_by_lines(locations: np.ndarray, edges: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Fix the global sign the SDR leaves free: most lines should point along t_i - t_j.

    The directions come from the lines stage, signed by cheirality along c_i - c_j; the
    location solvers read only the projectors d d^T (2.6), so their solution's sign is
    arbitrary. Returns ``locations`` or ``-locations``.
    """
    baselines = locations[edges[:, 0]] - locations[edges[:, 1]]
    votes = np.sign(np.einsum("ij,ij->i", baselines, directions))
    return locations if votes.sum() >= 0 else -locations


def line_residuals_deg(centres: np.ndarray, edges: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Angle (degrees, 0 to 180) between each line ``directions[k]`` and the baseline
    ``centres[i] - centres[j]`` of its edge ``(i, j)``; NaN for coincident centres."""
    baselines = centres[edges[:, 0]] - centres[edges[:, 1]]
    # atan2 of the cross and dot products: accurate near 0, unlike the arccos of the cosine.
    sine = np.linalg.norm(np.cross(baselines, directions), axis=1)
    cosine = np.einsum("ij,ij->i", baselines, directions)
    angles = np.degrees(np.arctan2(sine, cosine))
    angles[np.linalg.norm(baselines, axis=1) == 0] = np.nan
    return angles


def line_alignment(directions: np.ndarray) -> float:
    """Largest eigenvalue of sum d d^T over its trace, for unit directions (m, 3); NaN for none."""
    if directions.shape[0] == 0:
        return float("nan")
    scatter = np.linalg.eigvalsh(directions.T @ directions)
    return float(scatter[-1] / scatter.sum())
