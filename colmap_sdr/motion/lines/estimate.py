"""The pairwise line stage (seed section 4.2, Table 1 steps 6 and 7): options, result, and
:func:`estimate_lines`, which fits each edge's plane, flags the degenerate edges and orients the
lines by cheirality."""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ...core.options import Options, check_number, check_positive, coerce_options
from ...core.status import Status
from ...core.view_graph import ViewGraph
from .reaper import PlaneFit, pca_planes, s_reaper_clarabel, s_reaper_irls
from .samples import SubspaceSamples, check_edge_indices, check_rotations, subspace_samples
from .segments import segment_ids, segment_median, segment_scatter, segment_sum

logger = logging.getLogger(__name__)


# How the 2D subspace of each edge's samples is fitted: "irls", S-REAPER (4.4) by batched IRLS;
# "clarabel", S-REAPER (4.4) by an interior-point conic solver; "pca", the least-squares
# subspace, not robust.
LineSolver = Literal["irls", "clarabel", "pca"]


@dataclass(kw_only=True)
class LineOptions(Options):
    """Options of the pairwise line stage (seed section 4.2, Table 1 steps 6 and 7)."""

    solver: LineSolver = "irls"
    """Subspace estimator: "irls" (S-REAPER, fast), "clarabel" (S-REAPER, exact) or "pca"."""
    min_samples: int = 8
    """Edges with fewer inlier correspondences are flagged degenerate."""
    max_samples: int = 500
    """At most this many correspondences per edge, evenly spaced through its inliers (0: all).
    The fit's cost grows with the samples; hundreds fix a plane well (BENCHMARKS.md,
    "Measurements behind the defaults")."""
    min_parallax_deg: float = 1.0
    """Edges whose median angle between the two world rays of a correspondence is below this are
    flagged degenerate: nearly pure rotation, so the epipolar planes are noise."""
    inlier_angle_deg: float = 2.0
    """A sample within this angle of the fitted plane counts as an inlier of it."""
    min_inlier_fraction: float = 0.5
    """Edges where fewer samples than this fraction fit the plane have no clear 2D subspace."""
    min_plane_spread_deg: float = 1.0
    """Edges whose inlier samples fan out less than this within the plane (all epipolar planes
    nearly the same) leave the plane's rotation about that one direction undetermined."""
    irls_delta: float = 1e-10
    """Floor on sample residuals in the IRLS weights 1 / max(delta, r) (Lerman et al.'s delta);
    the IRLS minimises (4.4a) with residuals below delta smoothed quadratically."""
    irls_tolerance: float = 1e-8
    """IRLS stops on an edge when its objective decreases by less than this fraction."""
    irls_max_iterations: int = 2000
    """Cap on IRLS iterations per edge; the IRLS converges linearly, and a few well-fitted edges
    of real data need several hundred iterations to meet the tolerance."""
    irls_batch_samples: int = 1 << 21
    """Padded samples per IRLS batch (24 bytes each, a few copies held): bounds memory."""
    clarabel_tolerance: float = 1e-9
    """Clarabel's gap and feasibility tolerances."""
    chunk_samples: int = 1 << 20
    """Correspondences taken through the whole stage together (about 300 bytes each)."""

    def __post_init__(self) -> None:
        check_number(self, "min_samples", low=2, integer=True)
        check_number(self, "max_samples", low=0, integer=True)
        if 0 < self.max_samples < self.min_samples:
            raise ValueError(f"max_samples={self.max_samples} but expected 0 or at least "
                             f"min_samples={self.min_samples}")
        check_number(self, "min_parallax_deg", "min_plane_spread_deg", low=0, high=90,
                     high_open=True)
        check_number(self, "inlier_angle_deg", low=0, high=90, low_open=True, high_open=True)
        check_number(self, "min_inlier_fraction", low=0, high=1)
        check_positive(self, "irls_delta", "clarabel_tolerance")
        check_number(self, "irls_tolerance", low=0)
        check_number(self, "irls_max_iterations", "irls_batch_samples", "chunk_samples", low=1,
                     integer=True)


@dataclass(frozen=True)
class LineResult:
    """Pairwise lines Gamma_ij of the seed's (2.6) for a set of view-graph edges.

    Entry ``e`` refers to view-graph edge ``edge_indices[e]`` between nodes ``edges[e]``.
    """

    edge_indices: np.ndarray  # (m,) int64 rows of ViewGraph.edges
    edges: np.ndarray  # (m, 2) int64 node pairs (i, j)
    directions: np.ndarray  # (m, 3) unit vector along c_i - c_j; NaN if fewer than 2 samples
    residuals: np.ndarray  # (m,) mean distance |d . nu_k| of the unit samples to the plane
    objectives: np.ndarray  # (m,) (4.4a) at the solver's Q* (PCA: at its projector)
    degenerate: np.ndarray  # (m,) bool, too few samples, pure rotation or no clear plane
    num_samples: np.ndarray  # (m,) int64 inlier correspondences used
    median_parallax_deg: np.ndarray  # (m,) median angle between the two rays of a sample
    inlier_fraction: np.ndarray  # (m,) share of samples within inlier_angle_deg of the plane
    plane_spread_deg: np.ndarray  # (m,) arctan sqrt(l2 / l1) of the inlier scatter: fan in plane
    iterations: np.ndarray  # (m,) int64 solver iterations per edge
    solver: LineSolver
    # SOLVED: every fitted edge converged; MAX_ITERATIONS: some fits hit their iteration cap;
    # NUMERICAL_ERROR: Clarabel reported a numerical failure on some edge.
    status: Status
    seconds: float

    @property
    def line_projectors(self) -> np.ndarray:
        """Gamma_ij = d d^T = I - (q1 q1^T + q2 q2^T) of section 4.2, shape (m, 3, 3)."""
        return self.directions[:, :, None] * self.directions[:, None, :]


def _fit_planes(samples: np.ndarray, offsets: np.ndarray, options: LineOptions) -> PlaneFit:
    if options.solver == "irls":
        return s_reaper_irls(
            samples,
            offsets,
            delta=options.irls_delta,
            tolerance=options.irls_tolerance,
            max_iterations=options.irls_max_iterations,
            batch_samples=options.irls_batch_samples,
        )
    if options.solver == "clarabel":
        return s_reaper_clarabel(samples, offsets, tolerance=options.clarabel_tolerance)
    return pca_planes(samples, offsets)


def _orient_by_cheirality(
    normals: np.ndarray, subspace: SubspaceSamples, offsets: np.ndarray, inlier: np.ndarray
) -> np.ndarray:
    """Sign each normal so that it points along c_i - c_j.

    With g = c_i - c_j and n_k = a_k x b_k, the point c_i + s a_k = c_j + u b_k has
    s ~ -(g x b_k) . n_k and u ~ -(g x a_k) . n_k up to one positive factor; the sign of g for
    which most inlier correspondences have s, u > 0 (in front of both cameras) is kept.
    """
    seg = segment_ids(offsets)
    g = normals[seg]
    n = subspace.samples
    s = -np.einsum("ki,ki->k", np.cross(g, subspace.rays2), n)
    u = -np.einsum("ki,ki->k", np.cross(g, subspace.rays1), n)
    votes = segment_sum((np.sign(s) + np.sign(u)) * inlier, offsets)
    return np.where(votes[:, None] < 0, -normals, normals)


def _edge_chunks(counts: np.ndarray, chunk_samples: int) -> list[np.ndarray]:
    """Consecutive runs of edges holding about ``chunk_samples`` correspondences each."""
    if counts.size == 0:
        return []
    chunk_of_edge = (np.cumsum(counts) - counts) // chunk_samples
    bounds = np.flatnonzero(np.diff(chunk_of_edge)) + 1
    return np.split(np.arange(counts.size), bounds)


def _lines_of_edges(
    view_graph: ViewGraph, rotations: np.ndarray, selected: np.ndarray, options: LineOptions
) -> dict[str, np.ndarray]:
    """Fit, diagnose and orient the lines of some edges; the per-edge arrays of LineResult."""
    subspace = subspace_samples(view_graph, rotations, selected, max_per_edge=options.max_samples)
    offsets = subspace.offsets
    counts = np.diff(offsets)
    m = counts.shape[0]

    # Fit only edges with at least two samples (the seed's m_ij >= 2); the others get NaN.
    fitted = counts >= 2
    keep_rows = np.repeat(fitted, counts)
    fit_offsets = np.concatenate([[0], np.cumsum(counts[fitted])]).astype(np.int64)
    fit = _fit_planes(subspace.samples[keep_rows], fit_offsets, options)
    normals = np.full((m, 3), np.nan)
    normals[fitted] = fit.normals
    objectives = np.full(m, np.nan)
    objectives[fitted] = fit.objectives
    iterations = np.zeros(m, dtype=np.int64)
    iterations[fitted] = fit.iterations

    # Distances of the unit samples to each fitted plane (zero samples carry no information).
    seg = segment_ids(offsets)
    distance = np.abs(np.einsum("ki,ki->k", subspace.samples, np.nan_to_num(normals)[seg]))
    informative = np.einsum("ki,ki->k", subspace.samples, subspace.samples) > 0
    inlier = informative & (distance < np.sin(np.radians(options.inlier_angle_deg)))
    with np.errstate(invalid="ignore", divide="ignore"):
        residuals = segment_sum(distance, offsets) / counts
        inlier_fraction = segment_sum(inlier.astype(np.float64), offsets) / counts
    residuals[~fitted] = np.nan
    inlier_fraction[~fitted] = 0.0

    # In-plane fan of the inliers: sqrt(lambda_2 / lambda_1) of their scatter is the tangent of
    # their RMS angular spread about the dominant direction.
    eigenvalues = np.linalg.eigvalsh(segment_scatter(subspace.samples, offsets, inlier))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(eigenvalues[:, 2] > 0, eigenvalues[:, 1] / eigenvalues[:, 2], 0.0)

    directions = normals.copy()
    directions[fitted] = _orient_by_cheirality(normals, subspace, offsets, inlier)[fitted]
    return {
        "directions": directions,
        "residuals": residuals,
        "objectives": objectives,
        "median_parallax_deg": segment_median(subspace.parallax_deg, offsets),
        "inlier_fraction": inlier_fraction,
        "plane_spread_deg": np.degrees(np.arctan(np.sqrt(np.clip(ratio, 0.0, None)))),
        "iterations": iterations,
        "converged": fit.converged,
        "failed": fit.failed,
    }


def estimate_lines(
    view_graph: ViewGraph,
    rotations: np.ndarray,
    options: LineOptions | Mapping[str, Any] | None = None,
    *,
    edge_indices: np.ndarray | None = None,
) -> LineResult:
    """Pairwise lines through the camera centres of each edge (seed section 4.2, Table 1 6-7).

    Parameters
    ----------
    view_graph : ViewGraph
        Edges with their normalised inlier correspondences.
    rotations : ndarray, shape (n, 3, 3)
        COLMAP ``cam_from_world`` rotation estimates of every node (e.g. from the robust rotation
        stage); rows of nodes without a selected edge are not read and may be NaN.
    options : LineOptions or dict, optional
        Solver and degeneracy thresholds.
    edge_indices : ndarray of int, optional
        Rows of ``view_graph.edges`` to estimate, e.g. the inlier edges of the rotation stage
        (default: all edges).

    Returns
    -------
    LineResult
        One unit direction along ``c_i - c_j`` per selected edge with its diagnostics. Edges
        flagged ``degenerate`` should not be passed on to the location solver.

    Examples
    --------
    >>> result = estimate_lines(view_graph, rotation_result.rotations,
    ...                         edge_indices=rotation_result.inlier_edges)  # doctest: +SKIP
    >>> lines = result.line_projectors[~result.degenerate]  # doctest: +SKIP
    """
    options = coerce_options(options, LineOptions)
    start = time.perf_counter()
    selected = check_edge_indices(edge_indices, view_graph.num_edges)
    rotations = check_rotations(
        rotations, view_graph.num_nodes, np.unique(view_graph.edges[selected])
    )
    counts = np.diff(view_graph.points_offsets)[selected]
    if options.max_samples:
        counts = np.minimum(counts, options.max_samples)
    # The whole stage chunk by chunk, so that the per-sample temporaries stay bounded.
    chunks = _edge_chunks(counts, options.chunk_samples) or [np.arange(0)]
    parts = [_lines_of_edges(view_graph, rotations, selected[chunk], options) for chunk in chunks]
    fields = {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    degenerate = _degenerate(counts, fields, options)
    status = _fit_status(fields)
    seconds = time.perf_counter() - start
    _log_outcome(status, fields, counts, degenerate, options, seconds)
    return LineResult(
        edge_indices=selected,
        edges=view_graph.edges[selected],
        directions=fields["directions"],
        residuals=fields["residuals"],
        objectives=fields["objectives"],
        degenerate=degenerate,
        num_samples=counts.astype(np.int64),
        median_parallax_deg=fields["median_parallax_deg"],
        inlier_fraction=fields["inlier_fraction"],
        plane_spread_deg=fields["plane_spread_deg"],
        iterations=fields["iterations"],
        solver=options.solver,
        status=status,
        seconds=seconds,
    )


def _degenerate(counts: np.ndarray, fields: dict[str, np.ndarray], options: LineOptions) -> np.ndarray:
    """The edges whose line the location stage should not read: too few samples, too little
    parallax, no clear plane or too narrow a fan in it, or no direction at all."""
    return (
        (counts < options.min_samples)
        | (counts < 2)
        | ~(fields["median_parallax_deg"] >= options.min_parallax_deg)
        | (fields["inlier_fraction"] < options.min_inlier_fraction)
        | (fields["plane_spread_deg"] < options.min_plane_spread_deg)
        | ~np.all(np.isfinite(fields["directions"]), axis=1)
    )


def _fit_status(fields: dict[str, np.ndarray]) -> Status:
    """NUMERICAL_ERROR if a fit failed, MAX_ITERATIONS if one hit its cap, else SOLVED."""
    if np.any(fields["failed"]):
        return Status.NUMERICAL_ERROR
    if not np.all(fields["converged"]):
        return Status.MAX_ITERATIONS
    return Status.SOLVED


def _log_outcome(status: Status, fields: dict[str, np.ndarray], counts: np.ndarray,
                 degenerate: np.ndarray, options: LineOptions, seconds: float) -> None:
    """Warn about the fits that did not converge; the summary line."""
    if status is not Status.SOLVED:
        logger.warning(
            "lines: %s on %d of %d edges (solver %s)",
            status.value,
            int(np.count_nonzero(~fields["converged"])),
            int(np.count_nonzero(counts >= 2)),
            options.solver,
        )
    logger.info(
        "lines (%s): %d edges, %d degenerate ... done in %.2f s",
        options.solver,
        counts.shape[0],
        int(degenerate.sum()),
        seconds,
    )
