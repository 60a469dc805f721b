"""Flat sample sets with CSR offsets: their check and the per-segment reductions.

The line stage keeps the samples of all edges in one (K, 3) array, edge ``e`` owning rows
``offsets[e]:offsets[e + 1]``, so that every step is a few array operations over all edges.
"""

from __future__ import annotations

import numpy as np

# Upper triangle of a symmetric 3x3 matrix, column by column: Clarabel's PSDTriangleConeT order.
TRIU_ROWS = np.array([0, 0, 1, 0, 1, 2])
TRIU_COLS = np.array([0, 1, 1, 2, 2, 2])
TRIU_SCALE = np.where(TRIU_ROWS == TRIU_COLS, 1.0, np.sqrt(2.0))


def check_segments(samples: np.ndarray, offsets: np.ndarray, *, min_count: int) -> np.ndarray:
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


def segment_ids(offsets: np.ndarray) -> np.ndarray:
    return np.repeat(np.arange(offsets.shape[0] - 1), np.diff(offsets))


def segment_sum(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-segment sums of a (K,) or (K, c) array over contiguous segments; empty ones are 0."""
    counts = np.diff(offsets)
    if values.shape[0] == 0:
        return np.zeros((counts.shape[0],) + values.shape[1:])
    # reduceat returns values[start] for an empty segment (and cannot start past the end).
    sums = np.add.reduceat(values, np.minimum(offsets[:-1], values.shape[0] - 1), axis=0)
    sums[counts == 0] = 0.0
    return sums


def segment_median(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-segment medians of a finite (K,) array; NaN for empty segments."""
    counts = np.diff(offsets)
    out = np.full(counts.shape[0], np.nan)
    if values.shape[0] == 0:
        return out
    # One sort on segment + (value scaled into [0, 0.5]) orders by segment, then by value.
    low, span = values.min(), np.ptp(values)
    key = segment_ids(offsets) + 0.5 * (values - low) / (span if span > 0 else 1.0)
    ordered = values[np.argsort(key)]
    full = counts > 0
    lo = offsets[:-1][full] + (counts[full] - 1) // 2
    hi = offsets[:-1][full] + counts[full] // 2
    out[full] = 0.5 * (ordered[lo] + ordered[hi])
    return out


def segment_scatter(
    samples: np.ndarray, offsets: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Per-segment sum_k w_k nu_k nu_k^T, shape (m, 3, 3)."""
    columns = np.ascontiguousarray(samples.T)
    weighted = columns if weights is None else columns * weights[None, :]
    products = np.empty((6, samples.shape[0]))
    for col, (r, c) in enumerate(zip(TRIU_ROWS, TRIU_COLS)):
        np.multiply(weighted[r], columns[c], out=products[col])
    return from_triu(segment_sum(products.T, offsets), np.ones(6))


def from_triu(upper: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Symmetric (m, 3, 3) matrices from (m, 6) upper-triangle entries divided by ``scale``."""
    out = np.empty((upper.shape[0], 3, 3))
    values = upper / scale
    out[:, TRIU_ROWS, TRIU_COLS] = values
    out[:, TRIU_COLS, TRIU_ROWS] = values
    return out


def smallest_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of each symmetric 3x3 matrix."""
    _, vectors = np.linalg.eigh(matrices)
    return vectors[:, :, 0]
