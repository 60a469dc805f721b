"""The location problem of seed section 2 and what its solvers take and return.

Given an undirected graph and, on every edge (i, j), a unit vector along ``t_i - t_j`` (its sign
is ignored: only the line Gamma_ij = gamma gamma^T enters), the locations are estimated up to a
global translation, scale and sign. This module holds the problem (with the matrix L of (2.4)),
the options of every solver and the result types; the solvers live beside it and
:mod:`.estimate` dispatches between them.
"""

from __future__ import annotations

import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp

from ..core.graph import number_array, require_connected, validate_edges
from ..core.options import Options, check_bool, check_number, check_positive
from ..core.status import Status

# The SDR's solvers (LocationOptions.solver).
SdrSolver = Literal["lowrank", "admm", "clarabel"]
SDR_SOLVERS: tuple[str, ...] = typing.get_args(SdrSolver)


def location_arguments(
    edges: Any, directions: Any, num_nodes: Any = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """The arguments of a location solve, checked before any work with errors naming them.

    Parameters
    ----------
    edges : array_like, shape (m, 2)
        Checked by :func:`colmap_sdr.core.graph.validate_edges`.
    directions : array_like, shape (m, d)
        Integers or floats; returned as float64 (the solvers' arithmetic).
    num_nodes : int, optional
        Defaults to ``edges.max() + 1``.

    Returns
    -------
    edges : ndarray of int64, shape (m, 2)
    directions : ndarray of float64
        As given otherwise: :class:`LocationProblem` checks the shape and normalises.
    num_nodes : int

    Raises
    ------
    ValueError
        ``edges`` or ``num_nodes`` as :func:`validate_edges` refuses them, or ``directions``
        that is not an array of numbers (None, ragged rows, strings).
    """
    edges, num_nodes = validate_edges(edges, num_nodes)
    return edges, number_array(directions, "directions", "an (m, d) array of numbers"), num_nodes


@dataclass(frozen=True)
class LocationProblem:
    """A location-from-lines instance: graph, one unit direction per edge, node count.

    Directions are normalised here; edges are validated with :func:`colmap_sdr.core.graph.validate_edges`
    and the graph must be connected with no isolated node (otherwise the locations are not
    determined at all, let alone up to one global similarity).
    """

    edges: np.ndarray  # (m, 2) int64
    directions: np.ndarray  # (m, d) float64, unit rows
    num_nodes: int
    # What is computed once per problem and read by several stages of one solve (the LS
    # eigenpairs: the low-rank and ADM solvers' start and the determinacy test).
    cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        edges, num_nodes = validate_edges(self.edges, self.num_nodes)
        directions = np.asarray(self.directions, dtype=np.float64)
        m = edges.shape[0]
        if directions.ndim != 2 or directions.shape[0] != m or directions.shape[1] < 2:
            raise ValueError(f"directions.shape={directions.shape} but expected ({m}, d) with d >= 2")
        bad = np.flatnonzero(~np.all(np.isfinite(directions), axis=1))
        if bad.size:
            raise ValueError(f"directions[{bad[0]}] is not finite ({bad.size} such row(s))")
        # Only the line of a direction enters, never its length: each row is scaled first by
        # the power of two of its largest entry, so that squaring it neither overflows (1e200)
        # nor underflows (1e-200); a power of two scales exactly, so ordinary rows normalise
        # to the same bits as without it.
        largest = np.max(np.abs(directions), axis=1)
        zero = np.flatnonzero(largest == 0)
        if zero.size:
            raise ValueError(f"directions[{zero[0]}] has zero length ({zero.size} such row(s))")
        directions = np.ldexp(directions, -np.frexp(largest)[1][:, None])
        require_connected(num_nodes, edges)
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "directions",
                           directions / np.linalg.norm(directions, axis=1)[:, None])
        object.__setattr__(self, "num_nodes", num_nodes)

    @property
    def dim(self) -> int:
        return int(self.directions.shape[1])

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    def projections(self) -> np.ndarray:
        """Q_ij = I_d - gamma_ij gamma_ij^T for every edge, shape (m, d, d)."""
        g = self.directions
        return np.eye(self.dim)[None] - g[:, :, None] * g[:, None, :]

    def laplacian(self) -> sp.csr_matrix:
        """The (dn x dn) sparse matrix L of (2.4); node i owns rows i*d .. i*d + d - 1."""
        return self.edge_block_laplacian(self.projections())

    def edge_block_laplacian(self, blocks: np.ndarray, mask: np.ndarray | None = None) -> sp.csr_matrix:
        """sum_l (e_i - e_j)(e_i - e_j)^T (x) B_l over the edges l = (i, j) of ``mask``.

        ``blocks`` holds one d x d block B_l per selected edge (L of (2.4) has B_l = Q_ij).
        """
        d, n = self.dim, self.num_nodes
        edges = self.edges if mask is None else self.edges[mask]
        m = edges.shape[0]
        offsets = np.arange(d)

        def block(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            base = nodes[:, None] * d + offsets[None, :]
            return (
                np.broadcast_to(base[:, :, None], (m, d, d)),
                np.broadcast_to(base[:, None, :], (m, d, d)),
            )

        ri, ci = block(edges[:, 0])
        rj, cj = block(edges[:, 1])
        # +B_l on both diagonal blocks, -B_l on both off-diagonal blocks.
        rows = np.concatenate([ri, rj, ri, rj]).ravel()
        cols = np.concatenate([ci, cj, cj, ci]).ravel()
        vals = np.concatenate([blocks, blocks, -blocks, -blocks]).ravel()
        return sp.csr_matrix((vals, (rows, cols)), shape=(d * n, d * n))

    def cost(self, locations: np.ndarray) -> float:
        """sum_ij ||Q_ij (t_i - t_j)||^2, the objective of (2.2a) and (2.3a)."""
        diff = locations[self.edges[:, 0]] - locations[self.edges[:, 1]]
        along = np.einsum("md,md->m", diff, self.directions)
        return float(np.sum(diff * diff) - np.sum(along * along))


@dataclass(kw_only=True)
class AdmmOptions(Options):
    """Options of the ADM solver (Algorithm 1, Appendix C; Wen, Goldfarb & Yin 2010)."""

    max_iterations: int = 5000  # iteration limit
    tolerance: float = 1e-5  # stop when relative primal, dual infeasibility and gap are all below
    # mu_0 = initial_penalty_scale * Tr(T^0) / ||L||_F: mu trades T's scale against the dual
    # slack's, and ||R*|| is well below ||L||; 10 was the best
    # measured on small instances (1 and 100 converged far slower).
    initial_penalty_scale: float = 10.0
    # Rebalance mu every penalty_update_every iterations from the primal and dual sides of the
    # duality gap (admm.py): with outliers it converges where a fixed mu does not; a window
    # of 10 oscillates (BENCHMARKS.md, "Measurements behind the defaults").
    adapt_penalty: bool = True
    penalty_update_every: int = 50  # iterations between penalty updates
    penalty_balance_ratio: float = 5.0  # rescale mu when one side exceeds the other by this
    penalty_factor: float = 2.0  # multiplicative step of a mu update
    # dn up to which F is decomposed densely (eigh of the negative part); above, by LOBPCG.
    # At dn = 600 (n = 200) dense took 55 ms per iteration, the warm-started LOBPCG 119 ms.
    dense_max_dim: int = 600
    eig_buffer: int = 4  # extra eigenvectors kept in the partial decomposition beyond the rank
    eig_tolerance: float = 1e-9  # LOBPCG residual tolerance of the partial decomposition
    eig_max_iterations: int = 200  # LOBPCG iterations per partial decomposition
    # rho of the primal update X += rho mu (A*(y) + S - W); Wen et al. allow (0, (1 + sqrt 5)/2).
    # 1.6 takes 20-40 % fewer iterations than 1 with the adaptive penalty (BENCHMARKS.md, "Measurements behind the defaults").
    step_size: float = 1.6
    warm_start_ls: bool = True  # start from the LS solution (rank 1, feasible) instead of T = 0

    def __post_init__(self) -> None:
        check_positive(self, "max_iterations", "tolerance", "initial_penalty_scale",
                       "penalty_update_every", "penalty_balance_ratio", "penalty_factor",
                       "eig_tolerance", "eig_max_iterations")
        check_number(self, "step_size", low=0.0, high=(1.0 + 5.0**0.5) / 2.0, low_open=True,
                     high_open=True)
        check_number(self, "dense_max_dim", "eig_buffer", low=0, integer=True)
        check_bool(self, "adapt_penalty", "warm_start_ls")


@dataclass(kw_only=True)
class LowRankOptions(Options):
    """Options of the certified Burer-Monteiro solver."""

    # Columns of Y at the start (the LS solution plus small random ones). Wider starts avoid
    # saddle escapes on very noisy instances (T* of rank ~10) but slow the common near-rank-1
    # ones (measured 2x at n = 200, sigma = 0.01; 1.4x faster at p = 0.05).
    initial_rank: int = 5
    max_rank: int = 40  # give up widening Y beyond this many columns
    escape_directions: int = 4  # negative-curvature directions of S added per escape
    curvature_check_every: int = 5  # outer iterations between dual-slack checks before convergence
    max_outer_iterations: int = 100  # augmented Lagrangian multiplier updates
    max_inner_iterations: int = 500  # L-BFGS iterations per multiplier update
    # Unpreconditioned inner solves stop once the gradient fell to this multiple of the last
    # update's max(violation, gap) (at most 1e-2) of its start value; 0: to 1e-12 every time.
    # Inner solves far below the outer loop's accuracy are wasted: at n = 1000 the same
    # certified optimum took 2796 evaluations against 4519.
    inner_tolerance_of_merit: float = 1.0
    feasibility_tolerance: float = 1e-7  # max violation of ||Y_i - Y_j||^2 >= 1 accepted
    gap_tolerance: float = 1e-5  # relative gap between the primal cost and the dual bound sum(z)
    certificate_tolerance: float = 1e-7  # lambda_min(S) >= -tol * ||L||_2 counts as PSD
    initial_penalty_scale: float = 10.0  # rho_0 = scale * (cost of the start) / m
    max_penalty_growth: float = 1e4  # rho never exceeds this multiple of rho_0 (conditioning)
    random_seed: int = 0  # for the random start columns and eigensolver starts
    # Condition the inner L-BFGS solves by a Cholesky factor of the penalised Laplacian (see
    # preconditioning.Preconditioner); only up to dn = preconditioning.PRECONDITION_MAX_DIM,
    # and only when L is ill-conditioned: preconditioning.laplacian_condition at least
    # precondition_min_condition (0: always). On well-mixed graphs the preconditioner's dense
    # triangular solves cost more than they save; a barely rigid street (condition ~1e6)
    # needs them (BENCHMARKS.md, "Measurements behind the defaults").
    precondition: bool = True
    precondition_min_condition: float = 1e4
    # The solver stops (status MAX_ITERATIONS, with its proven optimality_gap_bound) when
    # max(violation, gap) has not halved in this many multiplier updates and no escape was found.
    stall_iterations: int = 20

    def __post_init__(self) -> None:
        check_positive(self, "initial_rank", "max_rank", "max_outer_iterations",
                       "max_inner_iterations", "feasibility_tolerance", "gap_tolerance",
                       "certificate_tolerance", "initial_penalty_scale", "max_penalty_growth",
                       "escape_directions", "curvature_check_every", "stall_iterations")
        check_number(self, "random_seed", low=0, integer=True)
        check_number(self, "precondition_min_condition", "inner_tolerance_of_merit", low=0)
        check_bool(self, "precondition")
        if self.max_rank < self.initial_rank:
            raise ValueError(f"max_rank={self.max_rank} but expected >= initial_rank={self.initial_rank}")


@dataclass(kw_only=True)
class LocationOptions(Options):
    """Options of :func:`~.estimate.estimate_locations`."""

    method: Literal["sdr", "ls"] = "sdr"  # (2.6) or the LS baseline (2.2)
    # SDR solver: "lowrank" (certified Burer-Monteiro, the fastest measured), "admm"
    # (Algorithm 1) or "clarabel" (interior point, a handful of nodes only).
    solver: SdrSolver = "lowrank"
    admm: AdmmOptions = field(default_factory=AdmmOptions)  # ADM settings
    lowrank: LowRankOptions = field(default_factory=LowRankOptions)  # Burer-Monteiro settings
    clarabel_tolerance: float = 1e-8  # Clarabel's gap and feasibility tolerances
    num_eigenvalues: int = 5  # leading eigenvalues of T* to report

    def __post_init__(self) -> None:
        check_positive(self, "clarabel_tolerance")
        check_positive(self, "num_eigenvalues", integer=True)


@dataclass(frozen=True)
class SdrSolution:
    """What an SDR solver hands back: T* as a factor, T* = factor @ factor.T, and diagnostics."""

    factor: np.ndarray  # (dn, r)
    status: Status
    iterations: int
    objective: float  # Tr(L T*)
    dual_objective: float  # sum of the edge multipliers z
    primal_infeasibility: float  # relative, as in the stopping rule
    dual_infeasibility: float  # relative, as in the stopping rule


@dataclass(frozen=True)
class LocationResult:
    """Estimated locations and how they were obtained."""

    locations: np.ndarray  # (n, d), centred; row k is node k
    status: Status
    method: str
    solver: str
    iterations: int
    seconds: float
    objective: float  # Tr(L T*) for the SDR, the LS cost (2.2a) of the unit-norm solution for LS
    eigenvalues: np.ndarray  # leading eigenvalues of T* (SDR) or of the LS solution, descending
    # (lambda_1 - lambda_2) / lambda_1 of T*; 1 means rank 1 (tight). NaN where there is no
    # T* to measure: the LS method, or a T* = 0 (no leading eigenvalue).
    spectral_gap: float
    primal_infeasibility: float = 0.0
    dual_infeasibility: float = 0.0
    dual_objective: float = float("nan")
    certified: bool | None = None  # low-rank solver only: whether its optimality certificate held
    # Low-rank solver only (NaN otherwise): a proven bound on Tr(L T') - p*, T' the returned T*
    # scaled to be feasible (absolute, units of ``objective``; locations.certificate).
    optimality_gap_bound: float = float("nan")
    # Whether the graph is parallel rigid (motion.rigidity.is_parallel_rigid), i.e. whether its
    # lines fix the locations up to one translation, scale and sign; None when not tested.
    # A graph that is not has status UNDETERMINED: every rigid piece can be moved on its own
    # (as has a rigid graph whose directions leave a motion free: cameras on one line).
    parallel_rigid: bool | None = None
    message: str = ""  # why the result is not a unique answer ("" when it is)
