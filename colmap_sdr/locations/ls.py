"""The least-squares location estimator (2.2) of the seed's [3, 9], kept as a baseline.

(2.2) minimises t^T L t over centred unit-norm t: the eigenvector of L for its smallest
eigenvalue once the d translation directions (its trivial null space) are excluded.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.linalg import inverse_operator
from .problem import LocationProblem

# Above this dn the eigenvector is found by shift-invert Lanczos instead of a dense eigh.
DENSE_MAX_DIM = 600


def centroid_basis(num_nodes: int, dim: int) -> np.ndarray:
    """Orthonormal basis (dn, d) of the translations 1_n (x) e_a: the span of H = J_n (x) I_d."""
    u = np.zeros((num_nodes * dim, dim))
    for a in range(dim):
        u[a::dim, a] = 1.0 / np.sqrt(num_nodes)
    return u


def lift_translations(matrix: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """``matrix + s U U^T`` for the translation basis U and s above the spectral radius of the
    symmetric ``matrix`` (its largest absolute row sum, doubled): the translations move to the top
    of the spectrum, so the bottom eigenpairs are those of the centred subspace (2.2b)."""
    shift = 2.0 * np.abs(matrix).sum(axis=1).max() + 1.0
    return matrix + shift * (basis @ basis.T)


def centred_eigenpairs(lap: sp.spmatrix, num_nodes: int, dim: int,
                       count: int) -> tuple[np.ndarray, np.ndarray]:
    """About ``count`` lowest eigenpairs of the location Laplacian ``lap`` on the centred
    subspace (the ``dim`` translations excluded), ascending: values (k,) and vectors (dn, k).

    Eigenvalues nearest a slightly negative shift by shift-invert Lanczos: the translations
    (exact zeros) and the bottom of the rest; Rayleigh-Ritz on their centred part then drops
    the translations exactly, even beside eigenvalues as small as round-off.
    """
    u = centroid_basis(num_nodes, dim)
    k = min(dim + count, num_nodes * dim - 1)
    sigma = -1e-6 * lap.diagonal().mean()
    # ARPACK's own start vector is random (a new one per call): a fixed start keeps the
    # result the same to the last bit from run to run.
    start = np.cos(np.arange(num_nodes * dim) * 0.7 + 0.3)
    # Shift-invert by a factorisation of L - sigma I (positive definite: sigma < 0), dense
    # where SuperLU would fill in (see core.linalg.inverse_operator).
    shifted = inverse_operator(lap - sigma * sp.identity(lap.shape[0]))
    _, vecs = spla.eigsh(lap.tocsc(), k=k, sigma=sigma, which="LM", v0=start, OPinv=shifted)
    vecs = vecs - u @ (u.T @ vecs)
    # The translation eigenvectors vanish under the projection: keep the surviving span.
    q, sv, _ = np.linalg.svd(vecs, full_matrices=False)
    q = q[:, sv > 1e-8 * sv.max()]
    small = q.T @ (lap @ q)
    values, w = np.linalg.eigh((small + small.T) / 2)
    return values, q @ w


def solve_ls(problem: LocationProblem) -> tuple[np.ndarray, float]:
    """Solve (2.2): return the (n, d) centred unit-norm minimiser and its cost."""
    n, d = problem.num_nodes, problem.dim
    lap = problem.laplacian()
    u = centroid_basis(n, d)
    if n * d <= DENSE_MAX_DIM:
        _, vec = sla.eigh(lift_translations(lap.toarray(), u), subset_by_index=[0, 0])
        t = vec[:, 0]
    else:
        t = centred_eigenpairs(lap, n, d, 4)[1][:, 0]
    t = t - u @ (u.T @ t)
    t /= np.linalg.norm(t)
    t = t * np.sign(t[np.argmax(np.abs(t))])
    locations = t.reshape(n, d)
    return locations, problem.cost(locations)
