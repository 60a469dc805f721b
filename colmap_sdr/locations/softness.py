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

Measured on a 1000-frame synthetic street collection (issue 13): the 150 nodes above 10x the
median held every one of the 65 SDR centres more than 20 m off (the median error of the others
6.3 m), and the 40 lowest modes give the measure within 1 % for the median node.
"""

from __future__ import annotations

import numpy as np

from .ls import DENSE_MAX_DIM, centred_eigenpairs, centroid_basis, lift_translations
from .problem import LocationProblem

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
