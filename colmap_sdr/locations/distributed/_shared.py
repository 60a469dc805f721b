"""Constants and the eigensolver shared by the stages of the distributed SDR."""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse import linalg as spla

# A patch needs at least two nodes shared with a neighbour (Proposition 3.1) and enough nodes of
# its own for a meaningful SDR; a single edge is rigid but carries no scale information.
MIN_OVERLAP = 2
# Dense eigensolvers are exact and fast up to this many rows (spectral bisection, EVM).
DENSE_EIG_MAX = 400


def leading_eigenvectors(
    matrix: sp.spmatrix, k: int, start: Callable[[int], np.ndarray]
) -> np.ndarray:
    """Eigenvectors of the ``k`` largest eigenvalues of a symmetric matrix, ascending order.

    Dense up to :data:`DENSE_EIG_MAX` rows; beyond, Lanczos started from ``start(size)``, which
    is only called then (a random draw there leaves the generator alone for small inputs).
    """
    size = matrix.shape[0]
    if size <= DENSE_EIG_MAX:
        return np.linalg.eigh(matrix.toarray())[1][:, -k:]
    return spla.eigsh(matrix.tocsr(), k=k, which="LA", v0=start(size))[1]
