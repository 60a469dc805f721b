"""Camera locations from lines and absolute position priors (GPS): the SDR (2.6) with prior
terms, in a metric frame.

Problem. The lines give unit directions gamma_ij along t_i - t_j in the rotations' frame; the
priors give positions p_k with covariances S_k, in a local metric frame (ENU for WGS84 priors,
:mod:`colmap_sdr.colmap.pose_priors`). The two frames differ by a rotation R (the rotation
averaging fixes its frame only up to one), so the lines read R gamma_ij in the priors' frame.
For a fixed R the estimate is

    min_t  sum_ij w_ij |Q_ij (t_i - t_j)|^2 + sum_k (t_k - p_k)^T W_k (t_k - p_k),

with Q_ij = I - (R gamma_ij)(R gamma_ij)^T as in (2.4), W_k = omega_k S_k^-1 (the prior
covariance; an isotropic ``prior_stddev_m`` where a prior has none or the covariances are not
trusted), and w_ij = omega_ij / (sigma^2 b_ij^2): |Q_ij (t_i - t_j)| is the distance of t_i from
the line through t_j, about b_ij sigma for a line sigma off at baseline b_ij, so this weight
makes the line term the squared angle in units of ``line_stddev_deg``. omega are robust
(Cauchy) weights, b_ij the baselines of the current estimate.

The relaxation. Lift t to X = [t; 1][t; 1]^T as (2.6) lifts t to G = t t^T: the cost is
<C, X> with C = [[A, -b], [-b^T, c]], A = L_w + W (L_w the weighted L of (2.4), W the block
diagonal of the W_k), b = (W_k p_k)_k, c = sum_k p_k^T W_k p_k, and the SDR is

    min <C, X>  subject to  X >= 0 (PSD),  X_{dn+1, dn+1} = 1.

The priors fix the translation and the scale that (2.6) fixes by Tr(L_ij G) >= 1, so those
constraints go. C is PSD (a sum of squares), and for any feasible X with last column [x; 1],
X - [x; 1][x; 1]^T is PSD (Schur complement) with its last row and column zero, so
<C, X> >= [x; 1]^T C [x; 1]: the relaxation is tight, its minimiser has rank one, and it is the
solution of the sparse linear system A t = b, which is solved instead of the SDP. A is
positive definite once the priors fix every translation and scale the lines leave free (two
distinct priors on a parallel rigid graph; on a collinear set of centres, as a straight road,
one prior per camera pins the spacing the lines cannot).

R is found first from the centres of the lines-only solve (the SDR), by a robust similarity
to the priors (:func:`colmap_sdr.colmap.pose_priors.align_to_priors`), then refined between solves by Procrustes on the signed
lines (the sign each line has in the current estimate). Robustness: Cauchy weights omega on the
priors' Mahalanobis residuals and on the lines' angles (IRLS); then the priors farther than the
outlier test allows (chi-square on the covariance, or ``max_prior_error_m``) are rejected and
the estimate is solved again without them.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..core.linalg import is_symmetric_positive_definite, solve_nonsingular
from ..core.options import Options, check_bool, check_number, check_positive
from ..core.status import Status

logger = logging.getLogger(__name__)

# The IRLS stops when no centre moved by more than this fraction of the largest coordinate.
STOP_CHANGE = 1e-5
# R is refined after this many first solves only, then held: the alternation converges
# linearly, slowly where R is weakly fixed (about the axis of a nearly straight path).
ROTATION_REFINEMENTS = 10
# The Cauchy scales of the IRLS: on a prior's squared Mahalanobis residual (the chi-square
# 95 % quantile at 3 degrees of freedom, as COLMAP's prior position loss) and on a line's
# squared angle in line_stddev_deg units (3 sigma).
PRIOR_CAUCHY_SCALE = 7.815
LINE_CAUCHY_SCALE = 9.0


@dataclass(frozen=True)
class PositionPriors:
    """Absolute positions of some nodes: ``nodes`` (k,) distinct node indices, ``positions``
    (k, 3) in a metric frame, ``covariances`` (k, 3, 3), NaN where a prior has none."""

    nodes: np.ndarray
    positions: np.ndarray
    covariances: np.ndarray

    def __post_init__(self) -> None:
        nodes = np.asarray(self.nodes, dtype=np.int64).reshape(-1)
        positions = np.asarray(self.positions, dtype=np.float64).reshape(-1, 3)
        k = nodes.size
        covariances = np.asarray(self.covariances, dtype=np.float64)
        if covariances.size == 0 and k:
            covariances = np.full((k, 3, 3), np.nan)
        covariances = covariances.reshape(-1, 3, 3)
        if positions.shape[0] != k or covariances.shape[0] != k:
            raise ValueError(f"{k} prior node(s) but {positions.shape[0]} position(s) and "
                             f"{covariances.shape[0]} covariance(s)")
        if np.unique(nodes).size != k:
            raise ValueError("a node has more than one position prior")
        bad = np.flatnonzero(~np.all(np.isfinite(positions), axis=1))
        if bad.size:
            raise ValueError(f"the position prior of node {nodes[bad[0]]} is not finite "
                             f"({bad.size} such prior(s))")
        for index in np.flatnonzero(np.all(np.isfinite(covariances), axis=(1, 2))):
            if not is_symmetric_positive_definite(covariances[index]):
                raise ValueError(f"the position covariance of node {nodes[index]} is not "
                                 "symmetric positive definite")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "covariances", covariances)

    @property
    def num_priors(self) -> int:
        return int(self.nodes.size)


@dataclass(frozen=True, kw_only=True)
class PriorLocationOptions(Options):
    """How the priors enter the location solve (``[mapper.priors]``)."""

    # Use the database's position priors (False: map as without them).
    use_priors: bool = True
    # Weight each prior by the inverse of its covariance; False, or where a prior has none:
    # an isotropic standard deviation of prior_stddev_m.
    use_covariances: bool = True
    prior_stddev_m: float = 3.0
    # The lines' angular standard deviation: the weight of a line against the priors.
    line_stddev_deg: float = 1.0
    # A prior is rejected when its squared Mahalanobis residual exceeds max_prior_chi2
    # (3 degrees of freedom; 16.27 is the 99.9 % quantile) or it is farther than
    # max_prior_error_m from its solved centre (0: no test in metres).
    max_prior_chi2: float = 16.27
    max_prior_error_m: float = 0.0
    # Robust IRLS iterations (the weights and the baselines), then the rotation refinements.
    max_iterations: int = 50
    robust: bool = True

    def __post_init__(self) -> None:
        check_bool(self, "use_priors", "use_covariances", "robust")
        check_positive(self, "prior_stddev_m", "line_stddev_deg", "max_prior_chi2")
        check_number(self, "max_prior_error_m", low=0)
        check_number(self, "max_iterations", integer=True, low=1)


@dataclass
class PriorLocationResult:
    """The metric centres (n, 3) in the priors' frame; ``rotation`` takes the lines' (the
    rotations') frame to it; per prior its residual (metres) and whether it was rejected."""

    locations: np.ndarray
    rotation: np.ndarray
    status: Status
    residuals_m: np.ndarray
    rejected: np.ndarray
    iterations: int
    message: str = ""


def prior_weights(priors: PositionPriors, options: PriorLocationOptions) -> np.ndarray:
    """W_k (k, 3, 3): the inverse covariances, or the isotropic fallback."""
    fallback = np.eye(3) / options.prior_stddev_m ** 2
    weights = np.repeat(fallback[None], priors.num_priors, axis=0)
    if options.use_covariances:
        has = np.all(np.isfinite(priors.covariances), axis=(1, 2))
        if np.any(has):
            weights[has] = np.linalg.inv(priors.covariances[has])
    return weights


def _cauchy(squared: np.ndarray, scale: float) -> np.ndarray:
    return 1.0 / (1.0 + squared / scale)


def line_matrix_entries(edges: np.ndarray, directions: np.ndarray, line_weights: np.ndarray
                        ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray],
                                   np.ndarray]:
    """The COO rows, columns and values of L_w (the weighted L of (2.4), t flattened
    node-major) as lists to concatenate, and its per-line blocks w_ij Q_ij (m, 3, 3)."""
    q = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    blocks = line_weights[:, None, None] * q
    i, j = edges[:, 0], edges[:, 1]
    rows, cols, vals = [], [], []
    offsets = np.arange(3)
    for a, b, sign in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
        r = (3 * a)[:, None, None] + offsets[None, :, None]
        c = (3 * b)[:, None, None] + offsets[None, None, :]
        rows.append(np.broadcast_to(r, blocks.shape).ravel())
        cols.append(np.broadcast_to(c, blocks.shape).ravel())
        vals.append((sign * blocks).ravel())
    return rows, cols, vals, blocks


def add_prior_entries(rows: list[np.ndarray], cols: list[np.ndarray], vals: list[np.ndarray],
                      nodes: np.ndarray, weights: np.ndarray) -> None:
    """Append to the COO lists of :func:`line_matrix_entries` the priors' blocks W_k (k, 3, 3)
    on the diagonal blocks of ``nodes`` (k,) (a node may have several)."""
    offsets = np.arange(3)
    r = (3 * nodes)[:, None, None] + offsets[None, :, None]
    c = (3 * nodes)[:, None, None] + offsets[None, None, :]
    rows.append(np.broadcast_to(r, weights.shape).ravel())
    cols.append(np.broadcast_to(c, weights.shape).ravel())
    vals.append(weights.ravel())


def _system(num_nodes: int, edges: np.ndarray, directions: np.ndarray, line_weights: np.ndarray,
            priors: PositionPriors, weights: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray]:
    """A and b of A t = b (module docstring), t flattened node-major (3n,)."""
    rows, cols, vals, _ = line_matrix_entries(edges, directions, line_weights)
    k = priors.nodes
    add_prior_entries(rows, cols, vals, k, weights)
    dim = 3 * num_nodes
    matrix = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(dim, dim))
    rhs = np.zeros(dim)
    np.add.at(rhs.reshape(-1, 3), k, np.einsum("kab,kb->ka", weights, priors.positions))
    return matrix, rhs


def _line_angles(edges: np.ndarray, directions: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Angle (rad) between each line and its current centres, sign ignored."""
    d = t[edges[:, 0]] - t[edges[:, 1]]
    norms = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    cos = np.abs(np.einsum("ma,ma->m", d, directions)) / norms
    return np.arccos(np.clip(cos, 0.0, 1.0))


def _procrustes(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The rotation R minimising |target - source R^T| (rows are points)."""
    u, _, vt = np.linalg.svd(target.T @ source)
    return u @ np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))]) @ vt


def _refine_rotation(edges: np.ndarray, directions: np.ndarray, t: np.ndarray,
                     weights: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Procrustes of the lines (signed as in t) onto the centres' differences."""
    d = t[edges[:, 0]] - t[edges[:, 1]]
    rotated = directions @ rotation.T
    signs = np.sign(np.einsum("ma,ma->m", d, rotated))
    signs[signs == 0] = 1.0
    norms = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    return _procrustes(signs[:, None] * directions * np.sqrt(weights)[:, None],
                       d / norms[:, None] * np.sqrt(weights)[:, None])


def locate_with_priors(
    num_nodes: int, edges: np.ndarray, directions: np.ndarray, priors: PositionPriors,
    options: PriorLocationOptions, *, rotation: np.ndarray | None = None,
    start: np.ndarray | None = None, start_inliers: np.ndarray | None = None,
) -> PriorLocationResult:
    """Metric centres from the lines (edges (m, 2) of nodes 0..n-1, unit directions (m, 3) in
    the rotations' frame) and the priors (module docstring).

    Parameters
    ----------
    rotation : ndarray
        R (3, 3), lines' frame to priors' frame (refined here); needed unless there are no
        lines. :func:`colmap_sdr.colmap.pose_priors.align_to_priors` finds it from the lines-only
        centres.
    start : ndarray, optional
        Centres (n, 3) in the priors' frame to take the first baselines from (the lines-only
        centres moved there); without them the first solve weighs every line alike.
    start_inliers : ndarray, optional
        Per prior (k,), False for those the start found far off: they begin at weight 0
        (unless most are, when the start is not to be trusted: a straight road's).

    Returns
    -------
    PriorLocationResult
        ``status`` SOLVED; MAX_ITERATIONS when the IRLS had not settled; NUMERICAL_ERROR when
        the lines and the priors left the centres undetermined (too few or coincident priors)
        or no frame rotation was found: ``locations`` is then NaN.
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    k = priors.num_priors
    if k == 0:
        return _failed(num_nodes, k, "no position prior")
    if rotation is None and edges.size:
        return _failed(num_nodes, k, "no rotation between the lines' frame and the priors' was "
                                     "given")
    state = _first_state(edges, k, rotation, start, start_inliers)
    base_weights = prior_weights(priors, options)
    sigma = math.radians(options.line_stddev_deg)
    active = np.ones(k, dtype=bool)
    rejected = np.zeros(k, dtype=bool)
    # Two passes: every prior (robust weights), then, once the outlier test has rejected
    # some, the kept ones alone, with the frame rotation and the baselines solved again, so
    # that nothing of the rejected priors is left in the estimate.
    for rejecting in (True, False):
        settled = _irls(state, num_nodes, edges, directions, priors, base_weights, active, sigma,
                        options)
        if settled is None:
            return _failed(num_nodes, k, "the lines and the priors leave the centres "
                           f"undetermined ({int(np.count_nonzero(active))} prior(s) in use)")
        residual = state.t[priors.nodes] - priors.positions
        distance = np.linalg.norm(residual, axis=1)
        if not rejecting:
            break
        rejected = _rejected(residual, distance, base_weights, options)
        if not np.any(rejected):
            break
        active = ~rejected
    status = Status.SOLVED if settled else Status.MAX_ITERATIONS
    logger.info("locations with priors: %d of %d prior(s) rejected, median residual %.3g m, "
                "after %d iteration(s): %s", int(np.count_nonzero(rejected)), k,
                float(np.median(distance[~rejected])) if np.any(~rejected) else math.nan,
                state.total, status.value)
    return PriorLocationResult(state.t, state.rotation, status, distance, rejected, state.total)


def _failed(num_nodes: int, num_priors: int, message: str) -> PriorLocationResult:
    """The NUMERICAL_ERROR result, centres NaN, with the reason logged."""
    logger.warning("locations with priors: %s", message)
    return PriorLocationResult(np.full((num_nodes, 3), np.nan), np.eye(3), Status.NUMERICAL_ERROR,
                               np.full(num_priors, np.nan), np.zeros(num_priors, dtype=bool), 0,
                               message)


@dataclass
class _IrlsState:
    """What the IRLS carries from one solve to the next: the frame rotation, the robust
    weights of the priors and of the lines, the baselines the line weights read, the centres
    (None before the first solve) and the number of solves."""

    rotation: np.ndarray
    omega_prior: np.ndarray
    omega_line: np.ndarray
    baselines: np.ndarray
    t: np.ndarray | None = None
    total: int = 0


def _first_state(edges: np.ndarray, num_priors: int, rotation: np.ndarray | None,
                 start: np.ndarray | None, start_inliers: np.ndarray | None) -> _IrlsState:
    """The IRLS's start: the given rotation, the start's baselines (unit ones without a start)
    and prior weights 0 for the start's outliers, unless most are (then 1 for all)."""
    rotation = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    inliers = (np.ones(num_priors, dtype=bool) if start_inliers is None
               else np.asarray(start_inliers, dtype=bool))
    omega_prior = inliers.astype(float) if inliers.mean() >= 0.5 else np.ones(num_priors)
    if start is not None:
        start = np.asarray(start, dtype=np.float64)
        baselines = np.linalg.norm(start[edges[:, 0]] - start[edges[:, 1]], axis=1)
    else:
        baselines = np.ones(edges.shape[0])
    return _IrlsState(rotation, omega_prior, np.ones(edges.shape[0]), baselines)


def _irls(state: _IrlsState, num_nodes: int, edges: np.ndarray, directions: np.ndarray,
          priors: PositionPriors, base_weights: np.ndarray, active: np.ndarray, sigma: float,
          options: PriorLocationOptions) -> bool | None:
    """One pass of the IRLS on the ``active`` priors, updating ``state``: True when the centres
    settled, False after max_iterations solves, None when A was singular."""
    for iterations in range(1, options.max_iterations + 1):
        state.total += 1
        rotated = directions @ state.rotation.T
        baselines = state.baselines
        floor = max(np.median(baselines) * 1e-2, 1e-9) if baselines.size else 1.0
        line_weights = state.omega_line / (sigma ** 2 * np.maximum(baselines, floor) ** 2)
        weights = (state.omega_prior * active)[:, None, None] * base_weights
        matrix, rhs = _system(num_nodes, edges, rotated, line_weights, priors, weights)
        solved = solve_nonsingular(matrix, rhs)
        if solved is None:
            return None
        new_t = solved.reshape(num_nodes, 3)
        change = (np.inf if state.t is None else np.abs(new_t - state.t).max()
                  / max(np.abs(new_t).max(), 1e-300))
        state.t = new_t
        _reweight(state, edges, directions, rotated, priors, base_weights, sigma, iterations,
                  options)
        if change < STOP_CHANGE and iterations > 1:
            return True
    return False


def _reweight(state: _IrlsState, edges: np.ndarray, directions: np.ndarray, rotated: np.ndarray,
              priors: PositionPriors, base_weights: np.ndarray, sigma: float, iterations: int,
              options: PriorLocationOptions) -> None:
    """After a solve: the new baselines, the frame rotation refined (in a pass's first
    ROTATION_REFINEMENTS solves) and, when robust, the Cauchy weights of the residuals."""
    t = state.t
    if edges.size:
        state.baselines = np.linalg.norm(t[edges[:, 0]] - t[edges[:, 1]], axis=1)
        if iterations <= ROTATION_REFINEMENTS:
            state.rotation = _refine_rotation(edges, directions, t, state.omega_line,
                                              state.rotation)
    if options.robust:
        residual = t[priors.nodes] - priors.positions
        mahalanobis = np.einsum("ka,kab,kb->k", residual, base_weights, residual)
        state.omega_prior = _cauchy(mahalanobis, PRIOR_CAUCHY_SCALE)
        if edges.size:
            # The lines as this solve read them, before the rotation's refinement.
            angles = _line_angles(edges, rotated, t) / sigma
            state.omega_line = _cauchy(angles ** 2, LINE_CAUCHY_SCALE)


def _rejected(residual: np.ndarray, distance: np.ndarray, base_weights: np.ndarray,
              options: PriorLocationOptions) -> np.ndarray:
    """The priors the outlier test rejects: squared Mahalanobis residual above
    max_prior_chi2, or (when set) farther than max_prior_error_m."""
    mahalanobis = np.einsum("ka,kab,kb->k", residual, base_weights, residual)
    rejected = mahalanobis > options.max_prior_chi2
    if options.max_prior_error_m:
        rejected |= distance > options.max_prior_error_m
    return rejected
