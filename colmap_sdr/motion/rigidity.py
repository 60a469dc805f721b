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

This module takes numpy arrays only and never imports pycolmap.
"""

from __future__ import annotations

import heapq
import logging
import time

import numpy as np
import scipy.sparse as sp
from scipy.sparse import linalg as spla

from ..core.graph import connected_components, degrees, validate_edges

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
_RIGID_EIGENVALUE_MIN = 1e-2
# Lanczos convergence tolerance (ARPACK's, relative to the eigenvalue): the verdict needs a
# few digits of an eigenvalue of 1e-4 or more. Basis size and restart budget: well-braced
# graphs converge within 10 restarts at n = 5000; a run that needs more than the budget is
# facing a cluster of tiny eigenvalues, where no threshold can be trusted anyway.
_EIGENVALUE_TOL = 1e-6
_LANCZOS_BASIS_SIZE = 40
# Lanczos is asked for the few smallest eigenvalues, not one: with one, ARPACK can stop on a
# tiny positive eigenvalue (a nearly flexible low-degree node) before the zero of a genuine
# flex has emerged from the Krylov space; converging four leaves it the iterations to appear.
_LANCZOS_EIGENVALUES = 4
_LANCZOS_MAX_RESTARTS = 30
# Nodes of degree below this many times d are peeled off before the eigenvalue test (their
# Henneberg re-insertion keeps rigidity; see _braced_core).
_PEEL_DEGREE_PER_DIM = 3
# Up to this matrix size (d n) a dense symmetric eigensolver is fast, and it cannot miss an
# eigenvalue the way a Krylov method can.
_DENSE_EIGENSOLVER_MAX_SIZE = 600


def _check_dim(dim: int) -> int:
    if isinstance(dim, bool) or int(dim) != dim or dim < 2:
        raise ValueError(
            f"dim={dim!r} but expected an integer >= 2 (parallel rigidity needs d >= 2)"
        )
    return int(dim)


def _check_graph(num_nodes: int, edges: np.ndarray, dim: int) -> tuple[np.ndarray, int, int]:
    if num_nodes is None:
        raise ValueError("num_nodes is None but expected a positive integer")
    edges, num_nodes = validate_edges(edges, num_nodes)
    return edges, num_nodes, _check_dim(dim)


def parallel_rigidity_matrix(points: np.ndarray, edges: np.ndarray) -> sp.csr_matrix:
    """The parallel rigidity matrix R of the seed's (A.2) for a point set.

    Row block e (d rows) of ``R @ q.ravel()`` is ``(I_d - Gamma_ij) (q_i - q_j)`` with
    ``Gamma_ij`` the projector onto the line through ``p_i`` and ``p_j`` (A.1), so ``R q = 0``
    exactly when ``q`` is a parallel point formation of ``p``.

    Parameters
    ----------
    points : ndarray, shape (n, d)
        Locations ``p_i``; the endpoints of every edge must differ.
    edges : array_like, shape (m, 2)
        Node index pairs below ``n``.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (d m, d n)
        Acts on the row-major flattening ``q.ravel()`` of an (n, d) array.

    Raises
    ------
    ValueError
        Malformed points or edges, or an edge whose two points coincide.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] < 2:
        raise ValueError(f"points.shape={points.shape} but expected (n, d) with d >= 2")
    if not np.all(np.isfinite(points)):
        raise ValueError("points holds non-finite values")
    num_nodes, dim = points.shape
    edges, _ = validate_edges(edges, num_nodes)
    proj = _orthogonal_projectors(points, edges)
    m = edges.shape[0]
    # Block (e, i) is +P_e and block (e, j) is -P_e, each a dense d x d block.
    row = np.arange(m)[:, None, None] * dim + np.arange(dim)[None, :, None]
    col_i = edges[:, 0][:, None, None] * dim + np.arange(dim)[None, None, :]
    col_j = edges[:, 1][:, None, None] * dim + np.arange(dim)[None, None, :]
    rows = np.broadcast_to(row, proj.shape)
    data = np.concatenate([proj.ravel(), -proj.ravel()])
    r = np.concatenate([rows.ravel(), rows.ravel()])
    c = np.concatenate(
        [np.broadcast_to(col_i, proj.shape).ravel(), np.broadcast_to(col_j, proj.shape).ravel()]
    )
    return sp.csr_matrix((data, (r, c)), shape=(m * dim, num_nodes * dim))


def _unit_directions(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    diff = points[edges[:, 0]] - points[edges[:, 1]]
    norms = np.linalg.norm(diff, axis=1)
    if np.any(norms == 0):
        bad = int(np.flatnonzero(norms == 0)[0])
        raise ValueError(
            f"edge {bad} joins two coincident points ({edges[bad, 0]}, {edges[bad, 1]})"
        )
    return diff / norms[:, None]


def _orthogonal_projectors(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """``I - Gamma_ij`` of (A.1) for every edge, shape (m, d, d)."""
    unit = _unit_directions(points, edges)
    dim = points.shape[1]
    return np.eye(dim)[None] - unit[:, :, None] * unit[:, None, :]


def _rigidity_operator(points: np.ndarray, edges: np.ndarray) -> spla.LinearOperator:
    """W of Appendix A step 3, degree-normalized: D^-1/2 R^T R D^-1/2 + (trivial projector).

    The congruence by D^-1/2 (D: node degrees) keeps the rank of R^T R and puts its spectrum
    in [0, 2] whatever the degree spread of the graph, so one absolute threshold serves every
    graph. The trivial motions (translations u_1..u_d and the scaling p of step 2) become
    D^1/2 u_a and D^1/2 p; their orthonormal basis Q makes Q Q^T a projector, which lifts
    the (d+1)-dimensional trivial null space to eigenvalue 1.
    """
    num_nodes, dim = points.shape
    m = edges.shape[0]
    unit = _unit_directions(points, edges)
    inc = sp.csr_matrix(
        (np.concatenate([np.ones(m), -np.ones(m)]), (np.tile(np.arange(m), 2), edges.T.ravel())),
        shape=(m, num_nodes),
    )
    inc_t = inc.T.tocsr()
    inv_sqrt_deg = 1.0 / np.sqrt(degrees(num_nodes, edges).astype(float))
    trivial = np.zeros((num_nodes, dim, dim + 1))
    trivial[:, np.arange(dim), np.arange(dim)] = 1.0
    trivial[:, :, dim] = points
    trivial /= inv_sqrt_deg[:, None, None]
    basis, _ = np.linalg.qr(trivial.reshape(num_nodes * dim, dim + 1))

    def matmat(y: np.ndarray) -> np.ndarray:
        cols = y.shape[1]
        q = y.reshape(num_nodes, dim, cols) * inv_sqrt_deg[:, None, None]
        diff = (inc @ q.reshape(num_nodes, dim * cols)).reshape(m, dim, cols)
        # (A.1): the component of q_i - q_j orthogonal to the line of edge (i, j).
        diff -= unit[:, :, None] * np.einsum("ed,edk->ek", unit, diff)[:, None, :]
        out = (inc_t @ diff.reshape(m, dim * cols)).reshape(num_nodes, dim, cols)
        out *= inv_sqrt_deg[:, None, None]
        return out.reshape(num_nodes * dim, cols) + basis @ (basis.T @ y)

    size = num_nodes * dim
    return spla.LinearOperator(
        (size, size), matvec=lambda y: matmat(y.reshape(-1, 1))[:, 0], matmat=matmat, dtype=float
    )


def _rigidity_eigenvalue(
    num_nodes: int, edges: np.ndarray, dim: int, random_seed: int
) -> float | None:
    """Smallest eigenvalue of the degree-normalized W of Appendix A, step 3, or None when the
    Lanczos iteration did not converge within its budget.

    Zero up to round-off exactly when the graph is flexible (for almost every random point
    set), in (0, 1] when it is parallel rigid. Every node needs an edge.
    """
    rng = np.random.default_rng(random_seed)
    # Step 1: Gaussian points are generic with probability 1; centring makes p orthogonal
    # to the translations u_a.
    points = rng.standard_normal((num_nodes, dim))
    points -= points.mean(axis=0)
    op = _rigidity_operator(points, edges)
    size = num_nodes * dim
    if size <= _DENSE_EIGENSOLVER_MAX_SIZE:
        # In column blocks: one product with all of I would hold an (m, d, d n) array.
        eye = np.eye(size)
        dense = np.hstack([op.matmat(eye[:, i : i + 64]) for i in range(0, size, 64)])
        return max(float(np.linalg.eigvalsh((dense + dense.T) / 2)[0]), 0.0)
    try:
        values = spla.eigsh(
            op, k=_LANCZOS_EIGENVALUES, which="SA", tol=_EIGENVALUE_TOL,
            v0=rng.standard_normal(size), ncv=min(size, _LANCZOS_BASIS_SIZE),
            maxiter=_LANCZOS_MAX_RESTARTS, return_eigenvectors=False,
        )
        value = values.min()
    except spla.ArpackNoConvergence:
        return None
    return max(float(value), 0.0)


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
    edges, num_nodes, dim = _check_graph(num_nodes, edges, dim)
    deg = degrees(num_nodes, edges)
    if num_nodes == 2:
        return True
    if deg.min() < 2 or connected_components(num_nodes, edges)[0] > 1:
        return False
    if (dim - 1) * edges.shape[0] < dim * num_nodes - (dim + 1):
        return False
    start = time.perf_counter()
    core_nodes, core_edges = _braced_core(num_nodes, edges, peel_below=_PEEL_DEGREE_PER_DIM * dim)
    if core_nodes == 2 and len(core_edges) == 1:
        logger.info("parallel rigidity test ... done: rigid by 2-valent extensions alone")
        return True
    value = None
    if core_nodes > 2 and np.all(degrees(core_nodes, core_edges) > 0):
        value = _rigidity_eigenvalue(core_nodes, core_edges, dim, random_seed)
        if value is not None and value > _RIGID_EIGENVALUE_MIN:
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


def _braced_core(num_nodes: int, edges: np.ndarray, peel_below: int) -> tuple[int, np.ndarray]:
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


class _PebbleGame:
    """The (k, l) = (d, d+1) pebble game with components on (d-1) copies of each edge.

    Every node holds k pebbles, each either free or covering one accepted edge copy, which is
    then directed away from the node that covers it; so a node has at most k out-edges. An
    edge copy is independent in the count matroid of Theorem 2.1 iff l + 1 pebbles can be
    gathered on its endpoints, and (Lee & Streinu 2008, Thm. 5) iff its endpoints do not lie
    in a common component, the maximal vertex sets spanning |D'| = d|V(D')| - (d+1) accepted
    copies (equality in (2.1)). Components share at most one node (two tight sets sharing
    two nodes have a tight union), and each edge lies in exactly one of them.
    """

    def __init__(self, num_nodes: int, dim: int) -> None:
        self.k = dim
        self.l = dim + 1
        self.free = [dim] * num_nodes
        # Out-neighbours (at most k, with repeats for parallel copies) and in-neighbour counts.
        self.out: list[list[int]] = [[] for _ in range(num_nodes)]
        self.inn: list[dict[int, int]] = [{} for _ in range(num_nodes)]
        self.components: dict[int, set[int]] = {}
        self.member: list[set[int]] = [set() for _ in range(num_nodes)]
        self.next_id = 0
        self.independent = 0

    def _reverse(self, a: int, b: int) -> None:
        """Turn the edge a -> b into b -> a (its pebble moves from a to b's side)."""
        self.out[a].remove(b)
        self.out[b].append(a)
        inn_b = self.inn[b]
        if inn_b[a] == 1:
            del inn_b[a]
        else:
            inn_b[a] -= 1
        inn_a = self.inn[a]
        inn_a[b] = inn_a.get(b, 0) + 1

    def _fetch(self, start: int, blocked: tuple[int, int], seen: set[int]) -> bool:
        """Bring one free pebble to ``start`` along a directed path avoiding ``blocked``.

        ``seen`` holds the nodes already searched in vain and grows with this search, so that
        a failed search from both endpoints leaves their joint reach in it.
        """
        free, out = self.free, self.out
        parent = {start: start}
        stack = [start]
        seen.add(start)
        while stack:
            a = stack.pop()
            for b in out[a]:
                if b in seen:
                    continue
                seen.add(b)
                parent[b] = a
                if free[b] > 0 and b not in blocked:
                    # Reverse the path start -> ... -> b: the pebble on b covers its last
                    # edge, and every edge's pebble shifts one node back towards start.
                    free[b] -= 1
                    free[start] += 1
                    while b != start:
                        a = parent[b]
                        self._reverse(a, b)
                        b = a
                    return True
                stack.append(b)
        return False

    def _gather(self, u: int, v: int, target: int) -> bool:
        """Gather ``target`` free pebbles on u and v together; False when impossible."""
        free = self.free
        blocked = (u, v)
        for node, cap in ((u, self.k), (v, self.k)):
            while free[u] + free[v] < target and free[node] < cap:
                seen = {u, v}
                if not self._fetch(node, blocked, seen):
                    break
        return free[u] + free[v] >= target

    def share_component(self, u: int, v: int) -> bool:
        return not self.member[u].isdisjoint(self.member[v])

    def add_copy(self, u: int, v: int) -> bool:
        """Offer one copy of edge (u, v); True when it is independent and was accepted."""
        if self.share_component(u, v):
            return False
        if not self._gather(u, v, self.l + 1):
            # Unreachable while the components are exact; kept so that a copy is never
            # accepted without its l + 1 pebbles.
            return False
        if self.free[u] == 0:
            u, v = v, u
        self.free[u] -= 1
        self.out[u].append(v)
        self.inn[v][u] = self.inn[v].get(u, 0) + 1
        self.independent += 1
        self._detect_component(u, v)
        return True

    def _detect_component(self, u: int, v: int) -> None:
        """Record the component that the copy just accepted on (u, v) may have closed."""
        free = self.free
        if free[u] + free[v] > self.l or self._close_locally(u, v) or self._close_locally(v, u):
            return
        reach = {u, v}
        for node in (u, v):
            if free[node] < self.k and self._fetch(node, (u, v), reach):
                return
        # No free pebble outside u, v is reachable: Reach(u, v) is closed with exactly l free
        # pebbles, hence tight. The component is the largest closed set around it without other
        # free pebbles: the nodes that reach it through pebble-less nodes only, less those
        # with an out-edge leading elsewhere (they reach a free pebble).
        inn, out = self.inn, self.out
        region = set(reach)
        queue = list(reach)
        while queue:
            b = queue.pop()
            for a in inn[b]:
                if a not in region and free[a] == 0:
                    region.add(a)
                    queue.append(a)
        bad = [a for a in region if a not in reach and not region.issuperset(out[a])]
        excluded = set(bad)
        while bad:
            b = bad.pop()
            for a in inn[b]:
                if a in region and a not in excluded and a not in reach:
                    excluded.add(a)
                    bad.append(a)
        self._record(region - excluded)

    def _close_locally(self, a: int, b: int) -> bool:
        """Settle the detection without a search when node a's accepted copies decide it.

        With c copies at a, all to nodes inside some set S, a tight set T = S + {a} leaves
        T - {a} with d|T - a| - l + (d - c) copies, so (2.1) needs c >= d unless T = {a, b}.
        Hence c = d - 1 copies all on (a, b) close exactly the component {a, b}; and c = d
        copies all into one component B that holds b close exactly B + {a} (a larger tight
        set minus a would be tight and contain B, against B's maximality). This is the common
        case of a node joining a rigid body, which then costs no search of the body.
        """
        out, inn = self.out[a], self.inn[a]
        copies = len(out) + sum(inn.values())
        if copies == self.k - 1 and set(out) <= {b} and inn.keys() <= {b}:
            self._record({a, b})
            return True
        if copies != self.k:
            return False
        neighbours = set(out) | inn.keys()
        common = set.intersection(*(self.member[x] for x in neighbours))
        if not common:
            return False
        # Two or more distinct neighbours (at most d - 1 copies per pair) share at most one
        # component.
        (keep,) = common
        body = self.components[keep]
        for c in list(self.member[a]):
            if any(x != a and x in body for x in self.components[c]):
                for x in self.components.pop(c):
                    self.member[x].discard(c)
        body.add(a)
        self.member[a].add(keep)
        return True

    def _record(self, nodes: set[int]) -> None:
        """Add a new maximal component, absorbing the old ones it contains."""
        counts: dict[int, int] = {}
        for x in nodes:
            for c in self.member[x]:
                counts[c] = counts.get(c, 0) + 1
        # An old component sharing two nodes with the new one has a tight union with it, so
        # by maximality it lies inside; the largest is kept and grown in place.
        absorbed = [c for c, shared in counts.items() if shared >= 2]
        keep = max(absorbed, key=lambda c: len(self.components[c]), default=None)
        if keep is None:
            keep = self.next_id
            self.next_id += 1
            self.components[keep] = set()
        for c in absorbed:
            if c != keep:
                for x in self.components.pop(c):
                    self.member[x].discard(c)
        body = self.components[keep]
        for x in nodes - body:
            self.member[x].add(keep)
        body |= nodes


def _processing_order(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """Edge order for the pebble game: nodes by maximum cardinality search, each node's edges
    to the nodes before it when it is reached.

    The components do not depend on the order; this one lets each new node join the rigid
    body around it with all its edges at once, so most later copies are rejected by the O(1)
    component check instead of a pebble search.
    """
    adj = [[] for _ in range(num_nodes)]
    for i, (a, b) in enumerate(edges.tolist()):
        adj[a].append((b, i))
        adj[b].append((a, i))
    count = [0] * num_nodes
    done = [False] * num_nodes
    order: list[int] = []
    deg = degrees(num_nodes, edges)
    heap: list[tuple[int, int]] = []
    for root in np.argsort(-deg, kind="stable").tolist():
        if done[root]:
            continue
        heap.append((0, root))
        while heap:
            neg, a = heapq.heappop(heap)
            if done[a] or -neg != count[a]:
                continue
            done[a] = True
            for b, i in adj[a]:
                if done[b]:
                    order.append(i)
                else:
                    count[b] += 1
                    heapq.heappush(heap, (-count[b], b))
    return np.asarray(order, dtype=np.int64)


def _pebble_game(num_nodes: int, edges: np.ndarray, dim: int) -> _PebbleGame:
    game = _PebbleGame(num_nodes, dim)
    for i in _processing_order(num_nodes, edges).tolist():
        a, b = int(edges[i, 0]), int(edges[i, 1])
        for _ in range(dim - 1):
            if not game.add_copy(a, b):
                break
    return game


def maximal_rigid_components(num_nodes: int, edges: np.ndarray, dim: int = 3) -> list[np.ndarray]:
    """All maximal parallel rigid components of a graph in R^d (seed section 2.1, Figure 4b).

    A component is a maximal node set whose induced subgraph is generically parallel rigid;
    a single edge is rigid, so every edge lies in exactly one component, and two components
    share at most one node. Computed exactly (integer arithmetic) by the pebble game on the
    (d-1)-fold edge multigraph of Theorem 2.1, in O(n m) time at worst.

    Parameters
    ----------
    num_nodes : int
        Number of nodes; nodes without edges belong to no component.
    edges : array_like, shape (m, 2)
        Undirected edges, each listed once.
    dim : int
        Dimension d >= 2 of the locations (3 for cameras).

    Returns
    -------
    list of ndarray of int64
        Every component with at least 2 nodes as a sorted array of node ids, largest first
        (ties broken by the smallest node ids). The graph is parallel rigid exactly when the
        list is one array of all ``num_nodes`` nodes.

    Raises
    ------
    ValueError
        Malformed edges, ``num_nodes`` or ``dim``.

    Examples
    --------
    >>> comps = maximal_rigid_components(5, [[0, 1], [0, 2], [1, 2], [2, 3], [2, 4], [3, 4]], dim=2)
    >>> [c.tolist() for c in comps]
    [[0, 1, 2], [2, 3, 4]]
    """
    edges, num_nodes, dim = _check_graph(num_nodes, edges, dim)
    start = time.perf_counter()
    game = _pebble_game(num_nodes, edges, dim)
    comps = [np.array(sorted(c), dtype=np.int64) for c in game.components.values()]
    comps.sort(key=lambda c: (-c.size, c.tolist()))
    logger.info(
        "maximal rigid components ... done in %.2f s: %d component(s), largest %d of %d nodes",
        time.perf_counter() - start, len(comps), comps[0].size if comps else 0, num_nodes,
    )
    return comps
