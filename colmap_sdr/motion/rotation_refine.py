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

import enum
import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial.transform import Rotation

from ..core.options import Options, check_bool, check_enum, check_number, check_positive
from ..core.status import Status

logger = logging.getLogger(__name__)

# 1.4826 MAD estimates the standard deviation of a Gaussian; it scales the MAD into a noise
# level the num_mad multiple reads like a number of standard deviations.
_MAD_TO_SIGMA = 1.4826


class RobustLoss(enum.Enum):
    """Loss of the residual angle whose IRLS weights the refinement uses."""

    # rho(t) = t^2 / (t^2 + s^2): weight (s^2 / (t^2 + s^2))^2, redescending (an edge far
    # beyond the scale s has almost no say), the default of Chatterjee & Govindu and GLOMAP.
    GEMAN_MCCLURE = "geman_mcclure"
    # rho(t) = |t|^(1/2): weight (s / max(t, s_min))^(3/2), heavier tails than L1.
    L_HALF = "l_half"
    # rho(t) = t^2: plain least squares (no robustness; for comparison only).
    SQUARED = "squared"


@dataclass(kw_only=True)
class RotationRefineOptions(Options):
    """Options of the IRLS refinement after the iterative EVM."""

    # Run the refinement (False returns the EVM's rotations and inlier edges as they are).
    enabled: bool = True
    loss: RobustLoss = RobustLoss.GEMAN_MCCLURE
    # Scale s of the loss: residuals well below it weigh about 1. 5 degrees is the value
    # Chatterjee & Govindu's code and GLOMAP use; relative rotations of real pairs are off by a
    # few degrees, so a smaller scale would start treating the clean edges as outliers.
    loss_scale_deg: float = 5.0
    # L_HALF: residuals below this angle weigh as this angle does (its weight has a pole at 0).
    min_residual_deg: float = 0.01
    max_iterations: int = 100
    # Converged when no rotation moves by more than this angle in one iteration.
    step_tolerance_deg: float = 1e-4

    def __post_init__(self) -> None:
        check_bool(self, "enabled")
        check_enum(self, "loss", RobustLoss, values=False)
        check_positive(self, "loss_scale_deg", "min_residual_deg", "step_tolerance_deg")
        check_number(self, "max_iterations", low=1, integer=True)


@dataclass(frozen=True)
class RefineResult:
    """Rotations after IRLS, with how the iterations ended."""

    rotations: np.ndarray  # (k, 3, 3) cam_from_world, same gauge as the start
    residuals_deg: np.ndarray  # (m,) residual angle of every edge at the end
    weights: np.ndarray  # (m,) IRLS weight of every edge at the last iteration
    iterations: int
    status: Status  # SOLVED when the step fell below step_tolerance_deg
    last_step_deg: float  # largest rotation update of the last iteration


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
    return Rotation.from_matrix(error).as_rotvec()


def _weights(angles_deg: np.ndarray, options: RotationRefineOptions) -> np.ndarray:
    scale = options.loss_scale_deg
    if options.loss is RobustLoss.GEMAN_MCCLURE:
        return (scale**2 / (angles_deg**2 + scale**2)) ** 2
    if options.loss is RobustLoss.L_HALF:
        return (scale / np.maximum(angles_deg, options.min_residual_deg)) ** 1.5
    return np.ones_like(angles_deg)


def _jacobian(rotations: np.ndarray, edges: np.ndarray, num_nodes: int) -> sp.csr_matrix:
    """(3m x 3n) matrix of ``r_e ~ x_j - R_j R_i^T x_i`` for every edge e = (i, j)."""
    m = edges.shape[0]
    i, j = edges[:, 0], edges[:, 1]
    adjoint = rotations[j] @ np.swapaxes(rotations[i], 1, 2)
    a, b = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    row_block = 3 * np.arange(m)[:, None, None] + a
    rows = np.concatenate([(3 * np.arange(m)[:, None] + np.arange(3)).ravel(), row_block.ravel()])
    cols = np.concatenate([(3 * j[:, None] + np.arange(3)).ravel(),
                           (3 * i[:, None, None] + b).ravel()])
    values = np.concatenate([np.ones(3 * m), -adjoint.ravel()])
    return sp.csr_matrix((values, (rows, cols)), shape=(3 * m, 3 * num_nodes))


def refine_rotations(
    rotations: np.ndarray,
    edges: np.ndarray,
    relative_rotations: np.ndarray,
    options: RotationRefineOptions | None = None,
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
    options : RotationRefineOptions, optional

    Returns
    -------
    RefineResult
    """
    options = options or RotationRefineOptions()
    current = np.array(rotations, dtype=np.float64)
    n = current.shape[0]
    edges = np.asarray(edges, dtype=np.int64)
    anchor = int(np.argmax(np.bincount(edges.ravel(), minlength=n)))
    free = np.setdiff1d(np.arange(3 * n), 3 * anchor + np.arange(3))
    status, step_deg, iteration = Status.MAX_ITERATIONS, np.inf, 0
    for iteration in range(1, options.max_iterations + 1):
        residual = residual_vectors(current, edges, relative_rotations)
        weights = _weights(np.degrees(np.linalg.norm(residual, axis=1)), options)
        jacobian = _jacobian(current, edges, n)[:, free]
        weighted = jacobian.T.multiply(np.repeat(weights, 3)[None, :]).tocsr()
        normal = (weighted @ jacobian).tocsc()
        # A tiny ridge keeps the system positive definite when the weights of the edges into a
        # node all vanish numerically (Geman-McClure far beyond its scale).
        normal = normal + sp.identity(normal.shape[0], format="csc") * 1e-12 * normal.diagonal().max()
        step = np.zeros(3 * n)
        step[free] = spla.spsolve(normal, weighted @ residual.ravel())
        if not np.all(np.isfinite(step)):
            status = Status.NUMERICAL_ERROR
            break
        step = step.reshape(n, 3)
        current = Rotation.from_rotvec(step).as_matrix() @ current
        step_deg = float(np.degrees(np.linalg.norm(step, axis=1).max()))
        logger.debug("rotation IRLS: iteration %d, largest step %.2e deg", iteration, step_deg)
        if step_deg < options.step_tolerance_deg:
            status = Status.SOLVED
            break
    residual = residual_vectors(current, edges, relative_rotations)
    angles = np.degrees(np.linalg.norm(residual, axis=1))
    return RefineResult(
        rotations=current,
        residuals_deg=angles,
        weights=_weights(angles, options),
        iterations=iteration,
        status=status,
        last_step_deg=step_deg,
    )
