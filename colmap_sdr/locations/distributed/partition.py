"""Section 3.1, first step: overlapping node sets of at most N_max nodes covering the graph.

The seed bisects recursively with the spectral clustering of Ng, Jordan & Weiss and extends
every part by its full 1-hop neighbourhood, keeping extended parts of at most ``N_max`` nodes.
On the well-mixed graphs of the seed's own experiments (average degree n/4, section 5.1) one
node's neighbourhood alone exceeds ``N_max`` = 70 at n = 200, so the literal rule never
terminates. Our reading keeps the rule where it applies and otherwise bounds the extension: a
part whose full neighbourhood fits becomes a patch as in the seed; a part of at most
``core_fraction * max_patch_size`` nodes stops being bisected and is extended by its
best-connected 1-hop neighbours (most edges into the part) up to ``max_patch_size``. At
n = 200, ``N_max`` = 70 this gives the seed's eight patches (cores of 25 nodes).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.cluster.vq import kmeans2

from ...core.graph import adjacency, validate_edges
from ...core.linalg import leading_eigenvectors
from .options import MIN_OVERLAP


def _bisect(nodes: np.ndarray, adj: sp.csr_matrix, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Split ``nodes`` in two by the spectral clustering of Ng, Jordan & Weiss (k = 2)."""
    sub = adj[nodes][:, nodes]
    deg = np.asarray(sub.sum(axis=1)).ravel()
    inv_sqrt = 1.0 / np.sqrt(np.maximum(deg, 1.0))
    # NJW: the two leading eigenvectors of D^-1/2 A D^-1/2, rows normalised, then k-means.
    norm_adj = sp.diags(inv_sqrt) @ sub @ sp.diags(inv_sqrt)
    vecs = leading_eigenvectors(norm_adj, 2, rng.standard_normal)
    rows = vecs / np.maximum(np.linalg.norm(vecs, axis=1, keepdims=True), 1e-300)
    _, labels = kmeans2(rows, 2, minit="++", seed=rng)
    if labels.min() == labels.max():
        # k-means can merge the clusters on near-uniform embeddings: fall back to a median cut
        # of the second eigenvector (the normalised-cut relaxation NJW builds on).
        second = vecs[:, 0] * inv_sqrt
        labels = (second > np.median(second)).astype(int)
        if labels.min() == labels.max():
            labels = np.zeros(nodes.size, dtype=int)
            labels[nodes.size // 2 :] = 1
    return nodes[labels == 0], nodes[labels == 1]


def extend_by_neighbours(core: np.ndarray, adj: sp.csr_matrix, budget: int) -> np.ndarray:
    """The part plus its 1-hop neighbours, best connected first, at most ``budget`` nodes."""
    indicator = np.zeros(adj.shape[0])
    indicator[core] = 1.0
    links = adj @ indicator  # edges from every node into the core
    links[core] = 0.0
    candidates = np.flatnonzero(links > 0)
    room = budget - core.size
    if candidates.size > room:
        # stable sort: ties keep the lowest node ids, so the result is reproducible
        order = np.argsort(-links[candidates], kind="stable")
        candidates = candidates[order[:room]]
    return np.union1d(core, candidates)


def partition_graph(
    num_nodes: int,
    edges: np.ndarray,
    max_patch_size: int,
    rng: np.random.Generator,
    *,
    core_fraction: float = 0.5,
) -> list[np.ndarray]:
    """Overlapping node sets of at most ``max_patch_size`` nodes covering the graph (section 3.1).

    Recursive spectral bisection (Ng, Jordan & Weiss) of the graph; each part is extended by its
    1-hop neighbourhood. A part whose whole neighbourhood fits in ``max_patch_size`` is taken
    with all of it (the seed's rule); a part of at most ``core_fraction * max_patch_size`` nodes
    takes its best-connected neighbours up to ``max_patch_size``; larger parts are bisected
    again (see the module docstring for why the literal rule needs this bound).

    Parameters
    ----------
    num_nodes : int
    edges : array_like, shape (m, 2)
    max_patch_size : int
        N_max, the most nodes in one set.
    rng : numpy.random.Generator
        Seeds the k-means of every bisection.
    core_fraction : float
        Bisection stops at parts of at most this fraction of ``max_patch_size``.

    Returns
    -------
    list of ndarray of int64
        Sorted node ids of every set; every node with an edge lies in at least one set.
    """
    edges, num_nodes = validate_edges(edges, num_nodes)
    if max_patch_size < 2 * MIN_OVERLAP:
        raise ValueError(f"max_patch_size={max_patch_size} but expected >= {2 * MIN_OVERLAP}")
    adj = adjacency(num_nodes, edges)
    adj.data[:] = 1.0
    deg = np.asarray(adj.sum(axis=1)).ravel()
    all_nodes = np.flatnonzero(deg > 0)
    if all_nodes.size <= max_patch_size:
        return [all_nodes]
    core_max = max(int(core_fraction * max_patch_size), 2)
    parts: list[np.ndarray] = []
    pending = [all_nodes]
    while pending:
        nodes = pending.pop()
        for half in _bisect(nodes, adj, rng):
            if half.size == 0:
                continue
            full = extend_by_neighbours(half, adj, num_nodes)
            if full.size <= max_patch_size:
                parts.append(full)
            elif half.size <= core_max:
                parts.append(extend_by_neighbours(half, adj, max_patch_size))
            else:
                pending.append(half)
    return parts
