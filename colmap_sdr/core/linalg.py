"""Small linear-algebra pieces shared by the layers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

# Up to this many rows a dense Cholesky (LAPACK potrf, O(size^3 / 3)) factorises the location
# problems' symmetric matrices (definiteness tests, inverse operators); above it a sparse
# factorisation. Measured at dn = 3000 (n = 1000, average degree 40): potrf 0.25-0.4 s on one
# thread, SuperLU's symmetric-mode LU 2.6 s (the Erdos-Renyi graph leaves little sparsity).
# 4000 rows are 128 MB dense.
DENSE_FACTOR_MAX_DIM = 4000
# A sparse system is taken as singular when a pivot of its LU factors is this small beside the
# largest.
SINGULAR_PIVOT_RATIO = 1e-10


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


def solve_nonsingular(matrix: sp.csc_matrix, rhs: np.ndarray) -> np.ndarray | None:
    """x of A x = b by a sparse LU, or None where A is singular to round-off (a direction the
    system leaves free: its pivot vanishes beside the others)."""
    try:
        factor = spla.splu(matrix)
    except RuntimeError:  # exactly singular
        return None
    pivots = np.abs(factor.U.diagonal())
    if pivots.min() <= SINGULAR_PIVOT_RATIO * pivots.max():
        return None
    x = factor.solve(rhs)
    return x if np.all(np.isfinite(x)) else None


def inverse_operator(matrix: sp.spmatrix, *,
                     dense_max_dim: int = DENSE_FACTOR_MAX_DIM) -> spla.LinearOperator:
    """``matrix^-1`` of a symmetric positive definite sparse matrix, as an operator, factorised
    once: a dense Cholesky (LAPACK, one BLAS thread: a second gains little and loses 5-15x
    when the cores are busy) up to ``dense_max_dim`` rows, SuperLU above. On the location
    Laplacians of well-mixed graphs the sparse LU fills in: at dn = 3000 (n = 1000, average
    degree 50) SuperLU took 1.7 s to factorise, the dense Cholesky a fraction of that.
    """
    size = matrix.shape[0]
    if size > dense_max_dim:
        factor = spla.splu(matrix.tocsc())
        return spla.LinearOperator((size, size), matvec=factor.solve, matmat=factor.solve)
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        cholesky = sla.cho_factor(matrix.toarray(order="F"), lower=True, overwrite_a=True,
                                  check_finite=False)

    def solve(rhs: np.ndarray) -> np.ndarray:
        with threadpool_limits(limits=1, user_api="blas"):
            return sla.cho_solve(cholesky, rhs, check_finite=False)

    return spla.LinearOperator((size, size), matvec=solve, matmat=solve)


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
