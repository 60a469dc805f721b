"""Pairwise lines from epipolar constraints and robust subspace estimation (seed section 4.2).

For an edge (i, j) with rotation estimates, every inlier correspondence gives a unit vector
nu_ij^k (4.3b) normal to its epipolar plane. All epipolar planes of the pair contain the baseline,
so in the noiseless case the nu_ij^k span a 2D subspace whose normal is the line Gamma_ij through
the camera centres (4.3a). The seed fits that subspace by S-REAPER (4.4), a convex relaxation of
least absolute deviations that ignores outlying samples, where PCA (least squares) does not.

Conventions. The seed's R_i is camera-to-world and t_i the camera centre; COLMAP's
``cam_from_world`` rotation is its transpose, so the world-frame viewing ray of a normalised
image point p is ``rotations[i].T @ [p, 1]``. The direction returned per edge is a unit vector
along ``c_i - c_j`` (world camera centres, ``c = -R^T t`` in COLMAP terms), oriented by
cheirality: the 3D points the correspondences triangulate to lie in front of both cameras.

Solvers of (4.4):

- ``"irls"`` (default): the iteratively reweighted least squares of Lerman, McCoy, Tropp & Zhang
  ("Robust computation of linear models by convex relaxation", FoCM 2015), batched over edges.
  In R^3 with a 2D subspace its weighted step has a closed form, I - P = adj(C) / tr adj(C), so
  an iteration is a few array products, no eigendecomposition.
- ``"clarabel"``: (4.4) exactly, as a conic program (two 3x3 PSD cones, a trace equality and one
  second-order cone per sample); the reference optimum, one edge at a time.
- ``"pca"``: the least-squares plane of the samples, the seed's simple baseline (Figure 6).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from enum import Enum

import clarabel
import numpy as np
import scipy.sparse as sp

from ..core.status import Status
from ..core.view_graph import ViewGraph

logger = logging.getLogger(__name__)

# Upper triangle of a symmetric 3x3 matrix, column by column: Clarabel's PSDTriangleConeT order.
_TRIU_ROWS = np.array([0, 0, 1, 0, 1, 2])
_TRIU_COLS = np.array([0, 1, 1, 2, 2, 2])
_TRIU_SCALE = np.where(_TRIU_ROWS == _TRIU_COLS, 1.0, np.sqrt(2.0))

# Samples whose world rays are gathered at once when computing (4.3b); bounds the temporaries.
_RAY_CHUNK_SAMPLES = 1 << 18


class LineSolver(str, Enum):
    """How the 2D subspace of each edge's samples is fitted."""

    IRLS = "irls"  # S-REAPER (4.4) by batched IRLS
    CLARABEL = "clarabel"  # S-REAPER (4.4) by an interior-point conic solver
    PCA = "pca"  # least-squares subspace, not robust


@dataclass(kw_only=True)
class LineOptions:
    """Options of the pairwise line stage (seed section 4.2, Table 1 steps 6 and 7)."""

    solver: LineSolver | str = LineSolver.IRLS
    """Subspace estimator: "irls" (S-REAPER, fast), "clarabel" (S-REAPER, exact) or "pca"."""
    min_samples: int = 8
    """Edges with fewer inlier correspondences are flagged degenerate."""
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
        try:
            self.solver = LineSolver(self.solver)
        except ValueError:
            choices = [s.value for s in LineSolver]
            raise ValueError(f"solver={self.solver!r} but expected one of {choices}") from None
        if int(self.min_samples) != self.min_samples or self.min_samples < 2:
            raise ValueError(f"min_samples={self.min_samples!r} but expected an integer >= 2")
        for name in ("min_parallax_deg", "min_plane_spread_deg"):
            value = getattr(self, name)
            if not 0.0 <= value < 90.0:
                raise ValueError(f"{name}={value!r} but expected a value in [0, 90)")
        if not 0.0 < self.inlier_angle_deg < 90.0:
            raise ValueError(f"inlier_angle_deg={self.inlier_angle_deg!r} but expected (0, 90)")
        if not 0.0 <= self.min_inlier_fraction <= 1.0:
            raise ValueError(
                f"min_inlier_fraction={self.min_inlier_fraction!r} but expected [0, 1]"
            )
        _check_solver_settings(
            self.irls_delta, self.irls_tolerance, self.irls_max_iterations, self.irls_batch_samples
        )
        if int(self.chunk_samples) != self.chunk_samples or self.chunk_samples < 1:
            raise ValueError(f"chunk_samples={self.chunk_samples!r} but expected an integer >= 1")
        if not self.clarabel_tolerance > 0.0:
            raise ValueError(f"clarabel_tolerance={self.clarabel_tolerance!r} but expected > 0")


@dataclass(frozen=True)
class SubspaceSamples:
    """The samples nu_ij^k of (4.3b) for a set of edges, flat with CSR offsets.

    Rows ``offsets[e]:offsets[e + 1]`` belong to edge ``e``. ``rays1`` and ``rays2`` are the unit
    world-frame viewing rays R_i [q_i; 1] and R_j [q_j; 1] of each correspondence (seed notation),
    ``samples`` their normalised cross product, zero where the rays are parallel (Theta[0] = 0).
    """

    samples: np.ndarray  # (K, 3) unit vectors (or zero), nu_ij^k of (4.3b)
    offsets: np.ndarray  # (m + 1,) int64
    rays1: np.ndarray  # (K, 3) unit world rays from camera i
    rays2: np.ndarray  # (K, 3) unit world rays from camera j
    parallax_deg: np.ndarray  # (K,) angle between rays1 and rays2

    def __post_init__(self) -> None:
        _check_segments(self.samples, self.offsets, min_count=0)
        k = self.samples.shape[0]
        for name, shape in (("rays1", (k, 3)), ("rays2", (k, 3)), ("parallax_deg", (k,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name}.shape={getattr(self, name).shape} but expected {shape}")


@dataclass(frozen=True)
class PlaneFit:
    """A fitted 2D subspace per edge: the solver's Q* of (4.4) and its normal."""

    projectors: np.ndarray  # (m, 3, 3) Q*: 0 <= Q <= I, tr Q = 2 (the projector for PCA)
    normals: np.ndarray  # (m, 3) unit eigenvector of the smallest eigenvalue of Q*
    objectives: np.ndarray  # (m,) (4.4a) at Q*: sum_k ||nu_k - Q* nu_k||
    iterations: np.ndarray  # (m,) int64 solver iterations (0 for PCA)
    converged: np.ndarray  # (m,) bool
    failed: np.ndarray  # (m,) bool, the solver reported a numerical failure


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


def _check_solver_settings(
    delta: float, tolerance: float, max_iterations: int, batch_samples: int
) -> None:
    if not delta > 0.0:
        raise ValueError(f"irls_delta={delta!r} but expected > 0")
    if not tolerance >= 0.0:
        raise ValueError(f"irls_tolerance={tolerance!r} but expected >= 0")
    if int(max_iterations) != max_iterations or max_iterations < 1:
        raise ValueError(f"irls_max_iterations={max_iterations!r} but expected an integer >= 1")
    if int(batch_samples) != batch_samples or batch_samples < 1:
        raise ValueError(f"irls_batch_samples={batch_samples!r} but expected an integer >= 1")


def _check_segments(samples: np.ndarray, offsets: np.ndarray, *, min_count: int) -> np.ndarray:
    """Validate flat samples with CSR offsets; return the per-segment counts."""
    if samples.ndim != 2 or samples.shape[1] != 3:
        raise ValueError(f"samples.shape={samples.shape} but expected (K, 3)")
    if offsets.ndim != 1 or offsets.shape[0] < 1:
        raise ValueError(f"offsets.shape={offsets.shape} but expected (m + 1,)")
    if not np.issubdtype(offsets.dtype, np.integer):
        raise ValueError(f"offsets must be integers, got dtype {offsets.dtype}")
    if offsets[0] != 0 or offsets[-1] != samples.shape[0]:
        raise ValueError(
            f"offsets run from {offsets[0]} to {offsets[-1]} but expected 0 to {samples.shape[0]}"
        )
    counts = np.diff(offsets)
    if np.any(counts < min_count):
        bad = int(np.flatnonzero(counts < min_count)[0])
        raise ValueError(f"segment {bad} has {counts[bad]} samples but at least {min_count} needed")
    if not np.all(np.isfinite(samples)):
        raise ValueError("samples holds non-finite values")
    return counts


def _segment_ids(offsets: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))


def _segment_sum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-segment sums of a (K,) or (K, c) array over contiguous segments; empty ones are 0."""
    counts = np.diff(offsets)
    if values.shape[0] == 0:
        return np.zeros((counts.shape[0],) + values.shape[1:])
    # reduceat returns values[start] for an empty segment (and cannot start past the end).
    sums = np.add.reduceat(values, np.minimum(offsets[:-1], values.shape[0] - 1), axis=0)
    sums[counts == 0] = 0.0
    return sums


def _segment_median(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-segment medians of a finite (K,) array; NaN for empty segments."""
    counts = np.diff(offsets)
    out = np.full(counts.shape[0], np.nan)
    if values.shape[0] == 0:
        return out
    # One sort on segment + (value scaled into [0, 0.5]) orders by segment, then by value.
    low, span = values.min(), np.ptp(values)
    key = _segment_ids(offsets) + 0.5 * (values - low) / (span if span > 0 else 1.0)
    ordered = values[np.argsort(key)]
    full = counts > 0
    lo = offsets[:-1][full] + (counts[full] - 1) // 2
    hi = offsets[:-1][full] + counts[full] // 2
    out[full] = 0.5 * (ordered[lo] + ordered[hi])
    return out


def _segment_scatter(
    samples: np.ndarray, offsets: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Per-segment sum_k w_k nu_k nu_k^T, shape (m, 3, 3)."""
    columns = np.ascontiguousarray(samples.T)
    weighted = columns if weights is None else columns * weights[None, :]
    products = np.empty((6, samples.shape[0]))
    for col, (r, c) in enumerate(zip(_TRIU_ROWS, _TRIU_COLS)):
        np.multiply(weighted[r], columns[c], out=products[col])
    return _from_triu(_segment_sum(products.T, offsets), np.ones(6))


def _from_triu(upper: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Symmetric (m, 3, 3) matrices from (m, 6) upper-triangle entries divided by ``scale``."""
    out = np.empty((upper.shape[0], 3, 3))
    values = upper / scale
    out[:, _TRIU_ROWS, _TRIU_COLS] = values
    out[:, _TRIU_COLS, _TRIU_ROWS] = values
    return out


def _smallest_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of each symmetric 3x3 matrix."""
    _, vectors = np.linalg.eigh(matrices)
    return vectors[:, :, 0]


def _objectives(
    samples: np.ndarray, offsets: np.ndarray, projectors: np.ndarray
) -> np.ndarray:
    """(4.4a) per segment: sum_k ||(I - Q) nu_k||."""
    complement = np.eye(3) - projectors
    seg = _segment_ids(offsets)
    residual = np.einsum("kij,kj->ki", complement[seg], samples)
    return _segment_sum(np.linalg.norm(residual, axis=1), offsets)


def _check_rotations(rotations: np.ndarray, num_nodes: int, nodes: np.ndarray) -> np.ndarray:
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.shape != (num_nodes, 3, 3):
        raise ValueError(f"rotations.shape={rotations.shape} but expected ({num_nodes}, 3, 3)")
    used = rotations[nodes]
    if not np.all(np.isfinite(used)):
        bad = nodes[np.flatnonzero(~np.isfinite(used).all(axis=(1, 2)))[0]]
        raise ValueError(f"rotations[{bad}] is not finite but node {bad} has an edge to fit")
    error = np.linalg.norm(
        np.einsum("nji,njk->nik", used, used) - np.eye(3), axis=(1, 2)
    ) + np.abs(np.linalg.det(used) - 1.0)
    if np.any(error > 1e-6):
        bad = nodes[int(np.argmax(error))]
        raise ValueError(f"rotations[{bad}] is not a rotation matrix (R^T R != I or det != 1)")
    return rotations


def _check_edge_indices(edge_indices: np.ndarray | None, num_edges: int) -> np.ndarray:
    if edge_indices is None:
        return np.arange(num_edges, dtype=np.int64)
    arr = np.asarray(edge_indices)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"edge_indices must be a 1D integer array, got {arr.shape} {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= num_edges):
        raise ValueError(f"edge_indices must index edges 0..{num_edges - 1}")
    if np.unique(arr).size != arr.size:
        raise ValueError("edge_indices lists an edge more than once")
    return arr.astype(np.int64)


def _world_rays(points: np.ndarray, rotations: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Unit world-frame rays R^T [p, 1] of normalised points p seen by cam_from_world R."""
    rays = np.empty((points.shape[0], 3))
    for lo in range(0, points.shape[0], _RAY_CHUNK_SAMPLES):
        hi = min(lo + _RAY_CHUNK_SAMPLES, points.shape[0])
        homogeneous = np.concatenate([points[lo:hi], np.ones((hi - lo, 1))], axis=1)
        rays[lo:hi] = np.einsum("kji,kj->ki", rotations[nodes[lo:hi]], homogeneous)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays


def subspace_samples(
    view_graph: ViewGraph, rotations: np.ndarray, edge_indices: np.ndarray | None = None
) -> SubspaceSamples:
    """The subspace samples nu_ij^k of (4.3b) for every inlier correspondence of some edges.

    Parameters
    ----------
    view_graph : ViewGraph
        Edges with their normalised inlier correspondences.
    rotations : ndarray, shape (n, 3, 3)
        COLMAP ``cam_from_world`` rotation of every node (the seed's R_i transposed). Rows of
        nodes without a selected edge are not read and may be NaN.
    edge_indices : ndarray of int, optional
        Rows of ``view_graph.edges`` to compute, in this order (default: all).

    Returns
    -------
    SubspaceSamples
        Unit samples with CSR offsets over the selected edges, the world rays and the parallax.
    """
    selected = _check_edge_indices(edge_indices, view_graph.num_edges)
    edges = view_graph.edges[selected]
    rotations = _check_rotations(rotations, view_graph.num_nodes, np.unique(edges))
    counts = np.diff(view_graph.points_offsets)[selected]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    # Rows of the view graph's flat point arrays, edge after edge in the selected order.
    rows = np.repeat(view_graph.points_offsets[selected] - offsets[:-1], counts) + np.arange(
        offsets[-1]
    )
    seg = _segment_ids(offsets)
    rays1 = _world_rays(view_graph.points1[rows], rotations, edges[seg, 0])
    rays2 = _world_rays(view_graph.points2[rows], rotations, edges[seg, 1])
    # (4.3b): the normal of the epipolar plane through both rays, Theta[0] = 0.
    normals = np.cross(rays1, rays2)
    sine = np.linalg.norm(normals, axis=1)
    samples = np.divide(normals, sine[:, None], out=np.zeros_like(normals), where=sine[:, None] > 0)
    parallax_deg = np.degrees(np.arctan2(sine, np.einsum("ki,ki->k", rays1, rays2)))
    return SubspaceSamples(
        samples=samples, offsets=offsets, rays1=rays1, rays2=rays2, parallax_deg=parallax_deg
    )


def _weighted_complement(scatter: np.ndarray) -> np.ndarray:
    """I - P for the weighted least-squares step of REAPER's IRLS in R^3 with d = 2.

    Minimising sum_k w_k ||(I - P) nu_k||^2 over 0 <= P <= I, tr P = 2 gives, in the eigenbasis
    of C = sum_k w_k nu_k nu_k^T, I - P = diag(theta / lambda_i) with theta = 1 / sum 1/lambda_i
    (water-filling; with one codimension no weight is clipped at 1). That is
    C^-1 / tr C^-1 = adj(C) / tr adj(C), which stays finite when C is singular (exact planes).
    """
    # A relative ridge keeps tr adj(C) > 0 when all samples of an edge are parallel.
    ridge = 1e-12 * np.trace(scatter, axis1=1, axis2=2)
    a = scatter[:, 0, 0] + ridge
    b = scatter[:, 1, 1] + ridge
    c = scatter[:, 2, 2] + ridge
    d, e, f = scatter[:, 0, 1], scatter[:, 0, 2], scatter[:, 1, 2]
    adj = np.empty_like(scatter)
    adj[:, 0, 0] = b * c - f * f
    adj[:, 1, 1] = a * c - e * e
    adj[:, 2, 2] = a * b - d * d
    adj[:, 0, 1] = adj[:, 1, 0] = e * f - d * c
    adj[:, 0, 2] = adj[:, 2, 0] = d * f - b * e
    adj[:, 1, 2] = adj[:, 2, 1] = d * e - a * f
    trace = adj[:, 0, 0] + adj[:, 1, 1] + adj[:, 2, 2]
    return adj / trace[:, None, None]


def _padded_batches(counts: np.ndarray, batch_samples: int) -> list[np.ndarray]:
    """Group segments of similar size so that padding wastes little and (segments x longest)
    stays under the budget."""
    order = np.argsort(counts, kind="stable")
    sorted_counts = counts[order]
    batches = []
    start = 0
    while start < order.size:
        # Counts ascend, so the padded size (k - start) * sorted_counts[k - 1] ascends in k.
        padded = np.arange(1, order.size - start + 1) * sorted_counts[start:]
        size = int(np.searchsorted(padded, batch_samples, side="right"))
        # At most a quarter of padding per segment (plus a few lanes for tiny segments).
        limit = 1.25 * sorted_counts[start] + 8
        similar = int(np.searchsorted(sorted_counts[start:], limit, side="right"))
        size = max(1, min(size, similar))
        batches.append(order[start : start + size])
        start += size
    return batches


def _irls_batch(
    padded: np.ndarray, valid: np.ndarray, delta: float, tolerance: float, max_iterations: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """REAPER's IRLS on a batch of padded sample sets.

    Returns I - P, the (4.4a) objective at P, the iterations and the convergence flags.

    ``padded`` is (b, 3, L), samples as columns: batched 3x3 products over that layout run
    several times faster in numpy than over (b, L, 3).
    """
    b = padded.shape[0]
    complement = np.empty((b, 3, 3))
    objectives = np.empty(b)
    iterations = np.zeros(b, dtype=np.int64)
    converged = np.zeros(b, dtype=bool)
    active = np.arange(b)
    x, mask = padded, valid.astype(np.float64)
    weights = mask.copy()  # the first step is the unweighted least-squares solution
    previous = np.zeros(b)
    for iteration in range(1, max_iterations + 1):
        scatter = np.matmul(x * weights[:, None, :], np.swapaxes(x, 1, 2))
        step = _weighted_complement(scatter)
        projected = np.matmul(step, x)
        residual = np.sqrt(np.einsum("bil,bil->bl", projected, projected))
        # Lerman et al.'s delta-smoothed (4.4a), which the IRLS decreases monotonically.
        small = residual < delta
        objective = np.where(small, 0.5 * (residual**2 / delta + delta), residual)
        objective = (objective * mask).sum(axis=1)
        complement[active] = step
        objectives[active] = (residual * mask).sum(axis=1)
        iterations[active] = iteration
        if iteration == 1:
            done = np.zeros(objective.shape[0], dtype=bool)
        else:
            done = previous - objective <= tolerance * previous
        converged[active[done]] = True
        weights = mask / np.maximum(delta, residual)
        previous = objective
        if np.all(done):
            break
        if np.any(done):
            keep = ~done
            active, x, mask = active[keep], x[keep], mask[keep]
            weights, previous = weights[keep], previous[keep]
    return complement, objectives, iterations, converged


def s_reaper_irls(
    samples: np.ndarray,
    offsets: np.ndarray,
    *,
    delta: float = 1e-10,
    tolerance: float = 1e-8,
    max_iterations: int = 2000,
    batch_samples: int = 1 << 21,
) -> PlaneFit:
    """S-REAPER (4.4) for many sample sets at once by REAPER's IRLS.

    Each iteration solves the weighted least-squares problem
    min sum_k w_k ||nu_k - Q nu_k||^2 over 0 <= Q <= I, tr Q = 2 in closed form, then sets
    w_k = 1 / max(delta, ||nu_k - Q nu_k||) (Lerman, McCoy, Tropp & Zhang 2015, section 4). The
    objective of (4.4a), smoothed below ``delta``, decreases monotonically to its minimum.

    Parameters
    ----------
    samples : ndarray, shape (K, 3)
        Unit sample vectors (the seed's nu_ij^k), edges one after the other.
    offsets : ndarray of int, shape (m + 1,)
        Segment ``e`` is ``samples[offsets[e]:offsets[e + 1]]``; each needs at least 2 rows.
    delta : float
        Residual floor in the weights.
    tolerance : float
        Stop an edge when its objective decreases by less than this fraction.
    max_iterations : int
        Iteration cap per edge.
    batch_samples : int
        Padded samples processed together (memory: about 100 bytes each).

    Returns
    -------
    PlaneFit

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> nu = np.c_[rng.normal(size=(50, 2)), np.zeros(50)]
    >>> nu[:10] = rng.normal(size=(10, 3))  # outliers
    >>> nu /= np.linalg.norm(nu, axis=1, keepdims=True)
    >>> fit = s_reaper_irls(nu, np.array([0, 50]))
    >>> bool(abs(fit.normals[0, 2]) > 0.999)
    True
    """
    samples = np.asarray(samples, dtype=np.float64)
    offsets = np.asarray(offsets)
    counts = _check_segments(samples, offsets, min_count=2)
    _check_solver_settings(delta, tolerance, max_iterations, batch_samples)
    m = counts.shape[0]
    complement = np.empty((m, 3, 3))
    objectives = np.empty(m)
    iterations = np.zeros(m, dtype=np.int64)
    converged = np.zeros(m, dtype=bool)
    for batch in _padded_batches(counts, batch_samples):
        length = int(counts[batch].max())
        lanes = np.arange(length)
        valid = lanes[None, :] < counts[batch][:, None]
        rows = np.where(valid, offsets[batch][:, None] + lanes[None, :], 0)
        padded = np.where(valid[:, None, :], np.moveaxis(samples[rows], 2, 1), 0.0)
        complement[batch], objectives[batch], iterations[batch], converged[batch] = _irls_batch(
            padded, valid, delta, tolerance, max_iterations
        )
    projectors = np.eye(3) - complement
    # Normal: the eigenvector of the smallest eigenvalue of Q* (the largest of I - Q*).
    return PlaneFit(
        projectors=projectors,
        normals=_smallest_eigenvectors(projectors),
        objectives=objectives,
        iterations=iterations,
        converged=converged,
        failed=np.zeros(m, dtype=bool),
    )


def _reaper_conic_program(nu: np.ndarray) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray, list]:
    """(4.4) for one sample set in Clarabel's form min q^T x, A x + s = b, s in K.

    x = [svec(Q) (6, off-diagonals scaled by sqrt 2), t (k)]; the cones are
    tr Q = 2, Q >= 0, I - Q >= 0 (4.4b), and ||nu_k - Q nu_k|| <= t_k (epigraph of (4.4a)).
    """
    k = nu.shape[0]
    n = 6 + k
    diagonal = (_TRIU_ROWS == _TRIU_COLS).astype(np.float64)
    trace_row = sp.csr_matrix(np.concatenate([diagonal, np.zeros(k)])[None, :])
    psd = sp.hstack([sp.eye(6), sp.csr_matrix((6, k))])
    # (Q nu)_a = sum_b Q_ab nu_b: entry (a, b) of the triangle feeds rows a and b.
    coef = np.zeros((k, 3, 6))
    for col, (r, c) in enumerate(zip(_TRIU_ROWS, _TRIU_COLS)):
        coef[:, r, col] += nu[:, c] / _TRIU_SCALE[col]
        if r != c:
            coef[:, c, col] += nu[:, r] / _TRIU_SCALE[col]
    soc = np.zeros((k, 4, n))
    soc[np.arange(k), 0, 6 + np.arange(k)] = -1.0
    soc[:, 1:, :6] = coef
    a = sp.vstack([trace_row, -psd, psd, sp.csr_matrix(soc.reshape(4 * k, n))]).tocsc()
    identity_triu = diagonal.copy()
    soc_b = np.concatenate([np.zeros((k, 1)), nu], axis=1).ravel()
    b = np.concatenate([[2.0], np.zeros(6), identity_triu, soc_b])
    q = np.concatenate([np.zeros(6), np.ones(k)])
    cones = [clarabel.ZeroConeT(1), clarabel.PSDTriangleConeT(3), clarabel.PSDTriangleConeT(3)]
    cones += [clarabel.SecondOrderConeT(4)] * k
    return a, b, q, cones


def s_reaper_clarabel(
    samples: np.ndarray, offsets: np.ndarray, *, tolerance: float = 1e-9
) -> PlaneFit:
    """S-REAPER (4.4) solved exactly by Clarabel, one sample set at a time (the reference).

    Parameters
    ----------
    samples : ndarray, shape (K, 3)
        Unit sample vectors, edges one after the other.
    offsets : ndarray of int, shape (m + 1,)
        CSR offsets; each segment needs at least 2 rows.
    tolerance : float
        Clarabel's absolute and relative gap and feasibility tolerances.

    Returns
    -------
    PlaneFit

    Examples
    --------
    >>> nu = np.eye(3)[[0, 1, 0, 1, 2]]
    >>> fit = s_reaper_clarabel(nu, np.array([0, 5]))
    >>> round(float(fit.objectives[0]), 6)
    1.0
    """
    samples = np.asarray(samples, dtype=np.float64)
    offsets = np.asarray(offsets)
    counts = _check_segments(samples, offsets, min_count=2)
    if not tolerance > 0.0:
        raise ValueError(f"tolerance={tolerance!r} but expected > 0")
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tolerance
    m = counts.shape[0]
    upper = np.zeros((m, 6))
    iterations = np.zeros(m, dtype=np.int64)
    converged = np.zeros(m, dtype=bool)
    failed = np.zeros(m, dtype=bool)
    accepted = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
    for e in range(m):
        a, b, q, cones = _reaper_conic_program(samples[offsets[e] : offsets[e + 1]])
        no_quadratic = sp.csc_matrix((q.size, q.size))
        solution = clarabel.DefaultSolver(no_quadratic, q, a, b, cones, settings).solve()
        upper[e] = np.asarray(solution.x)[:6]
        iterations[e] = solution.iterations
        converged[e] = solution.status in accepted
        failed[e] = not converged[e] and solution.status != clarabel.SolverStatus.MaxIterations
        if not converged[e]:
            logger.warning("Clarabel did not solve (4.4) for segment %d: %s", e, solution.status)
    projectors = _from_triu(upper, _TRIU_SCALE)
    return PlaneFit(
        projectors=projectors,
        normals=_smallest_eigenvectors(projectors),
        objectives=_objectives(samples, offsets, projectors),
        iterations=iterations,
        converged=converged,
        failed=failed,
    )


def pca_planes(samples: np.ndarray, offsets: np.ndarray) -> PlaneFit:
    """Least-squares 2D subspace of each sample set: the span of its two leading singular vectors.

    Parameters
    ----------
    samples : ndarray, shape (K, 3)
        Sample vectors, edges one after the other.
    offsets : ndarray of int, shape (m + 1,)
        CSR offsets; each segment needs at least 2 rows.

    Returns
    -------
    PlaneFit
        ``projectors`` are the orthogonal projectors onto the planes.
    """
    samples = np.asarray(samples, dtype=np.float64)
    offsets = np.asarray(offsets)
    counts = _check_segments(samples, offsets, min_count=2)
    normals = _smallest_eigenvectors(_segment_scatter(samples, offsets))
    projectors = np.eye(3) - normals[:, :, None] * normals[:, None, :]
    seg = _segment_ids(offsets)
    m = counts.shape[0]
    return PlaneFit(
        projectors=projectors,
        normals=normals,
        # ||(I - Q) nu|| = |n . nu| for the projector Q = I - n n^T.
        objectives=_segment_sum(np.abs(np.einsum("ki,ki->k", samples, normals[seg])), offsets),
        iterations=np.zeros(m, dtype=np.int64),
        converged=np.ones(m, dtype=bool),
        failed=np.zeros(m, dtype=bool),
    )


def _fit_planes(samples: np.ndarray, offsets: np.ndarray, options: LineOptions) -> PlaneFit:
    if options.solver is LineSolver.IRLS:
        return s_reaper_irls(
            samples,
            offsets,
            delta=options.irls_delta,
            tolerance=options.irls_tolerance,
            max_iterations=options.irls_max_iterations,
            batch_samples=options.irls_batch_samples,
        )
    if options.solver is LineSolver.CLARABEL:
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
    seg = _segment_ids(offsets)
    g = normals[seg]
    n = subspace.samples
    s = -np.einsum("ki,ki->k", np.cross(g, subspace.rays2), n)
    u = -np.einsum("ki,ki->k", np.cross(g, subspace.rays1), n)
    votes = _segment_sum((np.sign(s) + np.sign(u)) * inlier, offsets)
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
    subspace = subspace_samples(view_graph, rotations, selected)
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
    seg = _segment_ids(offsets)
    distance = np.abs(np.einsum("ki,ki->k", subspace.samples, np.nan_to_num(normals)[seg]))
    informative = np.einsum("ki,ki->k", subspace.samples, subspace.samples) > 0
    inlier = informative & (distance < np.sin(np.radians(options.inlier_angle_deg)))
    with np.errstate(invalid="ignore", divide="ignore"):
        residuals = _segment_sum(distance, offsets) / counts
        inlier_fraction = _segment_sum(inlier.astype(np.float64), offsets) / counts
    residuals[~fitted] = np.nan
    inlier_fraction[~fitted] = 0.0

    # In-plane fan of the inliers: sqrt(lambda_2 / lambda_1) of their scatter is the tangent of
    # their RMS angular spread about the dominant direction.
    eigenvalues = np.linalg.eigvalsh(_segment_scatter(subspace.samples, offsets, inlier))
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(eigenvalues[:, 2] > 0, eigenvalues[:, 1] / eigenvalues[:, 2], 0.0)

    directions = normals.copy()
    directions[fitted] = _orient_by_cheirality(normals, subspace, offsets, inlier)[fitted]
    return {
        "directions": directions,
        "residuals": residuals,
        "objectives": objectives,
        "median_parallax_deg": _segment_median(subspace.parallax_deg, offsets),
        "inlier_fraction": inlier_fraction,
        "plane_spread_deg": np.degrees(np.arctan(np.sqrt(np.clip(ratio, 0.0, None)))),
        "iterations": iterations,
        "converged": fit.converged,
        "failed": fit.failed,
    }


def estimate_lines(
    view_graph: ViewGraph,
    rotations: np.ndarray,
    options: LineOptions | None = None,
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
    options : LineOptions, optional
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
    options = options if options is not None else LineOptions()
    start = time.perf_counter()
    selected = _check_edge_indices(edge_indices, view_graph.num_edges)
    rotations = _check_rotations(
        rotations, view_graph.num_nodes, np.unique(view_graph.edges[selected])
    )
    counts = np.diff(view_graph.points_offsets)[selected]
    # The whole stage chunk by chunk, so that the per-sample temporaries stay bounded.
    chunks = _edge_chunks(counts, options.chunk_samples) or [np.arange(0)]
    parts = [_lines_of_edges(view_graph, rotations, selected[chunk], options) for chunk in chunks]
    fields = {key: np.concatenate([part[key] for part in parts]) for key in parts[0]}
    m = selected.shape[0]
    directions = fields["directions"]
    degenerate = (
        (counts < options.min_samples)
        | (counts < 2)
        | ~(fields["median_parallax_deg"] >= options.min_parallax_deg)
        | (fields["inlier_fraction"] < options.min_inlier_fraction)
        | (fields["plane_spread_deg"] < options.min_plane_spread_deg)
        | ~np.all(np.isfinite(directions), axis=1)
    )
    fitted = counts >= 2
    if np.any(fields["failed"]):
        status = Status.NUMERICAL_ERROR
    elif not np.all(fields["converged"]):
        status = Status.MAX_ITERATIONS
    else:
        status = Status.SOLVED
    seconds = time.perf_counter() - start
    if status is not Status.SOLVED:
        logger.warning(
            "lines: %s on %d of %d edges (solver %s)",
            status.value,
            int(np.count_nonzero(~fields["converged"])),
            int(fitted.sum()),
            options.solver.value,
        )
    logger.info(
        "lines (%s): %d edges, %d degenerate ... done in %.2f s",
        options.solver.value,
        m,
        int(degenerate.sum()),
        seconds,
    )
    return LineResult(
        edge_indices=selected,
        edges=view_graph.edges[selected],
        directions=directions,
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
