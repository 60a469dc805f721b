"""Robust refinement of camera rotations: IRLS on the relative-rotation residuals.

After the iterative eigenvector method of seed section 4.1 (:mod:`colmap_sdr.motion.rotations`)
the rotations are refined as in Chatterjee & Govindu, "Robust relative rotation averaging"
(TPAMI 2018), the IRLS step GLOMAP runs too: each iteration linearises the residual of every
edge in the tangent space of SO(3) and solves one sparse weighted least-squares problem for an
update of all rotations, the weights coming from a robust loss of the residual angles.

Linearisation. With ``R_i`` the ``cam_from_world`` rotations and COLMAP's relative rotation
``R_rel ~ R_j R_i^T`` of edge (i, j), the residual is ``r = log(R_rel (R_j R_i^T)^T)`` (a
rotation vector in camera j's frame). Perturbing ``R_i <- exp([x_i]) R_i`` gives, to first
order, ``r ~ x_j - M x_i`` with ``M = R_j R_i^T`` (the adjoint of SO(3) is the rotation itself).
One node is held fixed, the gauge the relative rotations leave free.

The module also holds the robust noise threshold used by the EVM's outlier passes and by the
final inlier classification, so both read the same rule.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from ..core.options import Options, check_bool, check_number, check_positive, coerce_options
from ..core.status import Status

logger = logging.getLogger(__name__)

# 1.4826 MAD estimates the standard deviation of a Gaussian; it scales the MAD into a noise
# level the num_mad multiple reads like a number of standard deviations.
_MAD_TO_SIGMA = 1.4826


# Loss of the residual angle whose IRLS weights the refinement uses:
# "geman_mcclure": rho(t) = t^2 / (t^2 + s^2), weight (s^2 / (t^2 + s^2))^2, redescending (an
# edge far beyond the scale s has almost no say), the default of Chatterjee & Govindu and GLOMAP;
# "l_half": rho(t) = |t|^(1/2), weight (s / max(t, s_min))^(3/2), heavier tails than L1;
# "squared": rho(t) = t^2, plain least squares (no robustness; for comparison only).
RobustLoss = Literal["geman_mcclure", "l_half", "squared"]


@dataclass(kw_only=True)
class RotationRefineOptions(Options):
    """Options of the IRLS refinement after the iterative EVM."""

    # Run the refinement (False returns the EVM's rotations and inlier edges as they are).
    enabled: bool = True
    loss: RobustLoss = "geman_mcclure"
    # Scale s of the loss (residuals well below it weigh about 1), fixed; None ties it to the
    # noise: noise_scale_multiple times the noise level read off the starting residuals of
    # the EVM's inlier edges (below). A fixed scale near the noise level down-weights the
    # clean tail (5 degrees, GLOMAP's value, raised the error of a 5-degree-noise synthetic
    # graph from 1.47 to 1.95 degrees after the EVM).
    loss_scale_deg: float | None = None
    # With loss_scale_deg None: s = this multiple of the per-axis noise level sigma, estimated
    # as median residual angle / 1.538 (the median of the angle of an isotropic Gaussian
    # rotation vector with per-axis deviation sigma); about Tukey's 95 %-efficiency constant.
    noise_scale_multiple: float = 4.0
    # ... and never below this angle, so a nearly exact start still has a working loss.
    min_loss_scale_deg: float = 0.5
    # L_HALF: residuals below this angle weigh as this angle does (its weight has a pole at 0).
    min_residual_deg: float = 0.01
    max_iterations: int = 100
    # Converged when the root mean square of the cameras' update angles of one iteration is
    # below this angle (Theia and GLOMAP test an average step of 1e-3 rad, 0.057 deg; a few
    # cameras far off the others keep moving by tenths of a degree for dozens of iterations
    # on a noisy graph, which a maximum would wait for). A test relative to the noise (1e-3
    # of the loss scale, 0.0065 deg on dino, reached after 45 iterations) left dino's median
    # rotation error as it was but moved a camera on 9 pairs by 8 deg, and the positioning
    # from the points then took 5.0 s instead of 2.4 s and ended 1.84 mm off instead of 1.53.
    step_tolerance_deg: float = 1e-3

    def __post_init__(self) -> None:
        check_bool(self, "enabled")
        check_number(self, "loss_scale_deg", low=0, low_open=True, optional=True)
        check_positive(self, "noise_scale_multiple", "min_loss_scale_deg", "min_residual_deg",
                       "step_tolerance_deg")
        check_number(self, "max_iterations", low=1, integer=True)


@dataclass(frozen=True)
class RefineResult:
    """Rotations after IRLS, with how the iterations ended."""

    rotations: np.ndarray  # (k, 3, 3) cam_from_world, same gauge as the start
    residuals_deg: np.ndarray  # (m,) residual angle of every edge at the end
    weights: np.ndarray  # (m,) IRLS weight of every edge at the last iteration
    iterations: int
    status: Status  # SOLVED when the step fell below step_tolerance_deg
    last_step_deg: float  # root mean square of the cameras' update angles, last iteration
    loss_scale_deg: float  # the loss scale s used


def robust_threshold_deg(errors_deg: np.ndarray, num_mad: float, floor_deg: float) -> float:
    """Outlier threshold ``max(floor, median + num_mad * 1.4826 * MAD)`` of residual angles.

    The median and the MAD ignore a minority of outliers, so the threshold follows the noise of
    the clean edges: a noisy but outlier-poor graph gets a wide threshold, and the floor keeps a
    nearly exact graph from having its clean tail cut.

    Parameters
    ----------
    errors_deg : ndarray, shape (m,)
        Residual angles in degrees.
    num_mad : float
        Multiple of the MAD-based noise level above the median.
    floor_deg : float
        Smallest threshold returned.

    Returns
    -------
    float
        Threshold in degrees.
    """
    errors_deg = np.asarray(errors_deg, dtype=np.float64)
    if errors_deg.size == 0:
        return float(floor_deg)
    median = float(np.median(errors_deg))
    mad = float(np.median(np.abs(errors_deg - median)))
    return max(float(floor_deg), median + num_mad * _MAD_TO_SIGMA * mad)


def residual_vectors(rotations: np.ndarray, edges: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Rotation vectors (radians) of ``R_rel (R_j R_i^T)^T`` per edge, shape (m, 3)."""
    # R_rel (R_j R_i^T)^T = R_rel R_i R_j^T
    error = relative @ rotations[edges[:, 0]] @ np.swapaxes(rotations[edges[:, 1]], 1, 2)
    # The logarithm from the skew part (sin(theta) times the axis) and the trace (cos(theta)):
    # atan2 keeps small angles accurate; near 180 degrees the axis is poor, but an edge that far
    # off weighs nothing under a robust loss. Five times faster than scipy's Rotation here.
    skew = 0.5 * np.stack([error[:, 2, 1] - error[:, 1, 2], error[:, 0, 2] - error[:, 2, 0],
                           error[:, 1, 0] - error[:, 0, 1]], axis=1)
    sine = np.linalg.norm(skew, axis=1)
    cosine = 0.5 * (np.trace(error, axis1=1, axis2=2) - 1.0)
    angle = np.arctan2(sine, cosine)
    factor = np.where(sine > 1e-12, angle / np.maximum(sine, 1e-300), 1.0)
    return skew * factor[:, None]


# Median of the norm of a 3D Gaussian vector with unit per-axis deviation (chi with 3 degrees
# of freedom): the angle of a rotation vector of per-axis noise sigma has median 1.538 sigma.
_CHI3_MEDIAN = 1.5382


def loss_scale_deg(residuals_deg: np.ndarray, options: RotationRefineOptions) -> float:
    """The loss scale s: the fixed ``options.loss_scale_deg``, or one tied to the noise.

    Parameters
    ----------
    residuals_deg : ndarray
        Residual angles of edges believed clean (the EVM's inliers), in degrees.
    options : RotationRefineOptions

    Returns
    -------
    float
        ``loss_scale_deg`` when set, else ``max(min_loss_scale_deg, noise_scale_multiple *
        median(residuals_deg) / 1.538)``.
    """
    if options.loss_scale_deg is not None:
        return float(options.loss_scale_deg)
    sigma = float(np.median(residuals_deg)) / _CHI3_MEDIAN if np.size(residuals_deg) else 0.0
    return max(options.min_loss_scale_deg, options.noise_scale_multiple * sigma)


def _weights(angles_deg: np.ndarray, options: RotationRefineOptions, scale: float) -> np.ndarray:
    """IRLS weight rho'(t) / t of each residual angle, normalised to 1 at t = 0 (GM)."""
    if options.loss == "geman_mcclure":
        return (scale**2 / (angles_deg**2 + scale**2)) ** 2
    if options.loss == "l_half":
        return (scale / np.maximum(angles_deg, options.min_residual_deg)) ** 1.5
    return np.ones_like(angles_deg)


class _NormalEquations:
    """The normal equations of the weighted step, on the sparsity pattern of one graph.

    ``argmin_x sum_e w_e ||x_j - M_e x_i - r_e||^2`` with ``x_anchor = 0`` and ``M_e = R_j R_i^T``:
    edge e = (i, j) adds ``w I`` to the diagonal blocks of i and j (``M^T M = I``), ``-w M^T``
    to block (i, j), ``-w M`` to block (j, i), and ``-w M^T r`` and ``w r`` to the right-hand
    side. The pattern depends on the edges only, so it is laid out once: each IRLS iteration
    gathers its new values into the CSR arrays (sorting the triplets every iteration cost
    as much as the solve on dino). The system is solved by conjugate gradients: on a densely
    matched scene a sparse LU fills in (dino: 0.1 s a solve), while CG with the diagonal
    preconditioner (the diagonal blocks are multiples of I: the weighted degrees) needs a few
    dozen sparse products.
    """

    def __init__(self, num_nodes: int, edges: np.ndarray, anchor: int) -> None:
        self.num_nodes, self.edges, self.anchor = num_nodes, edges, anchor
        size = 3 * num_nodes
        i, j = edges[:, 0], edges[:, 1]
        a, b = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        rows = np.concatenate([(3 * i[:, None, None] + a).ravel(),
                               (3 * j[:, None, None] + a).ravel(), np.arange(size)])
        cols = np.concatenate([(3 * j[:, None, None] + b).ravel(),
                               (3 * i[:, None, None] + b).ravel(), np.arange(size)])
        # The gauge: the anchor's rows and columns become those of the identity, its step 0.
        off_diagonal = rows.size - size
        kept = np.flatnonzero(((rows // 3 != anchor) & (cols // 3 != anchor))
                              | (np.arange(rows.size) >= off_diagonal))
        order = kept[np.lexsort((cols[kept], rows[kept]))]
        self._gather = order  # CSR position -> index into [block (i, j), block (j, i), diagonal]
        self._indices = cols[order].astype(np.int32)
        self._indptr = np.concatenate(
            [[0], np.cumsum(np.bincount(rows[order], minlength=size))]).astype(np.int32)
        self._previous = np.zeros(size)

    def solve(self, rotations: np.ndarray, weights: np.ndarray,
              residual: np.ndarray) -> np.ndarray:
        """The step ``x`` (shape (n, 3)) for these rotations, weights and residuals."""
        n, edges, anchor = self.num_nodes, self.edges, self.anchor
        i, j = edges[:, 0], edges[:, 1]
        adjoint = rotations[j] @ np.swapaxes(rotations[i], 1, 2)
        block_ij = -weights[:, None, None] * np.swapaxes(adjoint, 1, 2)
        degree = np.bincount(edges.ravel(), weights=np.repeat(weights, 2), minlength=n)
        rhs = np.zeros((n, 3))
        weighted = weights[:, None] * residual
        for axis in range(3):
            rhs[:, axis] += np.bincount(j, weights=weighted[:, axis], minlength=n)
            rhs[:, axis] -= np.bincount(
                i, weights=np.einsum("ek,ek->e", adjoint[:, :, axis], weighted), minlength=n)
        degree[anchor] = 1.0
        rhs[anchor] = 0.0
        # A tiny ridge keeps the system positive definite when every edge into a node weighs
        # numerically nothing (Geman-McClure far beyond its scale).
        diagonal = np.repeat(degree + 1e-12 * degree.max(), 3)
        values = np.concatenate([block_ij.ravel(), np.swapaxes(block_ij, 1, 2).ravel(),
                                 diagonal])
        size = 3 * n
        normal = sp.csr_matrix((values[self._gather], self._indices, self._indptr),
                               shape=(size, size))
        preconditioner = sp.diags(1.0 / diagonal)
        # The step needs no more digits than the IRLS weights it comes from; the last step is
        # a good start (the steps of a slowly converging IRLS point the same way).
        solution, info = spla.cg(normal, rhs.ravel(), x0=self._previous, rtol=1e-6,
                                 atol=0.0, maxiter=10 * size, M=preconditioner)
        if info != 0:
            # CG did not reach the tolerance (a very ill-conditioned graph): solve it exactly.
            solution = spla.spsolve(normal.tocsc(), rhs.ravel())
        self._previous = solution
        return solution.reshape(n, 3)


def refine_rotations(
    rotations: np.ndarray,
    edges: np.ndarray,
    relative_rotations: np.ndarray,
    options: RotationRefineOptions | Mapping[str, Any] | None = None,
    *,
    reference: np.ndarray | None = None,
) -> RefineResult:
    """IRLS refinement of rotations on a connected graph (Chatterjee & Govindu's IRLS step).

    Each iteration computes the residual angle of every edge, its weight under
    ``options.loss``, and the update minimising ``sum_e w_e ||x_j - R_j R_i^T x_i - r_e||^2``
    with the node of largest degree held fixed, then applies ``R_i <- exp([x_i]) R_i``.

    Parameters
    ----------
    rotations : ndarray, shape (n, 3, 3)
        Starting ``cam_from_world`` rotations (e.g. the EVM's), all finite.
    edges : ndarray of int, shape (m, 2)
        Edges of a connected graph on the nodes 0 .. n - 1.
    relative_rotations : ndarray, shape (m, 3, 3)
        COLMAP's ``cam2_from_cam1`` rotation ``R_j R_i^T`` of each edge.
    options : RotationRefineOptions or dict, optional
    reference : ndarray of bool, shape (m,), optional
        Edges believed clean (the EVM's inliers), whose starting residuals set the loss scale
        when ``options.loss_scale_deg`` is None; default all edges.

    Returns
    -------
    RefineResult
    """
    options = coerce_options(options, RotationRefineOptions)
    current = np.array(rotations, dtype=np.float64)
    n = current.shape[0]
    edges = np.asarray(edges, dtype=np.int64)
    anchor = int(np.argmax(np.bincount(edges.ravel(), minlength=n)))
    normal = _NormalEquations(n, edges, anchor)
    start = np.degrees(np.linalg.norm(residual_vectors(current, edges, relative_rotations), axis=1))
    scale = loss_scale_deg(start if reference is None else start[reference], options)
    status, step_deg, iteration = Status.MAX_ITERATIONS, np.inf, 0
    for iteration in range(1, options.max_iterations + 1):
        residual = residual_vectors(current, edges, relative_rotations)
        weights = _weights(np.degrees(np.linalg.norm(residual, axis=1)), options, scale)
        step = normal.solve(current, weights, residual)
        if not np.all(np.isfinite(step)):
            status = Status.NUMERICAL_ERROR
            break
        current = Rotation.from_rotvec(step).as_matrix() @ current
        angles = np.degrees(np.linalg.norm(step, axis=1))
        step_deg = float(np.sqrt(np.mean(angles**2)))
        logger.debug("rotation IRLS: iteration %d, step rms %.2e deg, max %.2e deg", iteration,
                     step_deg, angles.max())
        if step_deg < options.step_tolerance_deg:
            status = Status.SOLVED
            break
    residual = residual_vectors(current, edges, relative_rotations)
    angles = np.degrees(np.linalg.norm(residual, axis=1))
    return RefineResult(
        rotations=current,
        residuals_deg=angles,
        weights=_weights(angles, options, scale),
        iterations=iteration,
        status=status,
        last_step_deg=step_deg,
        loss_scale_deg=scale,
    )
