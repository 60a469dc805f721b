"""The SDR (2.6) by Clarabel's interior point: the reference solver for small problems.

The PSD cone on the dn x dn matrix T is dense, so this is only sensible for a handful of nodes
(about a minute at 30 cameras); it serves as the independent oracle in tests.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from ..core.conic import CLARABEL_STATUS, conic_status, solve_linear_conic
from .problem import LocationProblem, SdrSolution

# CLARABEL_STATUS and solve_linear_conic live in core.conic; they stay importable from here.
__all__ = ["CLARABEL_STATUS", "solve_linear_conic", "solve_sdr_clarabel"]


def _svec_indices(size: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of each entry of Clarabel's PSD triangle: the upper triangle, column-major."""
    lower_rows, lower_cols = np.tril_indices(size)
    return lower_cols, lower_rows


def solve_sdr_clarabel(problem: LocationProblem, *, tolerance: float = 1e-8) -> SdrSolution:
    """Solve (2.6) with Clarabel; T* is returned through its PSD factor.

    The variable is svec(T) (off-diagonal entries scaled by sqrt(2), so that
    <svec(A), svec(T)> = Tr(AT)); the cones are, in order, the zero cone of Tr(HT) = 0 (2.6c), the
    nonnegative cone of the m repulsion constraints (2.6b), and the PSD triangle of T (2.6d).
    """
    n, d, m = problem.num_nodes, problem.dim, problem.num_edges
    size = n * d
    rows, cols = _svec_indices(size)
    nvar = rows.size
    scale = np.where(rows == cols, 1.0, np.sqrt(2.0))
    index = np.empty((size, size), dtype=np.int64)
    index[rows, cols] = np.arange(nvar)
    index[cols, rows] = np.arange(nvar)

    def svec(matrix: np.ndarray) -> np.ndarray:
        return matrix[rows, cols] * scale

    lap = problem.laplacian().toarray()
    q = svec(lap)
    # (2.6c): Tr(HT) = sum_a sum_{i,j} T_(ia),(ja), H = J_n (x) I_d.
    h = np.kron(np.ones((n, n)), np.eye(d))
    # (2.6b): Tr(C^ij T) = sum_a T_(ia)(ia) + T_(ja)(ja) - 2 T_(ia)(ja) >= 1.
    a_idx = np.arange(d)
    ii = problem.edges[:, 0:1] * d + a_idx
    jj = problem.edges[:, 1:2] * d + a_idx
    edge_rows = np.repeat(np.arange(m), 3 * d)
    edge_cols = np.concatenate([index[ii, ii], index[jj, jj], index[ii, jj]], axis=1).ravel()
    edge_vals = np.concatenate(
        [np.ones((m, d)), np.ones((m, d)), np.full((m, d), -2.0 / np.sqrt(2.0))], axis=1
    ).ravel()
    repulsion = sp.csc_matrix((edge_vals, (edge_rows, edge_cols)), shape=(m, nvar))
    a_mat = sp.vstack(
        [
            sp.csc_matrix(svec(h)[None, :]),
            -repulsion,
            -sp.identity(nvar, format="csc"),
        ],
        format="csc",
    )
    b = np.concatenate([[0.0], -np.ones(m), np.zeros(nvar)])
    cones = [
        clarabel.ZeroConeT(1),
        clarabel.NonnegativeConeT(m),
        clarabel.PSDTriangleConeT(size),
    ]
    sol = solve_linear_conic(q, a_mat, b, cones, tolerance)
    status = conic_status(sol)
    x = np.asarray(sol.x)
    t = np.empty((size, size))
    t[rows, cols] = x / scale
    t[cols, rows] = x / scale
    vals, vecs = np.linalg.eigh(t)
    keep = vals > 1e-12 * max(vals.max(), 1e-300)
    factor = vecs[:, keep] * np.sqrt(vals[keep])[None, :]
    z = np.asarray(sol.z)[1 : 1 + m]
    b_t = repulsion @ x
    pinf = float(np.linalg.norm(np.minimum(b_t - 1.0, 0.0)) / (1.0 + np.sqrt(m)))
    return SdrSolution(
        factor=factor,
        status=status,
        iterations=int(sol.iterations),
        objective=float(q @ x),
        dual_objective=float(np.sum(z)),
        primal_infeasibility=pinf,
        dual_infeasibility=0.0,
    )
