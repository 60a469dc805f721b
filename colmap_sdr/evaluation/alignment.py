"""The least-squares similarity between two sets of camera centres (Umeyama's closed form)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Collinear centres leave the rotation about their common line undetermined: below this ratio of
# the second to the first singular value of the centred centres the alignment is refused.
_MIN_SPREAD_RATIO = 1e-9


@dataclass(frozen=True)
class Similarity:
    """The map ``x -> scale * rotation @ x + translation`` from estimate to reference frame."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map (n, 3) points from the estimate's frame to the reference's frame."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


def align_similarity(source: np.ndarray, target: np.ndarray) -> Similarity:
    """Least-squares similarity from ``source`` to ``target`` points (Umeyama 1991).

    Minimises ``sum_k ||s R source_k + t - target_k||^2`` over scale ``s > 0``, rotation ``R``
    and translation ``t`` in closed form.

    Parameters
    ----------
    source, target : ndarray, shape (n, 3)
        Corresponding points, ``n >= 3``, ``source`` not all on one line.

    Returns
    -------
    Similarity

    Raises
    ------
    ValueError
        Mismatched shapes, fewer than 3 points, or collinear (or coincident) source points.

    Examples
    --------
    >>> x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> s = align_similarity(x, 2.0 * x + 1.0)
    >>> round(s.scale, 6), np.allclose(s.translation, 1.0)
    (2.0, True)
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"{source.shape=} and {target.shape=} but expected equal (n, 3) shapes")
    if source.shape[0] < 3:
        raise ValueError(f"a similarity needs at least 3 common cameras but got {source.shape[0]}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    s_c, t_c = source - mu_s, target - mu_t
    spread = np.linalg.svd(s_c, compute_uv=False)
    if spread[0] == 0.0 or spread[1] < _MIN_SPREAD_RATIO * spread[0]:
        raise ValueError("the estimated camera centres are collinear, so the alignment is undetermined")
    u, d, vt = np.linalg.svd(t_c.T @ s_c)
    # The sign flip keeps R a rotation when the best orthogonal fit is a reflection.
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    rotation = (u * signs) @ vt
    scale = float(np.sum(d * signs) / np.sum(s_c * s_c))
    return Similarity(scale=scale, rotation=rotation, translation=mu_t - scale * rotation @ mu_s)
