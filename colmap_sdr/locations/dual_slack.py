"""The dual slack check of the low-rank SDR solver (:mod:`.lowrank`): whether S = L - B*(z) is
PSD off the translations (dense below :data:`~.ls.DENSE_MAX_DIM` rows, else by the
factorisation of :mod:`.certificate`), and if not, the directions of negative curvature that the
factorised problem escapes along (LOBPCG, preconditioned by the Laplacian's inverse)."""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.linalg import inverse_operator
from .certificate import dual_slack, laplacian_scale, slack_is_psd
from .ls import DENSE_MAX_DIM, centroid_basis, lift_translations
from .problem import LocationProblem

logger = logging.getLogger(__name__)

# LOBPCG's stop for the escape directions (relative residual, iterations); see
# lobpcg_min_eigen.
_ESCAPE_TOLERANCE = 1e-3
_ESCAPE_MAX_ITERATIONS = 40


@dataclass(frozen=True)
class SlackCheck:
    """What one look at the dual slack S established."""

    psd: bool | None  # lambda_min(S) >= -tau proven (None: the factorisation was inconclusive)
    min_eig: float  # see LowRankSolution.min_dual_slack_eigenvalue
    lower_bound: float  # see LowRankSolution.dual_slack_lower_bound
    escapes: np.ndarray  # (dn, k) centred unit directions with Rayleigh quotient < -tau


def check_dual_slack(
    problem: LocationProblem, z: np.ndarray, y: np.ndarray, rng: np.random.Generator, count: int,
    tau: float, precond: Callable[[], spla.LinearOperator],
) -> SlackCheck:
    """Whether lambda_min(S) >= -tau for S = L - B*(z) off the translations, and if not, up to
    ``count`` escape directions; ``precond()`` gives LOBPCG's preconditioner."""
    n, d = problem.num_nodes, problem.dim
    slack = dual_slack(problem, z)
    u = centroid_basis(n, d)
    size = n * d
    if size <= DENSE_MAX_DIM:
        vals, vecs = np.linalg.eigh(lift_translations(slack.toarray(), u))
        vals, vecs = vals[:count], vecs[:, :count]
        return SlackCheck(psd=bool(vals[0] >= -tau), min_eig=float(vals[0]),
                           lower_bound=float(vals[0]), escapes=vecs[:, vals < -tau])
    # LOBPCG's start is drawn whether or not it runs, so that the generator (and with it every
    # later escape) does not depend on which checks the factorisation settled alone.
    x0 = lobpcg_start(y, u, rng, count)
    psd, direction = slack_is_psd(problem, z, tau)
    if psd:
        return SlackCheck(psd=True, min_eig=float("nan"), lower_bound=-tau, escapes=np.empty((size, 0)))
    vals, vecs = lobpcg_min_eigen(problem, slack, x0, u, count, precond())
    if direction is not None and not np.any(vals < -tau):
        # The factorisation found negative curvature that LOBPCG missed (stalled or stopped
        # early): restart it from that direction, whose Rayleigh quotient is below -tau.
        logger.debug("low-rank: LOBPCG missed the negative curvature the factorisation found")
        start = np.linalg.qr(np.concatenate([direction[:, None], vecs], axis=1))[0]
        vals, vecs = lobpcg_min_eigen(problem, slack, start, u, count, precond())
        if not np.any(vals < -tau):
            unit = direction / np.linalg.norm(direction)
            vals, vecs = np.array([float(unit @ (slack @ unit))]), unit[:, None]
    return SlackCheck(psd=psd, min_eig=float(vals.min()), lower_bound=float("nan"),
                       escapes=vecs[:, vals < -tau])


def lobpcg_start(y: np.ndarray, u: np.ndarray, rng: np.random.Generator, count: int) -> np.ndarray:
    """The range of Y (where S is ~0 at a KKT point) plus random directions, orthonormal and
    centred."""
    size = y.shape[0]
    u_y, sv, _ = np.linalg.svd(y, full_matrices=False)
    basis = u_y[:, sv > 1e-6 * sv.max()]
    k = min(basis.shape[1] + count + 2, size // 4)
    x0 = np.concatenate([basis, rng.standard_normal((size, k - basis.shape[1]))], axis=1)
    x0 -= u @ (u.T @ x0)
    return np.linalg.qr(x0)[0]


def laplacian_inverse(problem: LocationProblem, lap: sp.csr_matrix | None = None) -> spla.LinearOperator:
    """(L + eps I)^-1 as an operator: LOBPCG's preconditioner for S, which differs from L only on
    the edges whose multipliers are nonzero. Factorised once per solve: rebuilt at every
    certificate check it took 42 % of a 1000-camera solve."""
    lap = problem.laplacian() if lap is None else lap
    size = lap.shape[0]
    eps = 1e-6 * float(lap.diagonal().mean())
    return inverse_operator(lap + eps * sp.identity(size))


def lobpcg_min_eigen(
    problem: LocationProblem, slack: sp.csr_matrix, x0: np.ndarray, u: np.ndarray, count: int,
    precond: spla.LinearOperator | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` smallest Ritz pairs of S off the translations, ascending.

    The values returned are the Rayleigh quotients of the vectors returned, so each bounds
    lambda_min from above whether LOBPCG converged or not: a negative one proves negative
    curvature, a positive one proves nothing (hence the factorisation test before).
    ``precond`` is :func:`laplacian_inverse` of the problem (built here when not given).
    """
    precond = laplacian_inverse(problem) if precond is None else precond
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        # Loosely: any negative Rayleigh quotient is an escape, and the certificate itself is
        # the factorisation's. Measured at n = 1000 (random graph, sigma = 0.05): the one
        # escaping check took 3.8 s against 9.3 s at tol 1e-9 and 300 iterations, and the
        # solve after it needed as many evaluations.
        vals, vecs = spla.lobpcg(slack, x0, M=precond, Y=u, largest=False,
                                 tol=_ESCAPE_TOLERANCE, maxiter=_ESCAPE_MAX_ITERATIONS)
    order = np.argsort(vals)[:count]
    vecs = vecs[:, order]
    image = slack @ vecs
    quotients = np.einsum("ik,ik->k", vecs, image) / np.einsum("ik,ik->k", vecs, vecs)
    residuals = np.linalg.norm(image - vecs * quotients, axis=0) / np.linalg.norm(vecs, axis=0)
    if residuals.max() > 1e-6 * laplacian_scale(problem):
        logger.debug("low-rank: LOBPCG stopped unconverged (largest residual %.1e)", residuals.max())
    return quotients, vecs
