"""The combinatorial side of parallel rigidity (seed Theorem 2.1): the (d, d+1) pebble game with
components on (d-1) copies of each edge, whose components are the maximal parallel rigid
components of the graph (Lee & Streinu, "Pebble game algorithms and sparse graphs", 2008)."""

from __future__ import annotations

import heapq
import logging
import time

import numpy as np

from ...core.graph import degrees, validate_edges

logger = logging.getLogger(__name__)


def _check_dim(dim: int) -> int:
    if isinstance(dim, bool) or int(dim) != dim or dim < 2:
        raise ValueError(
            f"dim={dim!r} but expected an integer >= 2 (parallel rigidity needs d >= 2)"
        )
    return int(dim)


def check_graph(num_nodes: int, edges: np.ndarray, dim: int) -> tuple[np.ndarray, int, int]:
    """Validated edges, node count and dimension of a rigidity query (ValueError otherwise)."""
    if num_nodes is None:
        raise ValueError("num_nodes is None but expected a positive integer")
    edges, num_nodes = validate_edges(edges, num_nodes)
    return edges, num_nodes, _check_dim(dim)


class PebbleGame:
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


def run_pebble_game(num_nodes: int, edges: np.ndarray, dim: int) -> PebbleGame:
    """Play the pebble game on every edge, in the order of :func:`_processing_order`."""
    game = PebbleGame(num_nodes, dim)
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
    edges, num_nodes, dim = check_graph(num_nodes, edges, dim)
    start = time.perf_counter()
    game = run_pebble_game(num_nodes, edges, dim)
    comps = [np.array(sorted(c), dtype=np.int64) for c in game.components.values()]
    comps.sort(key=lambda c: (-c.size, c.tolist()))
    logger.info(
        "maximal rigid components ... done in %.2f s: %d component(s), largest %d of %d nodes",
        time.perf_counter() - start, len(comps), comps[0].size if comps else 0, num_nodes,
    )
    return comps
