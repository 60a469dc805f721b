"""Exact optimality tests of the SDR (2.6): the dual slack's sign by a factorisation, and a
proven bound on the optimality gap.

Primal and dual
---------------
(2.6) is ``p* = min Tr(L T)`` subject to ``Tr(C^ij T) >= 1`` on every edge, ``Tr(H T) = 0`` and
``T >= 0``. Its dual is ``max sum_ij z_ij`` over ``z >= 0`` and a free ``w`` with
``L - sum_ij z_ij C^ij + w H >= 0``. Write ``S(z) = L - sum_ij z_ij C^ij`` (the dual slack) and
``U`` for the d translations ``1_n (x) e_a``, the range of H. L and every C^ij only see
differences, so ``S U = 0``: ``x^T S x`` depends on the centred part of x alone, a w making
``S + w H`` PSD exists exactly when S is PSD on the centred subspace U^perp, and that is the
same as S being PSD on the whole space. Weak duality: any such z gives ``sum z <= p*``, any
feasible T gives ``p* <= Tr(L T)``.

The certificate test
--------------------
The low-rank solver certifies a KKT point when ``lambda_min(S|U^perp) >= -tau``. Because the
translations are exact null vectors of S, this holds exactly when ``S + tau I`` is positive
definite on the whole space (the translations move to eigenvalue tau), which a Cholesky or an
LDL^T factorisation decides: by Sylvester's law of inertia the congruent ``P^T A P = L D L^T``
(any symmetric ordering P, no pivoting) has as many negative pivots in D as A has negative
eigenvalues, and all pivots are positive exactly when A is positive definite. An iterative
eigensolver cannot decide it: a Ritz value is a Rayleigh quotient, never below lambda_min
(Courant-Fischer), so an early stop over-estimates lambda_min, and even converged Ritz pairs
(small residuals ``||S x - theta x||``) place theta near *an* eigenvalue, not the smallest. A
negative Ritz value, on the other hand, proves that S is not PSD, which is why the solver may
still take its escape directions from LOBPCG.

The gap bound
-------------
``S(z) >= -tau`` is not a dual feasible point. It does give ``p* >= sum z - tau Tr(T*)``
(``Tr(L T*) = Tr(S T*) + sum z_ij Tr(C^ij T*)``), but that needs the trace of the unknown
optimum T*, not of the returned T. Shrinking the multipliers avoids it: since
``S(alpha z) = alpha S(z) + (1 - alpha) L`` and L is positive definite on U^perp for a parallel
rigid graph with noisy lines (``mu = lambda_min(L|U^perp) > 0``: the cost of the LS solution
(2.2)), ``S(alpha z) >= 0`` as soon as ``(1 - alpha) mu >= alpha max(-lambda_min(S), 0)``.
That is tested exactly, without a shift, on S(alpha z) with node 0's d rows and columns
removed: ``x -> x - 1 (x) x_0`` maps U^perp one-to-one onto ``{x : x_0 = 0}`` and keeps the
quadratic form of S (S annihilates translations), so S is PSD (PD) on U^perp exactly when the
reduced matrix is PSD (PD), and the reduced matrix has no translation null space left. With
T' = T / min_ij Tr(C^ij T) (feasible: centred, PSD, every repulsion constraint (2.6b) met),

    alpha sum_ij z_ij  <=  p*  <=  Tr(L T'),   so   0 <= Tr(L T') - p* <= Tr(L T') - alpha sum z,

which is the bound reported (absolute, in the units of the objective). alpha = 1 / (1 + delta)
is tried for delta = 1e-8, 1e-7, ..., 1e-2 (the bound loses delta * sum z); when none passes,
alpha = 0 (S(0) = L is PSD) and the bound is Tr(L T') itself. It needs no estimate of mu or of
Tr(T*), only the multipliers the solver has anyway.

Rounding
--------
A floating-point factorisation that ends with positive pivots is exact for ``A + E`` with
``||E||`` of the order of ``size * u * ||A||`` (u the unit round-off). Every tested matrix is
shifted down by :func:`rounding_margin` (3e-12 times the bound 2 (d - 1) max-degree on
||L|| at dn = 3000), far below the certificate tolerance (1e-7 times it), so a positive verdict
is not an artefact of rounding.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.graph import weighted_laplacian
from ..core.linalg import DENSE_FACTOR_MAX_DIM
from .problem import LocationProblem

logger = logging.getLogger(__name__)

# Multiplier shrinkages delta tried for the dual bound, smallest loss first (a pass needs about
# delta >= -lambda_min(S) / mu; 1e-8 to 1e-5 on the scaling benchmark, n = 50 .. 1000).
GAP_BOUND_SHRINKAGES = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)


def dual_slack(problem: LocationProblem, z: np.ndarray) -> sp.csr_matrix:
    """S(z) = L - sum_ij z_ij C^ij, with C^ij = (e_i - e_j)(e_i - e_j)^T (x) I_d (2.5)."""
    zlap = weighted_laplacian(problem.num_nodes, problem.edges, z)
    return (problem.laplacian() - sp.kron(zlap, sp.identity(problem.dim))).tocsr()


def laplacian_scale(problem: LocationProblem) -> float:
    """2 (d - 1) times the largest degree, an upper bound of ||L||_2 (block Gershgorin)."""
    n, d = problem.num_nodes, problem.dim
    return float(2.0 * (d - 1) * np.bincount(problem.edges.ravel(), minlength=n).max())


def rounding_margin(size: int, scale: float) -> float:
    """A shift above the rounding error of a ``size``-row factorisation of a matrix of norm
    ``scale``: a positive verdict on ``A - margin I`` holds for A in exact arithmetic."""
    return 4.0 * (size + 1) * float(np.finfo(np.float64).eps) * scale


def positive_definite(
    matrix: sp.spmatrix | np.ndarray, *, dense_max_dim: int = DENSE_FACTOR_MAX_DIM
) -> tuple[bool | None, np.ndarray | None]:
    """Whether a symmetric matrix is positive definite, decided by a factorisation.

    Parameters
    ----------
    matrix : sparse matrix or ndarray, shape (N, N)
        Symmetric; only its lower triangle is read on the dense path.
    dense_max_dim : int
        Up to this N a dense Cholesky (LAPACK potrf); above, a sparse LDL^T by SuperLU with
        diagonal pivots only and a symmetric fill-reducing ordering.

    Returns
    -------
    verdict : bool or None
        True: positive definite. False: not (a pivot <= 0). None: inconclusive (the sparse
        factorisation had to leave the diagonal, so its pivots no longer give the inertia).
    direction : ndarray or None
        When the verdict is False, a vector x with ``x^T A x <= 0`` (a direction of
        non-positive curvature, from the failing pivot), if one could be formed.

    Examples
    --------
    >>> import numpy as np
    >>> positive_definite(np.diag([2.0, 1.0]))[0], positive_definite(np.diag([2.0, -1.0]))[0]
    (True, False)
    """
    size = matrix.shape[0]
    if size <= dense_max_dim:
        from threadpoolctl import threadpool_limits

        # Fortran order, so that potrf factors in place instead of copying (72 MB at dn = 3000).
        dense = matrix.toarray(order="F") if sp.issparse(matrix) else np.array(matrix, dtype=np.float64, order="F")
        # One BLAS thread: potrf gains little from a second one and loses 5-15x when the cores
        # are busy (measured at dn = 3000 on 2 cores: 0.25 s on one thread; 1.6-6.5 s on two).
        with threadpool_limits(limits=1, user_api="blas"):
            factor, info = sla.lapack.dpotrf(dense, lower=1, clean=0, overwrite_a=1)
        if info < 0:
            raise ValueError(f"potrf rejected argument {-info}")
        if info == 0:
            return True, None
        # The leading k x k block is positive definite (its factor is in place) and the Schur
        # complement of the next pivot is <= 0: x = [-A11^-1 a_k; 1; 0] has x^T A x equal to it.
        k = info - 1
        column = matrix[:k, [k]].toarray().ravel() if sp.issparse(matrix) else np.asarray(matrix)[:k, k]
        lower = factor[:k, :k]
        w = sla.solve_triangular(lower, column, lower=True, check_finite=False)
        w = sla.solve_triangular(lower, w, lower=True, trans="T", check_finite=False)
        x = np.zeros(size)
        x[:k], x[k] = -w, 1.0
        return False, x
    csc = sp.csc_matrix(matrix)
    try:
        lu = spla.splu(csc, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})
    except RuntimeError:  # an exactly zero pivot: singular, hence not positive definite
        return False, None
    if not np.array_equal(lu.perm_r, lu.perm_c):
        logger.warning("sparse LDL^T left the diagonal; definiteness not decided")
        return None, None
    # perm_r == perm_c: A = P^T L U P with U = D L^T, congruent to D (Sylvester).
    pivots = lu.U.diagonal()
    bad = np.flatnonzero(pivots <= 0.0)
    if bad.size == 0:
        return True, None
    # x' = L^-T e_j = U^-1 (D_jj e_j) has x'^T (P A P^T) x' = D_jj <= 0; x = P^T x'.
    rhs = np.zeros(size)
    rhs[bad[0]] = pivots[bad[0]]
    permuted = spla.spsolve_triangular(lu.U.tocsr(), rhs, lower=False)
    return False, permuted[lu.perm_r]


def slack_is_psd(
    problem: LocationProblem, z: np.ndarray, tolerance: float, *,
    dense_max_dim: int = DENSE_FACTOR_MAX_DIM,
) -> tuple[bool | None, np.ndarray | None]:
    """Whether lambda_min(S(z)) >= -tolerance on the centred subspace: ``S + tolerance I`` PD.

    Returns the verdict of :func:`positive_definite` (None: inconclusive) and, when False, a
    centred direction x with ``x^T S x <= -(tolerance - margin) ||x||^2`` (margin the
    :func:`rounding_margin`) if the factorisation gave one.
    """
    slack = dual_slack(problem, z)
    size = slack.shape[0]
    shift = tolerance - rounding_margin(size, laplacian_scale(problem))
    verdict, x = positive_definite(slack + shift * sp.identity(size, format="csr"), dense_max_dim=dense_max_dim)
    if x is not None:
        # S annihilates translations: the centred part has the same curvature on a shorter vector.
        blocks = x.reshape(problem.num_nodes, problem.dim)
        x = (blocks - blocks.mean(axis=0)).ravel()
    return verdict, x


@dataclass(frozen=True)
class GapBound:
    """A proven bracket ``dual <= p* <= primal`` of the optimum of (2.6)."""

    primal: float  # Tr(L T') of the feasible rescaling T' = T / min_ij Tr(C^ij T)
    dual: float  # alpha sum z for a dual feasible alpha z (0 when none was found)
    alpha: float  # the multiplier shrinkage that was proven dual feasible

    @property
    def gap(self) -> float:
        """Tr(L T') - p* is at most this (absolute, units of the objective)."""
        return max(self.primal - self.dual, 0.0)


def gap_bound(
    problem: LocationProblem, cost: float, min_constraint: float, z: np.ndarray, *,
    dense_max_dim: int = DENSE_FACTOR_MAX_DIM,
) -> GapBound:
    """The proven optimality bracket of a primal iterate and its multipliers (module docstring).

    Parameters
    ----------
    problem : LocationProblem
    cost : float
        Tr(L T) of the iterate.
    min_constraint : float
        min_ij Tr(C^ij T) of the iterate (> 0).
    z : ndarray, shape (m,)
        Non-negative multipliers of (2.6b).
    """
    if not min_constraint > 0:
        raise ValueError(f"min_constraint={min_constraint} but expected > 0 (T' = T / it is feasible)")
    primal = cost / min_constraint
    total = float(np.sum(z))
    if total > 0:
        n, d = problem.num_nodes, problem.dim
        keep = np.arange(d, n * d)  # node 0's rows removed: no translation null space
        margin = rounding_margin(keep.size, laplacian_scale(problem))
        for delta in GAP_BOUND_SHRINKAGES:
            alpha = 1.0 / (1.0 + delta)
            reduced = dual_slack(problem, alpha * z)[keep][:, keep]
            reduced = reduced - margin * sp.identity(keep.size, format="csr")
            if positive_definite(reduced, dense_max_dim=dense_max_dim)[0]:
                return GapBound(primal=primal, dual=alpha * total, alpha=alpha)
    return GapBound(primal=primal, dual=0.0, alpha=0.0)
