"""The dispatcher of the location stage (seed Table 1, step 9): one problem, one solver, rounding.

``method="sdr"`` solves the semidefinite relaxation (2.6) by a certified low-rank factorisation
(``solver="lowrank"``, the default and the fastest measured), by the ADM of Algorithm 1
(``solver="admm"``, first-order and slow to converge) or by Clarabel's interior point
(``solver="clarabel"``, the test oracle, sensible for a handful of nodes only), then rounds by the
leading eigenvector of T*. ``method="ls"`` is the least-squares eigenvector method (2.2) of the
seed's [3, 9], kept as a baseline.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from ..core.options import coerce_options
from ..core.status import Status
from ..motion.rigidity import is_parallel_rigid
from .admm import solve_sdr_admm
from .clarabel import solve_sdr_clarabel
from .lowrank import solve_sdr_lowrank
from .ls import FREE_MOTION_MAX_EIGENVALUE, free_motion_eigenvalue, solve_ls
from .problem import (
    LocationOptions,
    LocationProblem,
    LocationResult,
    SdrSolution,
    location_arguments,
)

logger = logging.getLogger(__name__)


def estimate_locations(
    edges: np.ndarray,
    directions: np.ndarray,
    num_nodes: int | None = None,
    options: LocationOptions | Mapping[str, Any] | None = None,
) -> LocationResult:
    """Estimate locations from pairwise lines by the SDR (2.6) or the LS method (2.2).

    Parameters
    ----------
    edges : array_like, shape (m, 2)
        Node index pairs of a connected graph (orientation irrelevant).
    directions : array_like, shape (m, d)
        Vectors along ``t_i - t_j`` for every edge; normalised here, sign ignored.
    num_nodes : int, optional
        Number of nodes; defaults to ``edges.max() + 1``.
    options : LocationOptions or dict, optional

    Returns
    -------
    LocationResult
        ``locations`` is centred and defined up to a global scale and sign. The graph is tested
        for parallel rigidity first (``parallel_rigid``): on a graph that is not, the lines fix
        each rigid piece only up to its own translation and scale, so the optimum (certified
        or not) is one of many and a solve that met its criteria ends ``UNDETERMINED``, with
        ``message`` saying why.

    Raises
    ------
    TypeError, ValueError
        An argument or option refused, named (:func:`.problem.location_arguments`).

    Examples
    --------
    >>> import numpy as np
    >>> from colmap_sdr import estimate_locations
    >>> t = np.random.default_rng(0).normal(size=(6, 3))
    >>> edges = np.array([(i, j) for i in range(6) for j in range(i + 1, 6)])
    >>> result = estimate_locations(edges, t[edges[:, 0]] - t[edges[:, 1]])
    >>> result.status.name, round(result.spectral_gap, 3)
    ('SOLVED', 1.0)
    """
    options = coerce_options(options, LocationOptions)
    edges, directions, num_nodes = location_arguments(edges, directions, num_nodes)
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=num_nodes)
    start = time.perf_counter()
    verdict = undetermined_reason(problem)
    if options.method == "ls":
        return _undetermined_unless(verdict, _ls_result(problem, start))
    return _undetermined_unless(verdict, _sdr_result(problem, options, start))


def _sdr_result(problem: LocationProblem, options: LocationOptions, start: float) -> LocationResult:
    """The SDR (2.6) solved by ``options.solver``, rounded to locations, and logged."""
    solution = _solve_sdr(problem, options)
    locations, eigenvalues = round_solution(solution.factor, problem.num_nodes, problem.dim)
    top = eigenvalues[: options.num_eigenvalues]
    gap = spectral_gap(eigenvalues)  # all of them: num_eigenvalues = 1 must not read as rank 1
    seconds = time.perf_counter() - start
    logger.info(
        "SDR (%s) on %d nodes, %d edges: %s after %d iterations in %.2f s, spectral gap %.4f",
        options.solver,
        problem.num_nodes,
        problem.num_edges,
        solution.status.name,
        solution.iterations,
        seconds,
        gap,
    )
    if solution.status is not Status.SOLVED:
        logger.warning("SDR solver stopped with status %s", solution.status.name)
    return LocationResult(
        locations=locations,
        status=solution.status,
        method="sdr",
        solver=options.solver,
        iterations=solution.iterations,
        seconds=seconds,
        objective=solution.objective,
        eigenvalues=top,
        spectral_gap=gap,
        primal_infeasibility=solution.primal_infeasibility,
        dual_infeasibility=solution.dual_infeasibility,
        dual_objective=solution.dual_objective,
        certified=getattr(solution, "certified", None),
        optimality_gap_bound=getattr(solution, "optimality_gap_bound", float("nan")),
    )


def undetermined_reason(problem: LocationProblem) -> tuple[bool, str]:
    """Whether the graph of ``problem`` is parallel rigid, and why its lines do not fix its
    locations up to translation and scale ("" when they do): the graph is not parallel rigid
    (any directions leave each rigid piece free), or these directions leave a motion free
    (:func:`.ls.free_motion_eigenvalue`; cameras on one line)."""
    n = problem.num_nodes
    if not is_parallel_rigid(n, problem.edges, problem.dim):
        return False, (f"the graph of {n} nodes is not parallel rigid: its lines do not fix the "
                "locations (each rigid piece can be moved and scaled on its own), so the "
                "optimum is not unique; add edges or solve each maximal rigid component "
                "(motion.rigidity.maximal_rigid_components)")
    value = free_motion_eigenvalue(problem)
    if value <= FREE_MOTION_MAX_EIGENVALUE:
        return True, (f"the directions of the {n} nodes do not fix their locations although the "
                f"graph is parallel rigid: a motion other than translation and scale keeps "
                f"every line (second eigenvalue of L {value:.1e} of its mean diagonal; cameras "
                "on one line, say), so the optimum is not unique")
    return True, ""


def _undetermined_unless(verdict: tuple[bool, str], result: LocationResult) -> LocationResult:
    """``result`` with its rigidity verdict (the graph's rigidity, and the reason the lines do
    not fix the locations, "" when they do): where they do not, a solve that met its criteria
    is UNDETERMINED (an unfinished or broken one keeps its own status)."""
    rigid, reason = verdict
    if not reason:
        return dataclasses.replace(result, parallel_rigid=True)
    logger.warning("locations: %s", reason)
    status = Status.UNDETERMINED if result.status is Status.SOLVED else result.status
    return dataclasses.replace(result, status=status, parallel_rigid=rigid, message=reason)


def _ls_result(problem: LocationProblem, start: float) -> LocationResult:
    """The LS method (2.2) on ``problem`` as a location result; ``start`` is the clock's
    reading when the stage began."""
    locations, cost = solve_ls(problem)
    seconds = time.perf_counter() - start
    return LocationResult(
        locations=locations,
        status=Status.SOLVED,
        method="ls",
        solver="eigen",
        iterations=1,
        seconds=seconds,
        objective=cost,
        eigenvalues=np.array([1.0]),
        spectral_gap=float("nan"),  # no T* to be tight or not
    )


def _solve_sdr(problem: LocationProblem, options: LocationOptions) -> SdrSolution:
    """The SDR (2.6) by ``options.solver``."""
    if options.solver == "clarabel":
        return solve_sdr_clarabel(problem, tolerance=options.clarabel_tolerance)
    if options.solver == "lowrank":
        return solve_sdr_lowrank(problem, options.lowrank)
    return solve_sdr_admm(problem, options.admm)


def spectral_gap(eigenvalues: np.ndarray) -> float:
    """(lambda_1 - lambda_2) / lambda_1 of descending eigenvalues: 1 for a rank-1 T*, NaN for
    T* = 0 (no leading eigenvalue to compare with); a single eigenvalue (T* of rank 1 in a
    1 x 1 Gram matrix) counts as rank 1."""
    if eigenvalues.size == 0 or not eigenvalues[0] > 0:
        return float("nan")
    if eigenvalues.size == 1:
        return 1.0
    return float((eigenvalues[0] - eigenvalues[1]) / eigenvalues[0])


def round_solution(factor: np.ndarray, num_nodes: int, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic rounding of T* = factor factor^T: its leading eigenvector, scaled.

    Returns the (n, d) locations (the leading eigenvector times sqrt(lambda_1), centred, so that
    a rank-1 T* = t t^T gives back t up to sign) and all eigenvalues of T*, descending.
    """
    if factor.shape[1] == 0:
        return np.zeros((num_nodes, dim)), np.zeros(1)
    # T = W W^T shares its nonzero spectrum with the small r x r Gram matrix W^T W.
    u, s, _ = np.linalg.svd(factor, full_matrices=False)
    lead = u[:, 0] * s[0]
    # Fix the sign so that results are reproducible: largest-magnitude entry positive.
    lead = lead * np.sign(lead[np.argmax(np.abs(lead))])
    locations = lead.reshape(num_nodes, dim)
    locations = locations - locations.mean(axis=0)
    return locations, s**2
