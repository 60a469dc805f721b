"""Error measures against known locations."""

from __future__ import annotations

import numpy as np


def nrmse(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Normalised root mean squared error (5.2) after removing translation, scale and sign.

    The estimate is centred and scaled by the least-squares factor (whose sign absorbs the
    negation) that best fits the centred truth; the residual is normalised by the spread of the
    truth around its centre of mass.

    Parameters
    ----------
    estimate, truth : ndarray, shape (n, d)
    """
    estimate = np.asarray(estimate, dtype=float)
    truth = np.asarray(truth, dtype=float)
    if estimate.shape != truth.shape or estimate.ndim != 2:
        raise ValueError(f"{estimate.shape=} and {truth.shape=} but expected equal (n, d) shapes")
    e = estimate - estimate.mean(axis=0)
    t = truth - truth.mean(axis=0)
    denom = float(np.sum(e * e))
    scale = float(np.sum(e * t)) / denom if denom > 0 else 0.0
    return float(np.sqrt(np.sum((scale * e - t) ** 2) / np.sum(t * t)))
