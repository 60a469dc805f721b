"""The numerical side of parallel rigidity (seed Appendix A): the parallel rigidity matrix R of
(A.2) and the smallest eigenvalue of the degree-normalized W = R^T R + U U^T at a random point
set, which is zero exactly when the graph is flexible (for almost every point set)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse import linalg as spla

from ...core.graph import degrees, signed_incidence, validate_edges

# Lanczos convergence tolerance (ARPACK's, relative to the eigenvalue): the verdict needs a
# few digits of an eigenvalue of 1e-4 or more. Basis size and restart budget: well-braced
# graphs converge within 10 restarts at n = 5000; a run that needs more than the budget is
# facing a cluster of tiny eigenvalues, where no threshold can be trusted anyway.
_EIGENVALUE_TOL = 1e-6
_LANCZOS_BASIS_SIZE = 40
# Lanczos is asked for the few smallest eigenvalues, not one: with one, ARPACK can stop on a
# tiny positive eigenvalue (a nearly flexible low-degree node) before the zero of a genuine
# flex has emerged from the Krylov space; converging four leaves it the iterations to appear.
_LANCZOS_EIGENVALUES = 4
_LANCZOS_MAX_RESTARTS = 30
# Up to this matrix size (d n) a dense symmetric eigensolver is fast, and it cannot miss an
# eigenvalue the way a Krylov method can.
_DENSE_EIGENSOLVER_MAX_SIZE = 600


def parallel_rigidity_matrix(points: np.ndarray, edges: np.ndarray) -> sp.csr_matrix:
    """The parallel rigidity matrix R of the seed's (A.2) for a point set.

    Row block e (d rows) of ``R @ q.ravel()`` is ``(I_d - Gamma_ij) (q_i - q_j)`` with
    ``Gamma_ij`` the projector onto the line through ``p_i`` and ``p_j`` (A.1), so ``R q = 0``
    exactly when ``q`` is a parallel point formation of ``p``.

    Parameters
    ----------
    points : ndarray, shape (n, d)
        Locations ``p_i``; the endpoints of every edge must differ.
    edges : array_like, shape (m, 2)
        Node index pairs below ``n``.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (d m, d n)
        Acts on the row-major flattening ``q.ravel()`` of an (n, d) array.

    Raises
    ------
    ValueError
        Malformed points or edges, or an edge whose two points coincide.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] < 2:
        raise ValueError(f"points.shape={points.shape} but expected (n, d) with d >= 2")
    if not np.all(np.isfinite(points)):
        raise ValueError("points holds non-finite values")
    num_nodes, dim = points.shape
    edges, _ = validate_edges(edges, num_nodes)
    proj = _orthogonal_projectors(points, edges)
    m = edges.shape[0]
    # Block (e, i) is +P_e and block (e, j) is -P_e, each a dense d x d block.
    row = np.arange(m)[:, None, None] * dim + np.arange(dim)[None, :, None]
    col_i = edges[:, 0][:, None, None] * dim + np.arange(dim)[None, None, :]
    col_j = edges[:, 1][:, None, None] * dim + np.arange(dim)[None, None, :]
    rows = np.broadcast_to(row, proj.shape)
    data = np.concatenate([proj.ravel(), -proj.ravel()])
    r = np.concatenate([rows.ravel(), rows.ravel()])
    c = np.concatenate(
        [np.broadcast_to(col_i, proj.shape).ravel(), np.broadcast_to(col_j, proj.shape).ravel()]
    )
    return sp.csr_matrix((data, (r, c)), shape=(m * dim, num_nodes * dim))


def _unit_directions(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    diff = points[edges[:, 0]] - points[edges[:, 1]]
    norms = np.linalg.norm(diff, axis=1)
    if np.any(norms == 0):
        bad = int(np.flatnonzero(norms == 0)[0])
        raise ValueError(
            f"edge {bad} joins two coincident points ({edges[bad, 0]}, {edges[bad, 1]})"
        )
    return diff / norms[:, None]


def _orthogonal_projectors(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """``I - Gamma_ij`` of (A.1) for every edge, shape (m, d, d)."""
    unit = _unit_directions(points, edges)
    dim = points.shape[1]
    return np.eye(dim)[None] - unit[:, :, None] * unit[:, None, :]


def _rigidity_operator(points: np.ndarray, edges: np.ndarray) -> spla.LinearOperator:
    """W of Appendix A step 3, degree-normalized: D^-1/2 R^T R D^-1/2 + (trivial projector).

    The congruence by D^-1/2 (D: node degrees) keeps the rank of R^T R and puts its spectrum
    in [0, 2] whatever the degree spread of the graph, so one absolute threshold serves every
    graph. The trivial motions (translations u_1..u_d and the scaling p of step 2) become
    D^1/2 u_a and D^1/2 p; their orthonormal basis Q makes Q Q^T a projector, which lifts
    the (d+1)-dimensional trivial null space to eigenvalue 1.
    """
    num_nodes, dim = points.shape
    m = edges.shape[0]
    unit = _unit_directions(points, edges)
    inc = signed_incidence(num_nodes, edges)
    inc_t = inc.T.tocsr()
    inv_sqrt_deg = 1.0 / np.sqrt(degrees(num_nodes, edges).astype(float))
    trivial = np.zeros((num_nodes, dim, dim + 1))
    trivial[:, np.arange(dim), np.arange(dim)] = 1.0
    trivial[:, :, dim] = points
    trivial /= inv_sqrt_deg[:, None, None]
    basis, _ = np.linalg.qr(trivial.reshape(num_nodes * dim, dim + 1))

    def matmat(y: np.ndarray) -> np.ndarray:
        cols = y.shape[1]
        q = y.reshape(num_nodes, dim, cols) * inv_sqrt_deg[:, None, None]
        diff = (inc @ q.reshape(num_nodes, dim * cols)).reshape(m, dim, cols)
        # (A.1): the component of q_i - q_j orthogonal to the line of edge (i, j).
        diff -= unit[:, :, None] * np.einsum("ed,edk->ek", unit, diff)[:, None, :]
        out = (inc_t @ diff.reshape(m, dim * cols)).reshape(num_nodes, dim, cols)
        out *= inv_sqrt_deg[:, None, None]
        return out.reshape(num_nodes * dim, cols) + basis @ (basis.T @ y)

    size = num_nodes * dim
    return spla.LinearOperator(
        (size, size), matvec=lambda y: matmat(y.reshape(-1, 1))[:, 0], matmat=matmat, dtype=float
    )


def rigidity_eigenvalue(
    num_nodes: int, edges: np.ndarray, dim: int, random_seed: int
) -> float | None:
    """Smallest eigenvalue of the degree-normalized W of Appendix A, step 3, or None when the
    Lanczos iteration did not converge within its budget.

    Zero up to round-off exactly when the graph is flexible (for almost every random point
    set), in (0, 1] when it is parallel rigid. Every node needs an edge.
    """
    rng = np.random.default_rng(random_seed)
    # Step 1: Gaussian points are generic with probability 1; centring makes p orthogonal
    # to the translations u_a.
    points = rng.standard_normal((num_nodes, dim))
    points -= points.mean(axis=0)
    op = _rigidity_operator(points, edges)
    size = num_nodes * dim
    if size <= _DENSE_EIGENSOLVER_MAX_SIZE:
        # In column blocks: one product with all of I would hold an (m, d, d n) array.
        eye = np.eye(size)
        dense = np.hstack([op.matmat(eye[:, i : i + 64]) for i in range(0, size, 64)])
        return max(float(np.linalg.eigvalsh((dense + dense.T) / 2)[0]), 0.0)
    try:
        values = spla.eigsh(
            op, k=_LANCZOS_EIGENVALUES, which="SA", tol=_EIGENVALUE_TOL,
            v0=rng.standard_normal(size), ncv=min(size, _LANCZOS_BASIS_SIZE),
            maxiter=_LANCZOS_MAX_RESTARTS, return_eigenvectors=False,
        )
        value = values.min()
    except spla.ArpackNoConvergence:
        return None
    return max(float(value), 0.0)
