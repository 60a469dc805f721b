"""Small dense linear-algebra tests shared by the layers."""

from __future__ import annotations

import numpy as np


def is_symmetric_positive_definite(matrix: np.ndarray) -> bool:
    """Whether ``matrix`` is symmetric (to round-off) and positive definite (Cholesky)."""
    matrix = np.asarray(matrix, dtype=np.float64)
    scale = max(float(np.abs(matrix).max()), 1e-300)
    if not np.allclose(matrix, matrix.T, rtol=1e-9, atol=1e-12 * scale):
        return False
    try:
        np.linalg.cholesky(matrix)
    except np.linalg.LinAlgError:
        return False
    return True
