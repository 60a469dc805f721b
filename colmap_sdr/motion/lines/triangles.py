"""How consistent the pairwise lines are with each other, before any location is solved.

The three camera centres of a triangle (i, j, k) of the line graph span a plane that holds the
three baselines, so noise-free lines Gamma_ij, Gamma_jk, Gamma_ik are coplanar: det[g_ij, g_jk,
g_ik] = 0. How far a triangle's lines leave their plane is a per-triangle measure of the lines'
errors that needs no locations, so it can be read before the SDR: on lines too noisy for the SDR
centres to be kept (untextured objects such as Middlebury's dino, whose SDR centres left a
tenth of the lines more than 3 deg off and were then solved again from the points), the mapper
skips the solve rather than spend most of its location time on centres it will replace.

The angle of a triangle is that of its third line out of the plane of the two most orthogonal
ones, asin(|det| / |g_a x g_b|): zero for coplanar lines, and about the lines' angular error
for noisy ones (the plane of two lines carries their errors too).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def triangle_residuals_deg(
    num_nodes: int, edges: np.ndarray, directions: np.ndarray, *, max_triangles: int = 20000,
    random_seed: int = 0,
) -> np.ndarray:
    """Out-of-plane angles (degrees) of up to ``max_triangles`` triangles of the line graph.

    Parameters
    ----------
    num_nodes : int
    edges : ndarray, shape (m, 2)
        Node pairs of the lines (either order, no repeats).
    directions : ndarray, shape (m, 3)
        Unit vectors along the lines (sign ignored).
    max_triangles : int
        At most one triangle per edge, on at most this many edges drawn at random.
    random_seed : int
        Seeds the draw of the edges.

    Returns
    -------
    ndarray, shape (t,)
        One angle per triangle found (empty when the graph has none).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    m = edges.shape[0]
    if m < 3:
        return np.zeros(0)
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    # index[a, b] = 1 + the line of the pair {a, b}, both ways round.
    index = sp.csr_matrix(
        (np.concatenate([np.arange(1, m + 1)] * 2), (np.concatenate([lo, hi]),
                                                     np.concatenate([hi, lo]))),
        shape=(num_nodes, num_nodes))
    pattern = index.astype(bool).astype(np.int8)
    rng = np.random.default_rng(random_seed)
    chosen = rng.permutation(m)[:max_triangles] if m > max_triangles else np.arange(m)
    # Common neighbours of each chosen edge's two nodes: the rows' elementwise product.
    common = pattern[lo[chosen]].multiply(pattern[hi[chosen]]).tocsr()
    has = np.diff(common.indptr) > 0
    if not has.any():
        return np.zeros(0)
    # The first common neighbour of each edge that has one.
    third = common.indices[common.indptr[:-1][has]]
    first = chosen[has]
    a = np.asarray(index[lo[first], third]).ravel() - 1
    b = np.asarray(index[hi[first], third]).ravel() - 1
    g = np.stack([directions[first], directions[a], directions[b]], axis=1)  # (t, 3, 3)
    g = g / np.linalg.norm(g, axis=2, keepdims=True)
    crosses = np.stack([np.cross(g[:, 0], g[:, 1]), np.cross(g[:, 1], g[:, 2]),
                        np.cross(g[:, 0], g[:, 2])], axis=1)
    widest = np.linalg.norm(crosses, axis=2).max(axis=1)
    det = np.abs(np.linalg.det(g))
    with np.errstate(divide="ignore", invalid="ignore"):
        sine = np.where(widest > 0, det / widest, 0.0)
    return np.degrees(np.arcsin(np.clip(sine, 0.0, 1.0)))
