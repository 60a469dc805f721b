"""Robust camera rotations from relative rotations: the iterative eigenvector method (seed section 4.1).

Conventions. COLMAP stores, for a verified pair (i, j) with image i as camera 1, the relative
pose ``cam2_from_cam1``: ``X_j = R_rel X_i + t``. With ``R_i`` the ``cam_from_world`` rotation of
camera i (what this module returns), ``R_rel = R_j R_i^T``. The seed writes its rotations as
camera-to-world, ``S_i = R_i^T`` (its ``P_i = S_i^T (P - t_i)``, section 4), and its relative
rotation as ``R_ij = S_i^T S_j = R_i R_j^T``. So the seed's ``R_ij`` of edge (i, j) is the
transpose of COLMAP's ``cam2_from_cam1`` rotation, and its consistency error
``||S_i^T S_j - R_ij||_F`` equals ``||R_j R_i^T - R_rel||_F`` (the Frobenius norm is invariant
under transposition), which is what this module computes.

The eigenvector method (EVM, the seed's reference [3]): the 3n x 3n matrix ``H`` with blocks
``H_ij = R_rel^T`` and ``H_ji = R_rel`` on the edges satisfies ``H X = D X`` for the stacked
rotations ``X = [R_1; ...; R_n]`` and the block degree matrix ``D`` when the measurements are
exact, so the three leading eigenvectors of ``D^-1/2 H D^-1/2`` span ``D^1/2 X`` up to a global
3x3 orthogonal factor (the gauge). Each 3x3 block, projected onto SO(3), gives a rotation.

Outliers. The passes and their rules live in :mod:`.rotation_outliers`: by default
the "robust" rule re-reads every edge of the component at each pass against a robust noise
threshold and keeps the graph connected. The IRLS refinement of
:mod:`colmap_sdr.motion.rotation_refine` (Geman-McClure by default) then polishes the rotations
on all edges of the component, and the edges whose final residual exceeds the same robust
threshold are the outliers.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..core.graph import (
    induced_edge_mask, largest_connected_component, number_array, validate_edges,
)
from ..core.options import Options, check_number, check_positive, coerce_options
from ..core.so3 import aligned_rotation_errors_deg, project_to_so3, rotation_angles_deg
from ..core.status import Status
from .evm import _local_edges, eigenvector_method
from .rotation_outliers import (
    OutlierRule,
    RotationIteration,
    RotationStop,
    final_inliers,
    outlier_passes,
)
from .rotation_refine import RefineResult, RobustLoss, RotationRefineOptions, refine_rotations

logger = logging.getLogger(__name__)

# The SO(3) helpers live in core.so3 and the pass records in rotation_outliers; both
# stay importable from here.
__all__ = [
    "OutlierRule",
    "RobustLoss",
    "RotationRefineOptions",
    "RotationIteration",
    "RotationOptions",
    "RotationResult",
    "RotationStop",
    "aligned_rotation_errors_deg",
    "eigenvector_method",
    "estimate_rotations",
    "project_to_so3",
    "rotation_angles_deg",
]


@dataclass(kw_only=True)
class RotationOptions(Options):
    """Options of the iterative EVM of seed section 4.1 and of its robust refinement."""

    # Rule that flags outlier edges at each iteration.
    outlier_rule: OutlierRule = "robust"
    # k of the "robust" rule and of the final inlier test after the refinement: residual angles
    # above median + k * 1.4826 MAD (and above min_outlier_error_deg) are outliers.
    num_mad: float = 3.0
    # "robust" rule: one pass removes at most this fraction of the current inlier edges (the
    # largest residuals first), so one pass on a badly started EVM cannot shred the graph.
    max_pass_removed_fraction: float = 0.1
    # k of the "mean_std" rule: edges with error > mean + k * std are outliers.
    num_std: float = 2.0
    # Fraction of the current edges removed per iteration by the "fraction" rule.
    outlier_fraction: float = 0.1
    # "threshold" rule: edges whose rotation disagrees by more than this angle are outliers.
    max_consistency_error_deg: float = 5.0
    # Edges that agree within this angle are never flagged: without a floor the "mean_std" and
    # "fraction" rules keep cutting the tail of a clean error distribution (the "robust" rule's
    # threshold and the final inlier test never go below it either).
    min_outlier_error_deg: float = 2.0
    # Maximum number of EVM passes (1 gives the single-pass EVM of the seed's reference [3]).
    max_iterations: int = 20
    # The seed's rules: stop when the mean consistency error changes by less than this
    # fraction between passes (the "robust" rule stops when its inlier set no longer changes).
    settle_relative_tolerance: float = 0.01
    # Never remove more than this fraction of the input edges in total.
    max_removed_fraction: float = 0.5
    # Relative tolerance of the sparse eigensolver.
    eigen_tolerance: float = 1e-10
    # IRLS refinement after the EVM passes (refine.enabled=False skips it).
    refine: RotationRefineOptions = field(default_factory=RotationRefineOptions)

    def __post_init__(self) -> None:
        # A member, not its value string: from_dict converts TOML strings by the type hint.
        check_positive(self, "num_std", "num_mad", "max_consistency_error_deg", "eigen_tolerance")
        check_number(self, "max_pass_removed_fraction", low=0, high=1, low_open=True)
        check_number(self, "outlier_fraction", low=0, high=1, low_open=True, high_open=True)
        check_number(self, "max_removed_fraction", low=0, high=1, high_open=True)
        check_number(self, "min_outlier_error_deg", "settle_relative_tolerance", low=0)
        check_number(self, "max_iterations", low=1, integer=True)


@dataclass(frozen=True)
class RotationResult:
    """Camera rotations (``cam_from_world``) with the graph they were estimated on."""

    rotations: np.ndarray  # (n, 3, 3); world frame = first kept camera; NaN outside kept_nodes
    kept_nodes: np.ndarray  # (n_kept,) int64, sorted node ids of the final graph
    # (m_kept,) int64, indices into the input edges judged inliers: after the refinement those
    # whose final residual is within the robust threshold (plus a spanning tree), else the
    # graph the final EVM pass used (when the loop stops because the errors settled, that
    # pass's flagged edges are still in it)
    inlier_edges: np.ndarray
    consistency_errors_deg: np.ndarray  # (m,) angle of R_j R_i^T R_rel^T; NaN if a node was dropped
    # SOLVED when the EVM loop converged and the refinement (if run) converged; else
    # MAX_ITERATIONS (a budget stopped one of them) or NUMERICAL_ERROR (the refinement broke)
    status: Status
    stop_reason: RotationStop  # why the EVM loop stopped: which budget, or CONVERGED
    iterations: int  # EVM passes run
    history: tuple[RotationIteration, ...]
    eigenvalues: np.ndarray  # (4,) leading eigenvalues of D^-1/2 H D^-1/2 at the last pass
    seconds: float
    refine_iterations: int = 0  # IRLS iterations (0: refinement off)
    refine_status: Status | None = None  # None when the refinement is off
    inlier_threshold_deg: float = float("nan")  # final robust threshold (refinement on)

    @property
    def spectral_gap(self) -> float:
        """Gap between the third and fourth eigenvalue: near 0 means an ill-posed synchronization."""
        return float(self.eigenvalues[2] - self.eigenvalues[3])


def estimate_rotations(
    num_nodes: int,
    edges: np.ndarray,
    relative_rotations: np.ndarray,
    options: RotationOptions | Mapping[str, Any] | None = None,
) -> RotationResult:
    """Camera rotations by the iterative, outlier-removing eigenvector method (seed section 4.1).

    Starting from the largest connected component of the input graph, each iteration runs the
    EVM, computes the consistency errors ``||R_j R_i^T - R_rel||_F`` (the seed's
    ``||R_i^T R_j - R_ij||_F``, see the module docstring), removes the edges the outlier rule
    flags and keeps the largest connected component of what remains, until no edge is flagged,
    the mean error settles, or the iteration or removal budget runs out (Table 1, steps 4-5).

    Parameters
    ----------
    num_nodes : int
        Number of cameras n.
    edges : array_like of int, shape (m, 2)
        Edge (i, j) says image i is COLMAP's camera 1 of the pair.
    relative_rotations : array_like, shape (m, 3, 3)
        COLMAP's ``cam2_from_cam1`` rotation of each edge, ``R_j R_i^T``.
    options : RotationOptions or dict, optional

    Returns
    -------
    RotationResult
        ``rotations`` (n, 3, 3) ``cam_from_world`` in the frame of the first kept camera
        (whose rotation is the identity), NaN outside ``kept_nodes``; ``inlier_edges`` are the
        edges of the final graph.

    Raises
    ------
    ValueError
        Malformed edges or relative rotations.

    Examples
    --------
    >>> import numpy as np
    >>> from scipy.spatial.transform import Rotation
    >>> truth = Rotation.random(4, random_state=0).as_matrix()
    >>> edges = np.array([[0, 1], [1, 2], [2, 3], [0, 3], [0, 2]])
    >>> relative = truth[edges[:, 1]] @ truth[edges[:, 0]].transpose(0, 2, 1)
    >>> result = estimate_rotations(4, edges, relative)
    >>> bool(result.consistency_errors_deg.max() < 1e-6)
    True
    """
    options = coerce_options(options, RotationOptions)
    start_time = time.perf_counter()
    edges, num_nodes = validate_edges(edges, num_nodes)
    m = edges.shape[0]
    relative = _checked_relative_rotations(relative_rotations, m)
    nodes = largest_connected_component(num_nodes, edges)
    active = np.flatnonzero(induced_edge_mask(edges, nodes, num_nodes))
    budget = int(np.floor(options.max_removed_fraction * m))
    nodes, active, local_rotations, eigenvalues, history, stop = outlier_passes(
        nodes, active, edges, relative, options, budget
    )
    local_rotations, active, refined, threshold = _refine(
        num_nodes, nodes, active, local_rotations, edges, relative, options, budget
    )
    rotations, consistency = _in_world_frame(num_nodes, nodes, local_rotations, edges, relative)
    seconds = time.perf_counter() - start_time
    _log_outcome(stop, history, refined, options, nodes, num_nodes, active, m, seconds)
    return RotationResult(
        rotations=rotations,
        kept_nodes=nodes.astype(np.int64),
        inlier_edges=np.sort(active).astype(np.int64),
        consistency_errors_deg=consistency,
        status=stop.status if refined is None or refined.status is Status.SOLVED
        else refined.status,
        stop_reason=stop,
        iterations=len(history),
        history=tuple(history),
        eigenvalues=np.asarray(eigenvalues, dtype=np.float64),
        seconds=seconds,
        refine_iterations=0 if refined is None else refined.iterations,
        refine_status=None if refined is None else refined.status,
        inlier_threshold_deg=threshold,
    )


def _checked_relative_rotations(relative_rotations: np.ndarray, num_edges: int) -> np.ndarray:
    """The relative rotations as float64 (m, 3, 3); ValueError unless each is a finite rotation."""
    relative = number_array(relative_rotations, "relative_rotations",
                            "an (m, 3, 3) array of numbers")
    if relative.shape != (num_edges, 3, 3):
        raise ValueError(f"relative_rotations.shape={relative.shape} but expected ({num_edges}, 3, 3)")
    if not np.all(np.isfinite(relative)):
        raise ValueError("relative_rotations holds non-finite values")
    orthogonality = np.abs(relative @ np.swapaxes(relative, 1, 2) - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((orthogonality > 1e-6) | (np.linalg.det(relative) < 0))
    if bad.size:
        raise ValueError(f"relative_rotations[{bad[0]}] is not a rotation matrix")
    return relative


def _refine(
    num_nodes: int, nodes: np.ndarray, active: np.ndarray, local_rotations: np.ndarray,
    edges: np.ndarray, relative: np.ndarray, options: RotationOptions, budget: int,
) -> tuple[np.ndarray, np.ndarray, RefineResult | None, float]:
    """The IRLS refinement on every edge of the kept nodes, then the final inlier test.

    Returns the refined local rotations, the inlier edges (indices into ``edges``), the
    refinement's result and the final robust threshold (degrees); with the refinement off,
    the passes' rotations and inliers, None and NaN.
    """
    if not options.refine.enabled:
        return local_rotations, active, None, float("nan")
    m = edges.shape[0]
    # Every edge of the kept nodes takes part: the robust loss, not the EVM's cut, decides
    # how much an edge counts, and an edge the passes removed may fit the refined rotations.
    component = np.flatnonzero(induced_edge_mask(edges, nodes, num_nodes))
    reference = np.isin(component, active)
    refined = refine_rotations(local_rotations, _local_edges(nodes, edges[component]),
                               relative[component], options.refine, reference=reference)
    keep, threshold = final_inliers(refined.residuals_deg, reference,
                                    nodes.size, _local_edges(nodes, edges[component]),
                                    options, budget - (m - component.size))
    return refined.rotations, component[keep], refined, threshold


def _in_world_frame(
    num_nodes: int, nodes: np.ndarray, local_rotations: np.ndarray, edges: np.ndarray,
    relative: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """The rotations (n, 3, 3) in the first kept camera's frame, NaN outside ``nodes``, and
    the consistency error (degrees) of every edge between kept nodes (NaN elsewhere)."""
    rotations = np.full((num_nodes, 3, 3), np.nan)
    # Fix the gauge (the EVM leaves a global rotation free, and an arbitrary one, since the
    # leading eigenspace is degenerate): the world frame is the first kept camera's frame.
    rotations[nodes] = local_rotations @ local_rotations[0].T
    consistency = np.full(edges.shape[0], np.nan)
    inside = induced_edge_mask(edges, nodes, num_nodes)
    predicted = rotations[edges[inside, 1]] @ np.swapaxes(rotations[edges[inside, 0]], 1, 2)
    consistency[inside] = rotation_angles_deg(predicted, relative[inside])
    return rotations, consistency


def _log_outcome(stop: RotationStop, history: list[RotationIteration],
                 refined: RefineResult | None, options: RotationOptions, nodes: np.ndarray,
                 num_nodes: int, inliers: np.ndarray, num_edges: int, seconds: float) -> None:
    """Warn when a budget stopped the passes or the refinement; the summary line."""
    if stop is not RotationStop.CONVERGED and options.max_iterations > 1:
        logger.warning("rotations: stopped with status %s after %d passes", stop.name, len(history))
    if refined is not None and refined.status is not Status.SOLVED:
        logger.warning("rotations: refinement ended with status %s after %d iterations",
                       refined.status.name, refined.iterations)
    logger.info("rotations: %d of %d nodes, %d of %d edges kept ... done in %.2f s",
                nodes.size, num_nodes, inliers.size, num_edges, seconds)
