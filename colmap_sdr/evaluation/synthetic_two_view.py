"""Relative poses of the synthetic collections' pairs as an estimator would return them (numpy
only): Sampson errors and a Gauss-Newton refinement of many pairs at once.

:mod:`.synthetic_collection` explains why the poses are refined from the truth rather than
estimated by RANSAC. The refinement minimises the squared Sampson errors (in pixels) over the
five degrees of freedom of ``cam2_from_cam1`` (rotation, unit translation), for a batch of pairs
in one set of array operations: pairs are padded with zero rays, whose errors and derivatives
are zero, so they do not change the normal equations.
"""

from __future__ import annotations

import numpy as np

# [e_k]_x for the three axes: the derivatives of exp([w]_x) at w = 0.
_GENERATORS = np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
                        [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
                        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])
# Batches are cut so that the stacked Jacobian evaluation stays near this many rays x directions.
_BATCH_RAYS = 200_000
_DIFFERENCE_STEP = 1e-7
_HALVINGS = 5


def sampson_errors_px(rotation: np.ndarray, translation: np.ndarray, rays1: np.ndarray,
                      rays2: np.ndarray, focal_px: float) -> np.ndarray:
    """Signed Sampson error of each correspondence for ``E = [t]_x R``, in pixels.

    Parameters
    ----------
    rotation : ndarray, shape (3, 3)
    translation : ndarray, shape (3,)
        ``cam2_from_cam1``: ``x2 = R x1 + t``.
    rays1, rays2 : ndarray, shape (K, 3)
        Homogeneous normalised image points (distortion removed).
    focal_px : float
        Scales the normalised error to pixels.

    Returns
    -------
    ndarray, shape (K,)
    """
    essential = skew(translation) @ rotation
    return _sampson(essential[None, None], rays1[None], rays2[None], focal_px)[0, 0]


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]_x`` of one vector (3,) or a stack (B, 3)."""
    v = np.asarray(v, dtype=np.float64)
    zero = np.zeros(v.shape[:-1])
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], -2)


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for a stack of rotation vectors (B, 3)."""
    angle = np.linalg.norm(w, axis=1)
    big = angle > 1e-12
    k = skew(w / np.where(big, angle, 1.0)[:, None])
    a = np.where(big, np.sin(angle), 1.0)[:, None, None]  # tiny angles: I + [w]_x
    b = np.where(big, 1.0 - np.cos(angle), 0.0)[:, None, None]
    return np.eye(3) + a * k + b * (k @ k)


def _sampson(essentials: np.ndarray, rays1: np.ndarray, rays2: np.ndarray,
             focal_px: float) -> np.ndarray:
    """Signed Sampson errors (B, m, K) of B pairs of K rays each for m essential matrices per
    pair (B, m, 3, 3)."""
    e1 = rays1[:, None] @ essentials.transpose(0, 1, 3, 2)  # (E x1)^T, (B, m, K, 3)
    e2 = rays2[:, None] @ essentials  # (E^T x2)^T
    numerator = np.sum(rays2[:, None] * e1, axis=-1)
    denominator = e1[..., 0] ** 2 + e1[..., 1] ** 2 + e2[..., 0] ** 2 + e2[..., 1] ** 2
    return focal_px * numerator / np.sqrt(np.maximum(denominator, 1e-300))


def refine_relative_poses(rotations: np.ndarray, translations: np.ndarray,
                          rays1: list[np.ndarray], rays2: list[np.ndarray], focal_px: float,
                          steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton on the Sampson errors of each pair's correspondences, from the given poses.

    The Jacobian is the difference quotient of the errors at E and at E moved along each of the
    five directions ``[t]_x [e_k]_x R`` (rotation) and ``[b_k]_x R`` (translation, ``b_k``
    orthogonal to ``t``). A step that does not lower a pair's cost is halved, up to five times
    (pairs with few inliers or a short baseline are badly conditioned, and a full step can
    overshoot); a pair none of whose halvings helps stops there.

    Parameters
    ----------
    rotations : ndarray, shape (P, 3, 3)
    translations : ndarray, shape (P, 3)
        Starting poses ``cam2_from_cam1``; the translations are normalised.
    rays1, rays2 : list of ndarray, shape (K_p, 3)
        Each pair's homogeneous normalised correspondences, ``K_p >= 5``.
    focal_px : float
    steps : int
        Gauss-Newton iterations.

    Returns
    -------
    rotations : ndarray, shape (P, 3, 3)
    translations : ndarray, shape (P, 3)
        Unit translations.
    """
    rotations = np.array(rotations, dtype=np.float64).reshape(-1, 3, 3)
    translations = np.array(translations, dtype=np.float64).reshape(-1, 3)
    if not len(rays1) == len(rays2) == len(rotations) == len(translations):
        raise ValueError(f"{len(rotations)} rotations, {len(translations)} translations, "
                         f"{len(rays1)} and {len(rays2)} ray sets but expected one of each per pair")
    translations /= np.linalg.norm(translations, axis=1, keepdims=True)
    sizes = np.array([len(r) for r in rays1], dtype=np.int64)
    order = np.argsort(sizes, kind="stable")
    start = 0
    while start < len(order):
        # Pairs of similar sizes together, so little of a batch is padding.
        stop = start + 1
        while stop < len(order) and (stop - start + 1) * sizes[order[stop]] * 5 <= _BATCH_RAYS:
            stop += 1
        batch = order[start:stop]
        width = int(sizes[batch].max())
        padded1 = np.zeros((len(batch), width, 3))
        padded2 = np.zeros((len(batch), width, 3))
        for row, p in enumerate(batch):
            padded1[row, :sizes[p]] = rays1[p]
            padded2[row, :sizes[p]] = rays2[p]
        rotations[batch], translations[batch] = _refine_batch(
            rotations[batch], translations[batch], padded1, padded2, focal_px, steps)
        start = stop
    return rotations, translations


def _refine_batch(rotations: np.ndarray, translations: np.ndarray, rays1: np.ndarray,
                  rays2: np.ndarray, focal_px: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`refine_relative_poses` on one batch of padded rays (B, K, 3)."""
    count = len(rotations)
    residual = _sampson((skew(translations) @ rotations)[:, None], rays1, rays2, focal_px)[:, 0]
    cost = np.sum(residual ** 2, axis=1)
    active = np.ones(count, dtype=bool)
    for _ in range(steps):
        rows = np.flatnonzero(active)
        if rows.size == 0:
            break
        rotation, translation = rotations[rows], translations[rows]
        helper = np.eye(3)[np.argmin(np.abs(translation), axis=1)]
        b1 = np.cross(translation, helper)
        b1 /= np.linalg.norm(b1, axis=1, keepdims=True)
        basis = np.stack([b1, np.cross(translation, b1)], axis=2)  # (B, 3, 2)
        s = skew(translation)
        directions = np.concatenate([
            s[:, None] @ _GENERATORS[None] @ rotation[:, None],
            skew(basis.transpose(0, 2, 1)) @ rotation[:, None]], axis=1)  # (B, 5, 3, 3)
        moved = (s @ rotation)[:, None] + _DIFFERENCE_STEP * directions
        errors = _sampson(moved, rays1[rows], rays2[rows], focal_px)  # (B, 5, K)
        jacobian = (errors - residual[rows][:, None]) / _DIFFERENCE_STEP
        normal = jacobian @ jacobian.transpose(0, 2, 1)
        # A tiny ridge keeps a degenerate pair (all rays alike) solvable; it does not move the
        # step of a well-posed one.
        normal += 1e-12 * (np.trace(normal, axis1=1, axis2=2)[:, None, None] + 1e-30) * np.eye(5)
        step = -np.linalg.solve(normal, (jacobian @ residual[rows][:, :, None]))[..., 0]
        accepted = np.zeros(len(rows), dtype=bool)
        for _ in range(_HALVINGS):
            trying = np.flatnonzero(~accepted)
            if trying.size == 0:
                break
            w = step[trying]
            new_rotation = _exp_so3(w[:, :3]) @ rotation[trying]
            new_translation = translation[trying] + (basis[trying] @ w[:, 3:, None])[..., 0]
            new_translation /= np.linalg.norm(new_translation, axis=1, keepdims=True)
            new_residual = _sampson((skew(new_translation) @ new_rotation)[:, None],
                                    rays1[rows[trying]], rays2[rows[trying]], focal_px)[:, 0]
            new_cost = np.sum(new_residual ** 2, axis=1)
            better = new_cost <= cost[rows[trying]]
            done = rows[trying[better]]
            rotations[done], translations[done] = new_rotation[better], new_translation[better]
            residual[done], cost[done] = new_residual[better], new_cost[better]
            accepted[trying[better]] = True
            step[trying[~better]] /= 2
        small = np.linalg.norm(step, axis=1) < 1e-10
        active[rows[~accepted | small]] = False
    return rotations, translations
