"""S-REAPER (4.4): the 2D subspace of each edge's samples, by IRLS, by Clarabel, or by PCA.

- :func:`s_reaper_irls`: the iteratively reweighted least squares of Lerman, McCoy, Tropp & Zhang
  ("Robust computation of linear models by convex relaxation", FoCM 2015), batched over edges.
  In R^3 with a 2D subspace its weighted step has a closed form, I - P = adj(C) / tr adj(C), so
  an iteration is a few array products, no eigendecomposition.
- :func:`s_reaper_clarabel`: (4.4) exactly, as a conic program (two 3x3 PSD cones, a trace
  equality and one second-order cone per sample); the reference optimum, one edge at a time.
- :func:`pca_planes`: the least-squares plane of the samples, the seed's simple baseline.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from ...core.conic import conic_status, solve_linear_conic
from ...core.options import check_number, check_positive
from ...core.status import Status
from .segments import (
    TRIU_COLS,
    TRIU_ROWS,
    TRIU_SCALE,
    check_segments,
    from_triu,
    segment_ids,
    segment_scatter,
    segment_sum,
    smallest_eigenvectors,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PlaneFit:
    """A fitted 2D subspace per edge: the solver's Q* of (4.4) and its normal."""

    projectors: np.ndarray  # (m, 3, 3) Q*: 0 <= Q <= I, tr Q = 2 (the projector for PCA)
    normals: np.ndarray  # (m, 3) unit eigenvector of the smallest eigenvalue of Q*
    objectives: np.ndarray  # (m,) (4.4a) at Q*: sum_k ||nu_k - Q* nu_k||
    iterations: np.ndarray  # (m,) int64 solver iterations (0 for PCA)
    converged: np.ndarray  # (m,) bool
    failed: np.ndarray  # (m,) bool, the solver reported a numerical failure


def _objectives(
    samples: np.ndarray, offsets: np.ndarray, projectors: np.ndarray
) -> np.ndarray:
    """(4.4a) per segment: sum_k ||(I - Q) nu_k||."""
    complement = np.eye(3) - projectors
    seg = segment_ids(offsets)
    residual = np.einsum("kij,kj->ki", complement[seg], samples)
    return segment_sum(np.linalg.norm(residual, axis=1), offsets)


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
    counts = check_segments(samples, offsets, min_count=2)
    settings = {"delta": delta, "tolerance": tolerance, "max_iterations": max_iterations,
                "batch_samples": batch_samples}
    check_positive(settings, "delta")
    check_number(settings, "tolerance", low=0)
    check_number(settings, "max_iterations", "batch_samples", low=1, integer=True)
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
        normals=smallest_eigenvectors(projectors),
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
    diagonal = (TRIU_ROWS == TRIU_COLS).astype(np.float64)
    trace_row = sp.csr_matrix(np.concatenate([diagonal, np.zeros(k)])[None, :])
    psd = sp.hstack([sp.eye(6), sp.csr_matrix((6, k))])
    # (Q nu)_a = sum_b Q_ab nu_b: entry (a, b) of the triangle feeds rows a and b.
    coef = np.zeros((k, 3, 6))
    for col, (r, c) in enumerate(zip(TRIU_ROWS, TRIU_COLS)):
        coef[:, r, col] += nu[:, c] / TRIU_SCALE[col]
        if r != c:
            coef[:, c, col] += nu[:, r] / TRIU_SCALE[col]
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
    counts = check_segments(samples, offsets, min_count=2)
    check_positive({"tolerance": tolerance}, "tolerance")
    m = counts.shape[0]
    upper = np.zeros((m, 6))
    iterations = np.zeros(m, dtype=np.int64)
    converged = np.zeros(m, dtype=bool)
    failed = np.zeros(m, dtype=bool)
    for e in range(m):
        a, b, q, cones = _reaper_conic_program(samples[offsets[e] : offsets[e + 1]])
        solution = solve_linear_conic(q, a, b, cones, tolerance)
        status = conic_status(solution)
        upper[e] = np.asarray(solution.x)[:6]
        iterations[e] = solution.iterations
        converged[e] = status is Status.SOLVED
        failed[e] = status is Status.NUMERICAL_ERROR
        if not converged[e]:
            logger.warning("Clarabel did not solve (4.4) for segment %d: %s", e, solution.status)
    projectors = from_triu(upper, TRIU_SCALE)
    return PlaneFit(
        projectors=projectors,
        normals=smallest_eigenvectors(projectors),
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
    counts = check_segments(samples, offsets, min_count=2)
    normals = smallest_eigenvectors(segment_scatter(samples, offsets))
    projectors = np.eye(3) - normals[:, :, None] * normals[:, None, :]
    seg = segment_ids(offsets)
    m = counts.shape[0]
    return PlaneFit(
        projectors=projectors,
        normals=normals,
        # ||(I - Q) nu|| = |n . nu| for the projector Q = I - n n^T.
        objectives=segment_sum(np.abs(np.einsum("ki,ki->k", samples, normals[seg])), offsets),
        iterations=np.zeros(m, dtype=np.int64),
        converged=np.ones(m, dtype=bool),
        failed=np.zeros(m, dtype=bool),
    )
