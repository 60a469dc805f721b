"""The SDR (2.6) by a certified low-rank (Burer-Monteiro) factorisation.

T = Y Y^T with Y of a few columns turns (2.6) into

    min_Y  sum_ij ||Q_ij (Y_i - Y_j)||_F^2   s.t.  ||Y_i - Y_j||_F^2 >= 1,

where Y_i is the d x r block of node i (both terms only see differences, so (2.6c) is met by
centring Y). We solve it by the augmented Lagrangian method for inequality constraints
(Rockafellar's form; L-BFGS inner solves), whose multipliers z >= 0 are the dual variables of
(2.6b). The factorisation is nonconvex, so optimality is *certified* afterwards rather than
assumed: Y Y^T solves (2.6) exactly when

* Y is feasible and z_ij (||Y_i - Y_j||^2 - 1) = 0 (complementary slackness of (2.6b)), and
* the dual slack S = L - sum_ij z_ij C^ij is PSD on the complement of the translations
  (the free multiplier of (2.6c) takes care of the translations themselves),

because then (T, z, S) is a primal-dual feasible pair with zero gap. When the smallest
eigenvalue of S is negative, its eigenvector is a descent direction that a wider Y can take: we
append it as a new column and continue (the standard Burer-Monteiro escape).

Up to dn = 600 the test is a dense eigendecomposition of S. Above, an iterative eigensolver
cannot certify (a stopped LOBPCG over-estimates lambda_min, so it could only ever err towards a
false certificate); there PSD-ness within the tolerance is decided exactly, by a Cholesky or
LDL^T factorisation of S + tol I (:mod:`.certificate`), and LOBPCG only supplies the escape
directions once the factorisation has said S is not PSD (a negative Ritz value is a Rayleigh
quotient, hence a proof of negative curvature, converged or not). Every solution also carries a
proven bound on its optimality gap, from a dual feasible shrinkage of z
(:func:`.certificate.gap_bound`, derived in that module's docstring).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..core.graph import signed_incidence
from ..core.options import coerce_options
from ..core.status import Status
from .certificate import gap_bound, laplacian_scale
from .dual_slack import SlackCheck, check_dual_slack, laplacian_inverse
from .ls import centroid_basis, solve_ls
from .preconditioning import (
    PRECONDITION_MAX_DIM,
    Preconditioner,
    inner_solve,
    laplacian_condition,
)
from .problem import LocationProblem, LowRankOptions, SdrSolution

logger = logging.getLogger(__name__)

# The largest gradient drop asked of an inner solve (the first one, and the first after an
# escape, when no merit says how far off the multipliers are).
_MAX_GRADIENT_DROP = 1e-2


@dataclass(frozen=True)
class LowRankSolution(SdrSolution):
    """An SDR solution with its optimality certificate."""

    # lambda_min(S) >= -certificate_tolerance * ||L|| was proven (dense eigendecomposition or an
    # exact factorisation) at a feasible point whose relative gap met gap_tolerance.
    certified: bool = False
    # lambda_min(S) on the centred subspace at the last check: exact up to dn = 600; above, the
    # smallest Ritz value when LOBPCG ran (an upper bound), NaN when the factorisation alone
    # decided.
    min_dual_slack_eigenvalue: float = float("nan")
    # A proven lower bound of lambda_min(S) at the last check (NaN when none was proven).
    dual_slack_lower_bound: float = float("nan")
    # Proven: Tr(L T') - p* <= this for the feasible rescaling T' = T / min_ij Tr(C^ij T) of the
    # returned T (absolute; see certificate.gap_bound).
    optimality_gap_bound: float = float("nan")
    rank: int = 0  # columns of Y at the end
    multipliers: np.ndarray | None = None  # (m,) z >= 0 of (2.6b), the dual point certified


class _Objective:
    """Augmented Lagrangian of the factorised problem, value and gradient in one pass."""

    def __init__(self, problem: LocationProblem) -> None:
        self.n, self.d = problem.num_nodes, problem.dim
        # (A Y)_l = Y_i - Y_j for edge l = (i, j).
        self.incidence = signed_incidence(problem.num_nodes, problem.edges)
        self.incidence_t = self.incidence.T.tocsr()
        self.gamma = problem.directions
        self.edges = problem.edges

    def differences(self, y: np.ndarray) -> np.ndarray:
        """(m, d, r) blocks Y_i - Y_j."""
        return (self.incidence @ y.reshape(self.n, -1)).reshape(self.incidence.shape[0], self.d, -1)

    def parts(self, diff: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-edge ||Q D||^2 terms, ||D||^2 (= Tr(C T)) and gamma^T D."""
        along = np.einsum("md,mdr->mr", self.gamma, diff)
        norms = np.einsum("mdr,mdr->m", diff, diff)
        return norms - np.einsum("mr,mr->m", along, along), norms, along

    def __call__(
        self, yflat: np.ndarray, z: np.ndarray, rho: float, r: int
    ) -> tuple[float, np.ndarray]:
        # The inner solves' hot loop (thousands of calls): the gradient blocks are built with
        # two full-size temporaries, not five.
        diff = self.differences(yflat)
        along = np.einsum("md,mdr->mr", self.gamma, diff)
        norms = np.einsum("mdr,mdr->m", diff, diff)
        # Rockafellar's augmented term for g_l = ||D_l||^2 - 1 >= 0.
        active = np.maximum(z - rho * (norms - 1.0), 0.0)
        # Per edge first: ||D||^2 and (gamma^T D)^2 nearly cancel on well-fitted lines.
        cost = norms - np.einsum("mr,mr->m", along, along)
        value = float(np.sum(cost) + np.sum(active**2 - z**2) / (2.0 * rho))
        # d/dD_l: 2 (D_l - gamma gamma^T D_l) - 2 a_l D_l.
        grad_d = diff * (2.0 * (1.0 - active))[:, None, None]
        grad_d -= np.einsum("md,mr->mdr", 2.0 * self.gamma, along)
        grad = self.incidence_t @ grad_d.reshape(grad_d.shape[0], -1)
        return value, grad.ravel()


class _StallWatch:
    """Progress of the merit max(violation, relative gap) over the multiplier updates.

    ``stalled``: it has not fallen tenfold in ``window // 2`` updates (time to look at the dual
    slack for an escape); ``halted``: it has not even halved in ``window`` updates (the iterate
    is as good as it will get). Healthy runs fall tenfold every one to three updates (measured
    on random graphs, n = 200).
    """

    def __init__(self, window: int) -> None:
        self.window = window
        self.reset()

    def reset(self) -> None:
        """Forget the history (after an escape, which restarts the penalty)."""
        self.tenfold = self.halved = np.inf
        self.since_tenfold = self.since_halved = 0

    def update(self, merit: float) -> None:
        """Record one update's merit."""
        self.since_tenfold += 1
        self.since_halved += 1
        if merit < 0.1 * self.tenfold:
            self.tenfold, self.since_tenfold = merit, 0
        if merit < 0.5 * self.halved:
            self.halved, self.since_halved = merit, 0

    @property
    def stalled(self) -> bool:
        return self.since_tenfold >= max(self.window // 2, 1)

    @property
    def halted(self) -> bool:
        return self.since_halved >= self.window


def _polish_multipliers(
    objective: _Objective, lap: sp.csr_matrix, y: np.ndarray, z: np.ndarray, norms: np.ndarray
) -> np.ndarray:
    """Multipliers of the near-active constraints from stationarity (L - B*(z)) Y = 0, z >= 0.

    The augmented Lagrangian's multipliers are only as accurate as its inner solves; the
    certificate needs them tight, so they are refitted by sparse bounded least squares with one
    column per near-active edge.
    """
    active = np.flatnonzero((z > 0) | (norms < 1.0 + 1e-6))
    if active.size == 0:
        return z
    diff = objective.differences(y)[active]  # (a, d, r)
    n, d, r = objective.n, objective.d, y.shape[1]
    count = active.size
    # Column l of the system is C^l Y: +D_l in node i's rows, -D_l in node j's rows. It has
    # 2 d r nonzeros, so the system is sparse however many constraints are near-active.
    block = np.arange(d * r)
    rows = np.concatenate(
        [objective.edges[active, 0:1] * d * r + block, objective.edges[active, 1:2] * d * r + block],
        axis=1,
    ).ravel()
    cols = np.repeat(np.arange(count), 2 * d * r)
    flat = diff.reshape(count, d * r)
    vals = np.concatenate([flat, -flat], axis=1).ravel()
    system = sp.csr_matrix((vals, (rows, cols)), shape=(n * d * r, count))
    target = (lap @ y).ravel()
    import scipy.optimize as so  # see preconditioning.inner_solve

    fit = so.lsq_linear(system, target, bounds=(0.0, np.inf), method="trf", tol=1e-12,
                        lsmr_tol="auto", max_iter=200)
    polished = fit.x
    out = np.zeros_like(z)
    out[active] = polished
    return out


def _start(problem: LocationProblem, objective: _Objective, initial_rank: int,
           rng: np.random.Generator) -> np.ndarray:
    """The start Y (dn, initial_rank): the LS solution, scaled, and small random columns."""
    n, d = problem.num_nodes, problem.dim
    # Start from the LS solution scaled so that (nearly) every constraint holds: by its shortest
    # edge, but never more than 100x its median edge, so that one near-zero LS edge cannot blow
    # the start up. Where LS has collapsed (most edges of near-zero length, the seed's failure
    # mode of (2.2)) it carries no useful shape, and the extra columns get full weight instead.
    # Collapse shows as the norm sitting on a few nodes: Gaussian locations spread it over about
    # 0.6 n of them (the inverse participation ratio), a collapsed solution over one or two.
    locations, _ = solve_ls(problem)
    y = locations.reshape(n * d, 1)
    start_norms = objective.parts(objective.differences(y))[1]
    median = float(np.median(start_norms))
    share = np.sum(locations**2, axis=1) / np.sum(locations**2)
    collapsed = 1.0 / float(np.sum(share**2)) < 0.25 * n
    scale = float(start_norms.mean()) if collapsed else max(float(start_norms.min()), 1e-4 * median)
    y = y / np.sqrt(scale)
    extra = max(initial_rank - 1, 0 if not collapsed else 1)
    if extra:
        noise = rng.standard_normal((n * d, extra)) / np.sqrt(2.0 * extra)
        y = np.concatenate([y, (1.0 if collapsed else 1e-3) * noise], axis=1)
    return y


def _solution(problem: LocationProblem, objective: _Objective, y: np.ndarray, z: np.ndarray,
              status: Status, iterations: int, cost: float, certified: bool, min_eig: float,
              lower_bound: float) -> LowRankSolution:
    """The solver's result from the last iterate: Y centred, its proven optimality gap bound
    (:mod:`.certificate`) and the dual slack's smallest eigenvalue."""
    n, d = problem.num_nodes, problem.dim
    y = y - centroid_basis(n, d) @ (centroid_basis(n, d).T @ y)
    final_costs, norms, _ = objective.parts(objective.differences(y))
    bound = float("nan")
    if norms.min() > 0:
        bound = gap_bound(problem, float(np.sum(final_costs)), float(norms.min()), z).gap
    slack_eig = min_eig if np.isfinite(min_eig) else lower_bound
    return LowRankSolution(
        factor=y,
        status=status,
        iterations=iterations,
        objective=cost,
        dual_objective=float(np.sum(z)),
        primal_infeasibility=float(np.max(np.maximum(1.0 - norms, 0.0))),
        dual_infeasibility=max(-slack_eig, 0.0) if np.isfinite(slack_eig) else float("nan"),
        certified=certified,
        min_dual_slack_eigenvalue=min_eig,
        dual_slack_lower_bound=lower_bound,
        optimality_gap_bound=bound,
        rank=y.shape[1],
        multipliers=z,
    )


def solve_sdr_lowrank(problem: LocationProblem, options: LowRankOptions | Mapping[str, Any] | None = None) -> LowRankSolution:
    """Solve the SDR (2.6) by a certified Burer-Monteiro factorisation.

    Parameters
    ----------
    problem : LocationProblem
    options : LowRankOptions or dict, optional

    Returns
    -------
    LowRankSolution
        ``factor`` Y with T* = Y Y^T; ``certified`` tells whether the dual certificate held.
    """
    options = coerce_options(options, LowRankOptions)
    rng = np.random.default_rng(options.random_seed)
    m = problem.num_edges
    objective = _Objective(problem)
    lap = problem.laplacian()
    tau = options.certificate_tolerance * laplacian_scale(problem)  # lambda_min(S) >= -tau: PSD

    y = _start(problem, objective, options.initial_rank, rng)
    start_cost = float(np.sum(objective.parts(objective.differences(y))[0]))
    rho = rho_start = options.initial_penalty_scale * max(start_cost, 1e-3) / m
    z = np.zeros(m)
    preconditioner = _preconditioner(problem, lap, options)
    watch = _StallWatch(options.stall_iterations)
    lobpcg_precond = functools.cache(lambda: laplacian_inverse(problem, lap))

    status = Status.MAX_ITERATIONS
    certified = False
    min_eig = lower_bound = float("nan")
    violation_before = merit = np.inf
    iteration = 0
    cost = np.nan
    for iteration in range(1, options.max_outer_iterations + 1):
        r = y.shape[1]
        # Inexact inner solves while the multipliers are far off: the gradient need fall only
        # in proportion to the last update's merit max(violation, gap).
        drop = min(options.inner_tolerance_of_merit * merit, _MAX_GRADIENT_DROP)
        y = inner_solve(objective, preconditioner, y, z, rho, options.max_inner_iterations, drop)
        cost, norms, z, violation, gap = _multiplier_update(objective, y, z, rho, iteration)
        feasible = violation < options.feasibility_tolerance
        if feasible:
            z, gap = _polished(objective, lap, y, z, norms, cost, gap)
        converged = feasible and gap < options.gap_tolerance
        merit = max(violation, gap)
        watch.update(merit)
        # Near a saddle of the factorised problem L-BFGS creeps and the gap stalls; looking at
        # the dual slack now and then (and whenever progress stalls) finds the negative
        # curvature to escape along early.
        probe = feasible and (iteration % options.curvature_check_every == 0 or watch.stalled)
        if converged or probe:
            check = check_dual_slack(problem, z, y, rng, options.escape_directions, tau,
                                      lobpcg_precond)
            min_eig, lower_bound = check.min_eig, check.lower_bound
            stop = _stop_after_check(check, converged, r, options.max_rank)
            if stop is not None:
                status, certified = stop, stop is Status.SOLVED
                break
            if not check.psd and check.escapes.shape[1]:
                # Escape the spurious stationary point along the negative curvature directions.
                y = _widened(y, check.escapes[:, : options.max_rank - r], cost, m)
                # The multipliers are already good: restart the penalty low, where L-BFGS is
                # fast.
                rho, violation_before, merit = rho_start, np.inf, np.inf
                watch.reset()
                continue
        if watch.halted:
            # No escape found and no progress: further updates would only repeat this one.
            logger.info("low-rank SDR: progress stalled at update %d (gap %.1e, violation %.1e); "
                        "stopping with the proven gap bound", iteration, gap, violation)
            break
        # Raise the penalty only while feasibility is what lags (the standard ALM rule).
        if not feasible and violation > 0.25 * violation_before:
            rho = min(4.0 * rho, options.max_penalty_growth * rho_start)
        violation_before = violation

    return _solution(problem, objective, y, z, status, iteration, cost, certified, min_eig,
                     lower_bound)


def _preconditioner(problem: LocationProblem, lap: sp.csr_matrix,
                    options: LowRankOptions) -> Preconditioner | None:
    """The inner solves' preconditioner: on problems small enough to factor, when asked for
    and the Laplacian is ill-conditioned enough to need it (None otherwise)."""
    precondition = (options.precondition
                    and problem.num_nodes * problem.dim <= PRECONDITION_MAX_DIM and (
        options.precondition_min_condition <= 0
        or laplacian_condition(problem, lap) >= options.precondition_min_condition))
    return Preconditioner(problem, lap) if precondition else None


def _multiplier_update(
    objective: _Objective, y: np.ndarray, z: np.ndarray, rho: float, iteration: int
) -> tuple[float, np.ndarray, np.ndarray, float, float]:
    """The multiplier update after an inner solve and the measures of the new point.

    Returns the cost, the constraint values ||Y_i - Y_j||^2, the new multipliers z, the
    largest violation of (2.6b) and the relative gap between cost and dual bound sum(z).
    """
    costs, norms, _ = objective.parts(objective.differences(y))
    cost = float(np.sum(costs))
    z = np.maximum(z - rho * (norms - 1.0), 0.0)
    violation = float(np.max(np.maximum(1.0 - norms, 0.0)))
    slackness = float(np.max(z * np.abs(norms - 1.0))) / max(cost, 1e-12)
    gap = abs(cost - float(np.sum(z))) / (1.0 + cost)
    logger.debug(
        "low-rank %3d: rank %d cost %.8e violation %.2e slackness %.2e gap %.2e rho %.2e",
        iteration, y.shape[1], cost, violation, slackness, gap, rho,
    )
    return cost, norms, z, violation, gap


def _polished(objective: _Objective, lap: sp.csr_matrix, y: np.ndarray, z: np.ndarray,
              norms: np.ndarray, cost: float, gap: float) -> tuple[np.ndarray, float]:
    """The multipliers refitted by :func:`_polish_multipliers` with their gap, where they
    close the gap further; else ``z`` and ``gap`` as they were."""
    polished = _polish_multipliers(objective, lap, y, z, norms)
    polished_gap = abs(cost - float(np.sum(polished))) / (1.0 + cost)
    if polished_gap < gap:
        return polished, polished_gap
    return z, gap


def _widened(y: np.ndarray, escapes: np.ndarray, cost: float, num_edges: int) -> np.ndarray:
    """Y with the escape directions appended as new columns, small beside the edges' cost."""
    return np.concatenate([y, 1e-2 * np.sqrt(cost / max(num_edges, 1)) * escapes], axis=1)


def _stop_after_check(check: SlackCheck, converged: bool, rank: int, max_rank: int) -> Status | None:
    """The status to stop with after a dual-slack check (SOLVED: certified), or None to go on:
    refining the multipliers (no negative curvature, or the check found no direction before
    convergence) or escaping along ``check.escapes``."""
    if check.psd:
        return Status.SOLVED if converged else None
    if check.escapes.shape[1] == 0:
        # Not proven PSD, yet no direction to escape along: the factorisation was
        # inconclusive and LOBPCG found no negative curvature.
        if converged:
            logger.warning("low-rank SDR: the certificate test was inconclusive")
            return Status.NUMERICAL_ERROR
        return None
    if rank >= max_rank:
        logger.warning("low-rank SDR: rank limit %d reached without a certificate", rank)
        return Status.MAX_ITERATIONS
    return None
