"""Parallel rigidity of view graphs: the randomized test and the maximal rigid components.

Camera locations are determined by pairwise lines (up to translation, scale and negation) only
on a parallel rigid graph (seed section 2.1). On a flexible graph every maximal parallel rigid
component can be translated and rescaled on its own (the seed's Figure 4), so the mapper tests
rigidity and, when the graph is flexible, keeps the largest component.

Two characterizations are implemented, and the tests check one against the other:

* numerical (Appendix A): a graph is generically parallel rigid in R^d iff the parallel
  rigidity matrix R of (A.2) at a random point set has rank d|V| - (d+1);
  :func:`is_parallel_rigid` decides this from the smallest eigenvalue of R^T R plus a
  projector onto the trivial motions, with a Lanczos solver (O(m) per product), and hands
  the graphs that double precision cannot settle (eigenvalue near zero) to the pebble game;
* combinatorial (Theorem 2.1): (d-1) copies of each edge, with the (d, d+1) counts (2.1).
  :func:`maximal_rigid_components` runs the (k, l) = (d, d+1) pebble game with components
  (Lee & Streinu, "Pebble game algorithms and sparse graphs", 2008) on that multigraph; its
  components are the maximal parallel rigid components of the graph.

The test and the peeling that precedes it live here; the matrix and its eigenvalue in
:mod:`.matrix`, the pebble game in :mod:`.pebble_game`. Numpy arrays only, never pycolmap.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from ...core.graph import connected_components, degrees
# The private names are the tests' and benchmarks' probes of the two halves; is_parallel_rigid
# calls maximal_rigid_components through this module's namespace.
from .matrix import rigidity_eigenvalue, parallel_rigidity_matrix
from .pebble_game import check_graph, run_pebble_game, maximal_rigid_components

__all__ = ["is_parallel_rigid", "maximal_rigid_components", "parallel_rigidity_matrix"]

logger = logging.getLogger(__name__)

# Smallest eigenvalue of the degree-normalized matrix W of Appendix A, step 3 (spectrum in
# [0, 2]) above which the Lanczos answer is trusted as rigid. A flexible graph has an exact
# zero, but a Krylov method from a random start can stop before a zero has emerged when it
# sits in a cluster of tiny positive eigenvalues: weakly attached nodes with nearly aligned
# neighbours, or two bodies joined through one node, whose d relative translations are
# nearly free (measured: 0, 4.6e-4, 5.6e-4, 6.0e-4 with the zero missed). Above 1e-2 the
# spectrum bottom is well separated and a hidden zero would have surfaced within the
# iterations spent (Kaniel-Paige bound); well-braced random graphs of mean degree 20 to 40
# give 5e-2 to 1e-1 (scripts/bench_rigidity.py). Anything lower, including the 1e-17 that
# sparse minimally rigid graphs reach at random points, goes to the exact pebble game.
RIGID_EIGENVALUE_MIN = 1e-2
# Nodes of degree below this many times d are peeled off before the eigenvalue test (their
# Henneberg re-insertion keeps rigidity; see braced_core).
_PEEL_DEGREE_PER_DIM = 3


def is_parallel_rigid(
    num_nodes: int, edges: np.ndarray, dim: int = 3, random_seed: int = 0
) -> bool:
    """Whether a graph is generically parallel rigid in R^d (the randomized test of Appendix A).

    Exact necessary conditions come first: no isolated node, connected, enough edge copies
    for Theorem 2.1's count |D| = d|V| - (d+1), and no node of degree 1 (its d-1 copies
    cannot join a tight set of three or more nodes). Nodes of degree 2 to 3d - 1 are then
    peeled off one by one (each can be put back as a Henneberg extension that keeps rigidity),
    so that a rigid core proves the graph rigid. The core is tested by the rank of the
    parallel rigidity matrix R at a random Gaussian point set, through the smallest
    eigenvalues of W = R^T R + U U^T (Appendix A, step 3; here degree-normalized, which keeps
    its rank and puts its spectrum in [0, 2]). A flexible graph gives zero to round-off; an
    eigenvalue above 1e-2 is taken as rigid. A smaller one is not trusted: double precision
    cannot tell zero from the 1e-17 that sparse minimally rigid graphs reach at random
    points, and Lanczos can miss a zero inside a cluster of tiny eigenvalues (two bodies
    joined through one node). Those graphs, and an unconverged Lanczos run, go to the exact
    pebble game of :func:`maximal_rigid_components`. A flexible verdict is therefore always
    exact; a rigid one rests on Lanczos having found the bottom of a well-separated spectrum
    from a random start (four eigenvalues are converged, not one).

    Parameters
    ----------
    num_nodes : int
        Number of nodes; a node without edges makes the graph flexible.
    edges : array_like, shape (m, 2)
        Undirected edges, each listed once.
    dim : int
        Dimension d >= 2 of the locations (3 for cameras).
    random_seed : int
        Seed of the random point set.

    Returns
    -------
    bool

    Raises
    ------
    ValueError
        Malformed edges, ``num_nodes`` or ``dim``.

    Examples
    --------
    >>> is_parallel_rigid(4, [[0, 1], [1, 2], [2, 3], [3, 0]], dim=3)
    True
    >>> is_parallel_rigid(4, [[0, 1], [1, 2], [2, 3], [3, 0]], dim=2)
    False
    """
    edges, num_nodes, dim = check_graph(num_nodes, edges, dim)
    deg = degrees(num_nodes, edges)
    if num_nodes == 2:
        return True
    if deg.min() < 2 or connected_components(num_nodes, edges)[0] > 1:
        return False
    if (dim - 1) * edges.shape[0] < dim * num_nodes - (dim + 1):
        return False
    start = time.perf_counter()
    core_nodes, core_edges = braced_core(num_nodes, edges, peel_below=_PEEL_DEGREE_PER_DIM * dim)
    if core_nodes == 2 and len(core_edges) == 1:
        logger.info("parallel rigidity test ... done: rigid by 2-valent extensions alone")
        return True
    value = None
    if core_nodes > 2 and np.all(degrees(core_nodes, core_edges) > 0):
        value = rigidity_eigenvalue(core_nodes, core_edges, dim, random_seed)
        if value is not None and value > RIGID_EIGENVALUE_MIN:
            logger.info(
                "parallel rigidity test ... done in %.2f s: rigid, smallest eigenvalue %.3g "
                "on a core of %d of %d nodes",
                time.perf_counter() - start, value, core_nodes, num_nodes,
            )
            return True
    logger.info(
        "parallel rigidity test: smallest eigenvalue %s is no proof of rigidity; "
        "deciding by the pebble game",
        "unconverged" if value is None else f"{value:.3g}",
    )
    comps = maximal_rigid_components(num_nodes, edges, dim)
    return len(comps) == 1 and comps[0].size == num_nodes


def braced_core(num_nodes: int, edges: np.ndarray, peel_below: int) -> tuple[int, np.ndarray]:
    """Peel, one at a time, nodes whose current degree is at least 2 and below ``peel_below``.

    Putting the nodes back in reverse order adds each with edges to at least two distinct
    nodes already present, at least d copies in all: its location is then fixed by two
    non-parallel lines, so each step keeps parallel rigidity, and a rigid core proves the
    whole graph rigid. The low-degree nodes are the ones whose neighbours, at random points,
    are often nearly aligned; their tiny positive eigenvalues of W would crowd the bottom of
    the spectrum and slow, or mislead, the Lanczos search for a zero.

    Returns the number of core nodes and the core's edges relabelled to 0..core-1.
    """
    adj: list[set[int]] = [set() for _ in range(num_nodes)]
    for a, b in edges.tolist():
        adj[a].add(b)
        adj[b].add(a)
    alive = np.ones(num_nodes, dtype=bool)
    stack = [v for v in range(num_nodes) if 2 <= len(adj[v]) < peel_below]
    while stack:
        v = stack.pop()
        if not alive[v] or not 2 <= len(adj[v]) < peel_below:
            continue
        alive[v] = False
        for u in adj[v]:
            adj[u].discard(v)
            if 2 <= len(adj[u]) < peel_below:
                stack.append(u)
        adj[v] = set()
    relabel = np.cumsum(alive) - 1
    keep = alive[edges[:, 0]] & alive[edges[:, 1]]
    return int(alive.sum()), relabel[edges[keep]]
