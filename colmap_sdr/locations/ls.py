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


# Second centred eigenvalue of L, over its mean diagonal, up to which the lines leave a motion
# free: round-off on exactly degenerate directions (cameras on one line) is ~1e-16; a rigid
# configuration has it at the scale of its weakest angle squared (1e-10: 1e-5 rad).
FREE_MOTION_MAX_EIGENVALUE = 1e-10


def _bottom_of_spectrum(problem: LocationProblem) -> tuple[np.ndarray, float]:
    """The lowest centred eigenvector of L (dn,) and the second lowest centred eigenvalue over
    L's mean diagonal, computed once per problem (the SDR's start reads the first, the
    determinacy test the second)."""
    if "ls" not in problem.cache:
        n, d = problem.num_nodes, problem.dim
        lap = problem.laplacian()
        if n * d <= DENSE_MAX_DIM:
            lifted = lift_translations(lap.toarray(), centroid_basis(n, d))
            # The vector by itself (a second vector in the same call changes its last bits,
            # and the low-rank solver's path from it), the second value without its vector.
            vecs = sla.eigh(lifted, subset_by_index=[0, 0])[1]
            values = sla.eigh(lifted, subset_by_index=[0, 1], eigvals_only=True)
        else:
            values, vecs = centred_eigenpairs(lap, n, d, 4)
        second = max(float(values[1]), 0.0) / float(lap.diagonal().mean())
        problem.cache["ls"] = (vecs[:, 0], second)
    return problem.cache["ls"]


def free_motion_eigenvalue(problem: LocationProblem) -> float:
    """The second smallest eigenvalue of the location Laplacian L on the centred subspace, over
    L's mean diagonal.

    The lines fix the locations (up to translation and scale) exactly when L has one
    eigenvalue near zero there: the solution (zero for exact lines, the noise's size
    otherwise). A second one near zero is a motion other than translation and scale that
    keeps every line, at these directions: cameras on one line in R^3, say, on a graph that
    is generically parallel rigid. Below :data:`FREE_MOTION_MAX_EIGENVALUE` the lines leave
    such a motion free.
    """
    return _bottom_of_spectrum(problem)[1]


def solve_ls(problem: LocationProblem) -> tuple[np.ndarray, float]:
    """Solve (2.2): return the (n, d) centred unit-norm minimiser and its cost."""
    n, d = problem.num_nodes, problem.dim
    u = centroid_basis(n, d)
    t = _bottom_of_spectrum(problem)[0]
    t = t - u @ (u.T @ t)
    t /= np.linalg.norm(t)
    t = t * np.sign(t[np.argmax(np.abs(t))])
    locations = t.reshape(n, d)
    return locations, problem.cost(locations)
