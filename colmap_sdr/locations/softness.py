"""Which cameras the lines place only loosely: the soft modes of the location Laplacian.

A parallel rigid graph fixes every centre up to one similarity in exact arithmetic (section
2.1), but rigidity is a generic, combinatorial property. A chain of nearly collinear cameras
(a street walked sideways, a dead end, a branch attached through one such chain) is rigid only
through the lines' small deviations from the chain's axis: moving its cameras along the axis
changes sum ||P_ij (t_i - t_j)||^2 = t^T L t (2.4) very little. The SDR (2.6) then places them
almost anywhere along the chain, folded or stretched, and bundle adjustment cannot undo a fold.
Registering such cameras by resection from the points of a well-placed model instead is what
COLMAP's incremental mapper does for every camera.

The measure is, for node i, ``sum_k ||v_k[i]||^2 / lambda_k`` over the smallest eigenpairs
(lambda_k, v_k) of L on the centred subspace after the first (the LS solution (2.2), the scale
direction): the diagonal block trace of the pseudo-inverse of L with the gauge (translations
and scale) removed, truncated to the soft end of the spectrum where it is dominated. Up to the
squared line noise it is the variance of the LS centre of node i. Only its ratio to the median
over the nodes is used, so the scale of L and of the noise drop out.

Measured on a 1000-frame synthetic street collection: the 150 nodes above 10x the
median held every one of the 65 SDR centres more than 20 m off (the median error of the others
6.3 m), and the 40 lowest modes give the measure within 1 % for the median node.
"""

from __future__ import annotations

import logging

import numpy as np

from .ls import DENSE_MAX_DIM, centred_eigenpairs, centroid_basis, lift_translations
from ..motion.rigidity import maximal_rigid_components
from .problem import LocationProblem

logger = logging.getLogger(__name__)

__all__ = ["line_softness"]

# Soft modes of L used for the measure (after the scale direction).
NUM_SOFT_MODES = 40


def line_softness(
    edges: np.ndarray, directions: np.ndarray, num_nodes: int, num_modes: int = NUM_SOFT_MODES
) -> np.ndarray:
    """How loosely the lines fix each centre: ``sum_k ||v_k[i]||^2 / lambda_k`` over the
    ``num_modes`` lowest modes of L beyond translations and scale (module docstring).

    Parameters
    ----------
    edges : ndarray, shape (m, 2)
        A connected graph on ``num_nodes`` nodes.
    directions : ndarray, shape (m, d)
    num_nodes : int
    num_modes : int
        Lowest non-gauge modes used (all of them when the problem is smaller).

    Returns
    -------
    ndarray, shape (num_nodes,)
        Non-negative; ``inf`` for a node that moves freely (a zero eigenvalue beyond the
        gauge: the graph is not parallel rigid).
    """
    problem = LocationProblem(edges, directions, num_nodes)
    n, d = problem.num_nodes, problem.dim
    lap = problem.laplacian()
    keep = min(num_modes + 1, n * d - d)  # the centred subspace has n d - d dimensions
    if keep < 2:
        return np.zeros(n)
    if n * d <= DENSE_MAX_DIM:
        # The translations lifted to the top of the spectrum (as in ls.solve_ls).
        values, modes = np.linalg.eigh(lift_translations(lap.toarray(), centroid_basis(n, d)))
        values, modes = values[:keep], modes[:, :keep]
    else:
        # The scale direction and the soft modes above it.
        values, modes = centred_eigenpairs(lap, n, d, num_modes + 1)
    values, modes = values[1:], modes[:, 1:]  # the first is the LS solution: scale
    weights = (modes.reshape(n, d, -1) ** 2).sum(axis=1)  # (n, modes)
    scale = max(float(np.abs(values).max()), 1e-300)
    inverse = np.where(values > 1e-12 * scale, 1.0 / np.maximum(values, 1e-300), np.inf)
    # A weight of 0 under a free mode (inverse inf) is a node that mode does not move: it
    # contributes 0, not the nan of 0 * inf.
    with np.errstate(invalid="ignore"):
        contributions = np.where(weights > 1e-12, weights * inverse[None, :], 0.0)
    return contributions.sum(axis=1)


def firm_nodes(edges: np.ndarray, directions: np.ndarray, num_nodes: int, *, ratio_max: float,
               max_fraction: float, min_size: int) -> np.ndarray:
    """The cameras of a rigid model that its lines fix firmly, as a mask: all of them, or the
    largest parallel rigid component left after removing those whose
    :func:`~colmap_sdr.locations.softness.line_softness` exceeds ``ratio_max``
    times the median (resection registers them from the points after bundle adjustment).

    Nothing is removed when the rule is off (0), when more than ``max_fraction``
    of the cameras are loose (the whole model is soft, as on a straight road: the centres are
    solved again from the points instead), or when the rigid rest has fewer than
    ``min_size`` cameras.
    """
    firm = np.ones(num_nodes, dtype=bool)
    if ratio_max <= 0 or num_nodes < 2 * min_size:
        return firm
    softness = line_softness(edges, directions, num_nodes)
    loose = softness > ratio_max * np.median(softness)
    if not loose.any():
        return firm
    if loose.mean() > max_fraction:
        logger.info("a %d-camera model: %d cameras loosely fixed by the lines, more than %.0f %%; "
                    "all kept", num_nodes, loose.sum(), 100 * max_fraction)
        return firm
    rest = edges[~loose[edges].any(axis=1)]
    components = maximal_rigid_components(num_nodes, rest)
    if not components or components[0].size < min_size:
        return firm
    firm[:] = False
    firm[components[0]] = True
    logger.info("a %d-camera model: %d cameras loosely fixed by the lines (above %gx the median "
                "softness), %d more outside the rigid rest; left to resection", num_nodes,
                loose.sum(), ratio_max, num_nodes - firm.sum() - loose.sum())
    return firm
