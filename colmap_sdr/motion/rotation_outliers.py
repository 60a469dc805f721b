"""The outlier-removing passes of the iterative eigenvector method (seed section 4.1).

The seed's rules ("mean_std", "fraction", "threshold") remove edges for good and keep the largest
component of what is left; on a graph whose relative rotations are all a few degrees off (dino)
"mean_std" keeps cutting the tail of the noise and the graph falls apart. The default rule,
"robust", re-reads every edge of the component at each pass against a threshold tied to a robust
noise estimate (median + k MAD of the residual angles, never below a floor), lets a pass remove
at most a fraction of the inliers (the worst first) and re-admit edges that fit again, and never
removes an edge of the minimum-residual spanning tree, so the graph stays connected; it stops
when the inlier set no longer changes. After the IRLS refinement (:mod:`.rotation_refine`),
:func:`final_inliers` judges every edge of the component against the same robust threshold.

The passes read a :class:`colmap_sdr.motion.rotations.RotationOptions` (``options`` below),
which :func:`colmap_sdr.motion.rotations.estimate_rotations` hands them; the conventions are
those of that module.
"""

from __future__ import annotations

import enum
import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..core.graph import induced_edge_mask, largest_connected_component, minimum_spanning_forest_edges
from ..core.so3 import angle_deg_from_chordal, chordal_from_angle_deg
from ..core.status import Status
from .evm import _chordal_errors, _local_edges, eigenvector_method
from .rotation_refine import robust_threshold_deg

logger = logging.getLogger(__name__)

__all__ = ["OutlierRule", "RotationIteration", "RotationStop", "final_inliers", "outlier_passes"]


# How an iteration of section 4.1 flags outlier edges from their consistency errors:
# "mean_std": error > mean + num_std * std ("significantly larger than the mean");
# "fraction": the outlier_fraction of edges with the largest errors;
# "threshold": error above max_consistency_error_deg;
# "robust" (the default): error > max(min_outlier_error_deg, median + num_mad * 1.4826 MAD),
# re-read on every edge at each pass, at most max_pass_removed_fraction of the inliers removed
# per pass, the minimum-residual spanning tree always kept.
OutlierRule = Literal["mean_std", "fraction", "threshold", "robust"]


class RotationStop(enum.Enum):
    """Why the outlier-removal iterations of section 4.1 stopped (beside the result's Status)."""

    # no edge flagged ("robust": the inlier set unchanged by a pass), or the consistency errors
    # settled (the seed's rules): SOLVED
    CONVERGED = "converged"
    MAX_ITERATIONS = "max_iterations"  # max_iterations EVM passes without settling
    MAX_REMOVED = "max_removed"  # removing more edges would exceed max_removed_fraction

    @property
    def status(self) -> Status:
        """The common status: SOLVED when converged, MAX_ITERATIONS when a budget ran out."""
        return Status.SOLVED if self is RotationStop.CONVERGED else Status.MAX_ITERATIONS


@dataclass(frozen=True)
class RotationIteration:
    """One EVM pass of section 4.1."""

    num_nodes: int  # nodes of G_R^k
    num_edges: int  # edges of G_R^k
    mean_error_deg: float  # mean consistency error of those edges against this pass's rotations
    num_flagged: int  # edges this pass flagged as outliers (removed unless the loop stopped)
    threshold_deg: float = float("nan")  # "robust" rule: this pass's outlier threshold
    num_readmitted: int = 0  # "robust" rule: outliers of earlier passes that fit again


def _flag_outliers(errors: np.ndarray, options) -> np.ndarray:
    """Boolean mask of the edges this iteration removes (section 4.1, three rules)."""
    if options.outlier_rule == "mean_std":
        flagged = errors > errors.mean() + options.num_std * errors.std()
    elif options.outlier_rule == "fraction":
        count = int(np.floor(options.outlier_fraction * errors.size))
        flagged = np.zeros(errors.size, dtype=bool)
        if count:
            flagged[np.argpartition(errors, errors.size - count)[errors.size - count:]] = True
    else:
        flagged = errors > chordal_from_angle_deg(options.max_consistency_error_deg)
    return flagged & (errors > chordal_from_angle_deg(options.min_outlier_error_deg))


def outlier_passes(
    nodes: np.ndarray, active: np.ndarray, edges: np.ndarray, relative: np.ndarray, options,
    budget: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[RotationIteration], RotationStop]:
    """The EVM passes of ``options.outlier_rule`` on the graph (nodes, edges[active]).

    Parameters
    ----------
    nodes : ndarray of int
        Sorted node ids of a connected component.
    active : ndarray of int
        Indices into ``edges`` of the component's edges.
    edges : ndarray of int64, shape (m, 2)
    relative : ndarray, shape (m, 3, 3)
        COLMAP's ``cam2_from_cam1`` rotation of each edge.
    options : RotationOptions
    budget : int
        At most this many of the m input edges may be left out in all.

    Returns
    -------
    tuple
        The final nodes, the inlier edges (indices into ``edges``), the local rotations
        (one per node, in an arbitrary gauge), the last pass's eigenvalues, the
        :class:`RotationIteration` history and the :class:`RotationStop`.
    """
    passes = _robust_passes if options.outlier_rule == "robust" else _seed_passes
    return passes(nodes, active, edges, relative, options, budget)


def _evm_pass(nodes, active, edges, relative, options):
    """One EVM on the graph (nodes, edges[active]): local rotations, eigenvalues, local edges."""
    local = _local_edges(nodes, edges[active])
    local_rotations, eigenvalues = eigenvector_method(
        nodes.size, local, relative[active], tolerance=options.eigen_tolerance
    )
    return local_rotations, eigenvalues, local


def _seed_passes(nodes, active, edges, relative, options, budget):
    """The seed's loop ("mean_std", "fraction", "threshold"): flagged edges go for good, and the
    largest connected component of what is left is the next graph G_R^{k+1}."""
    m = edges.shape[0]
    history: list[RotationIteration] = []
    stop = RotationStop.MAX_ITERATIONS
    previous_mean = None
    for iteration in range(options.max_iterations):
        local_rotations, eigenvalues, local = _evm_pass(nodes, active, edges, relative, options)
        errors = _chordal_errors(local_rotations, local, relative[active])
        mean = float(errors.mean())
        flagged = _flag_outliers(errors, options)
        history.append(RotationIteration(
            num_nodes=int(nodes.size), num_edges=int(active.size),
            mean_error_deg=float(angle_deg_from_chordal(np.array(mean))),
            num_flagged=int(flagged.sum()),
        ))
        logger.debug("rotations: pass %d, %d nodes, %d edges, %d flagged", iteration + 1,
                     nodes.size, active.size, flagged.sum())
        settled = previous_mean is not None and abs(previous_mean - mean) <= (
            options.settle_relative_tolerance * previous_mean
        )
        if not flagged.any() or settled:
            stop = RotationStop.CONVERGED
            break
        if iteration + 1 == options.max_iterations:
            break
        if m - active.size + int(flagged.sum()) > budget:
            stop = RotationStop.MAX_REMOVED
            break
        remaining = active[~flagged]
        if remaining.size == 0:
            stop = RotationStop.MAX_REMOVED
            break
        component = nodes[largest_connected_component(nodes.size, _local_edges(nodes, edges[remaining]))]
        previous_mean = mean
        nodes = component
        active = remaining[induced_edge_mask(edges[remaining], nodes)]
    return nodes, active, local_rotations, eigenvalues, history, stop


def _robust_passes(nodes, active, edges, relative, options, budget):
    """The "robust" loop: every edge of the component is re-read at each pass (an outlier of an
    earlier pass that fits again comes back), the threshold follows the noise of the current
    inliers, a pass removes at most max_pass_removed_fraction of them, and the spanning tree
    of least residuals is never cut, so the node set stays the whole component."""
    m = edges.shape[0]
    component = active
    local_all = _local_edges(nodes, edges[component])
    inlier = np.ones(component.size, dtype=bool)
    history: list[RotationIteration] = []
    stop = RotationStop.MAX_ITERATIONS
    for iteration in range(options.max_iterations):
        local_rotations, eigenvalues, _ = _evm_pass(nodes, component[inlier], edges, relative,
                                                    options)
        errors = angle_deg_from_chordal(_chordal_errors(local_rotations, local_all,
                                                        relative[component]))
        keep, threshold = _robust_update(errors, inlier, nodes.size, local_all, options)
        removed, readmitted = int(np.sum(inlier & ~keep)), int(np.sum(~inlier & keep))
        history.append(RotationIteration(
            num_nodes=int(nodes.size), num_edges=int(inlier.sum()),
            mean_error_deg=float(errors[inlier].mean()), num_flagged=removed,
            threshold_deg=threshold, num_readmitted=readmitted,
        ))
        logger.debug("rotations: pass %d, %d edges, threshold %.2f deg, %d out, %d back",
                     iteration + 1, inlier.sum(), threshold, removed, readmitted)
        if removed == 0 and readmitted == 0:
            stop = RotationStop.CONVERGED
            break
        if iteration + 1 == options.max_iterations:
            break
        if m - int(keep.sum()) > budget:
            stop = RotationStop.MAX_REMOVED
            break
        inlier = keep
    return nodes, component[inlier], local_rotations, eigenvalues, history, stop


def _robust_update(errors_deg, inlier, num_nodes, local_edges, options):
    """The "robust" rule's next inlier mask over the component's edges, and its threshold."""
    threshold = robust_threshold_deg(errors_deg[inlier], options.num_mad,
                                     options.min_outlier_error_deg)
    keep = errors_deg <= threshold
    # Least residuals first: the tree keeps the most trusted path to every camera.
    keep[minimum_spanning_forest_edges(num_nodes, local_edges, errors_deg)] = True
    leaving = np.flatnonzero(inlier & ~keep)
    cap = int(np.floor(options.max_pass_removed_fraction * inlier.sum()))
    if leaving.size > cap:
        # The worst `cap` go; the others stay for the next pass to judge on better rotations.
        keep[leaving[np.argsort(errors_deg[leaving])[: leaving.size - cap]]] = True
    return keep, threshold


def final_inliers(
    residuals_deg: np.ndarray, reference: np.ndarray, num_nodes: int, local_edges: np.ndarray,
    options, budget: int,
) -> tuple[np.ndarray, float]:
    """Inlier mask after the refinement: residual within the robust threshold of the EVM's
    inliers (``reference``), or on the least-residual spanning tree; within the removal
    budget (the smallest residuals of the rest are kept when it binds).

    Parameters
    ----------
    residuals_deg : ndarray, shape (m_c,)
        Residual angle of every edge of the component after the refinement.
    reference : ndarray of bool, shape (m_c,)
        The EVM passes' inliers, whose residuals set the threshold.
    num_nodes : int
        Nodes of the component.
    local_edges : ndarray of int, shape (m_c, 2)
        The component's edges, numbered 0 .. num_nodes - 1.
    options : RotationOptions
        ``num_mad`` and ``min_outlier_error_deg`` set the threshold.
    budget : int
        At most this many of the component's edges may be left out.

    Returns
    -------
    keep : ndarray of bool, shape (m_c,)
    threshold : float
        The robust threshold (degrees).
    """
    threshold = robust_threshold_deg(residuals_deg[reference], options.num_mad,
                                     options.min_outlier_error_deg)
    keep = residuals_deg <= threshold
    keep[minimum_spanning_forest_edges(num_nodes, local_edges, residuals_deg)] = True
    leaving = np.flatnonzero(~keep)
    if leaving.size > max(budget, 0):
        keep[leaving[np.argsort(residuals_deg[leaving])[: leaving.size - max(budget, 0)]]] = True
    return keep, threshold
