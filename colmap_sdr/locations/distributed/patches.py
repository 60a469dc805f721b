"""Section 3.1, second step: rigid patches, their overlaps and the patch graph G_P.

The maximal parallel rigid components of every part of the partition become the patches; G_P
joins patches sharing at least two nodes (Proposition 3.1). A disconnected G_P has the seed's
two remedies: 1-hop extensions of the patches outside its main component, or keeping the
component covering most nodes.
"""

from __future__ import annotations

import logging
from typing import Literal

import numpy as np
import scipy.sparse as sp

from ...core.graph import adjacency, connected_components, induced_edge_mask, validate_edges
from ...motion.rigidity import maximal_rigid_components
from .options import MIN_OVERLAP
from .partition import extend_by_neighbours

logger = logging.getLogger(__name__)


def patch_overlaps(patches: list[np.ndarray], num_nodes: int) -> sp.csr_matrix:
    """(P x P) sparse matrix of |P_i intersect P_j| (zero diagonal)."""
    rows = np.concatenate([np.full(p.size, i) for i, p in enumerate(patches)])
    cols = np.concatenate(patches)
    incidence = sp.csr_matrix((np.ones(cols.size), (rows, cols)), shape=(len(patches), num_nodes))
    overlap = (incidence @ incidence.T).tocsr()
    overlap.setdiag(0)
    overlap.eliminate_zeros()
    return overlap


def rigid_patches(
    num_nodes: int,
    edges: np.ndarray,
    parts: list[np.ndarray],
    *,
    dim: int = 3,
    min_patch_size: int = 4,
    disconnected: Literal["extend", "largest"] = "extend",
    max_extension_rounds: int = 3,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Rigid patches and the patch graph (section 3.1, second paragraph).

    The maximal parallel rigid components of every part's induced subgraph become the patches;
    components below ``min_patch_size`` nodes and patches contained in another are removed; the
    patch graph joins patches sharing at least two nodes. When the patch graph is disconnected
    the seed names two remedies, both available through ``disconnected``:

    - ``"extend"``: every patch outside the main component (the one covering most nodes) is
      extended by its 1-hop neighbourhood in the whole graph and replaced by the maximal rigid
      component of the extension that contains it, for up to ``max_extension_rounds`` rounds or
      until the patch graph is connected. Extended patches may exceed the partition's size bound.
      The main component's patches are left alone: growing them would enlarge the costliest
      SDRs, and the other patches grow towards them anyway.
    - ``"largest"``: the connected component covering most nodes is kept.

    ``"extend"`` falls back to ``"largest"`` when a round grows no patch (the graph itself is
    not rigid across the gap) or the rounds run out. Patches without a sufficient overlap with
    any other are removed in the end, as in the seed.

    Parameters
    ----------
    num_nodes : int
    edges : array_like, shape (m, 2)
    parts : list of ndarray
        Node sets from :func:`~.partition.partition_graph`.
    dim : int
    min_patch_size : int
    disconnected : {"extend", "largest"}
    max_extension_rounds : int

    Returns
    -------
    patches : list of ndarray of int64
        Sorted node ids of every patch kept, largest first.
    patch_edges : ndarray of int64, shape (q, 2)
        Edges (i, j), i < j, of the connected patch graph over ``patches``.
    """
    patches = _candidate_patches(num_nodes, edges, parts, dim, min_patch_size, disconnected,
                                 max_extension_rounds)
    return patch_graph(patches, num_nodes)


def rigid_patch_components(
    num_nodes: int,
    edges: np.ndarray,
    parts: list[np.ndarray],
    *,
    dim: int = 3,
    min_patch_size: int = 4,
    disconnected: Literal["extend", "largest"] = "extend",
    max_extension_rounds: int = 3,
) -> list[tuple[list[np.ndarray], np.ndarray]]:
    """The patches of :func:`rigid_patches` (same parameters), every connected component of
    the patch graph kept: ``(patches, patch_edges)`` per component
    (:func:`patch_graph_components`), the one :func:`rigid_patches` keeps first.

    Components that no remedy joins can still be stitched each on its own, in a frame of its
    own (seed section 3.1 drops them).
    """
    patches = _candidate_patches(num_nodes, edges, parts, dim, min_patch_size, disconnected,
                                 max_extension_rounds)
    return patch_graph_components(patches, num_nodes)


def _candidate_patches(
    num_nodes: int, edges: np.ndarray, parts: list[np.ndarray], dim: int, min_patch_size: int,
    disconnected: str, max_extension_rounds: int,
) -> list[np.ndarray]:
    """The rigid components of the parts, contained ones dropped, extended by the remedy."""
    if disconnected not in ("extend", "largest"):
        raise ValueError(f"disconnected={disconnected!r} but expected 'extend' or 'largest'")
    edges, num_nodes = validate_edges(edges, num_nodes)
    found: dict[tuple[int, ...], np.ndarray] = {}
    for part in parts:
        part = np.asarray(part, dtype=np.int64)
        for nodes in _rigid_components_within(part, edges, num_nodes, dim):
            if nodes.size >= min_patch_size:
                found.setdefault(tuple(nodes.tolist()), nodes)
    patches = _drop_contained(list(found.values()), num_nodes)
    if disconnected == "extend":
        patches = _extend_until_connected(num_nodes, edges, patches, dim, max_extension_rounds)
    return patches


def _rigid_components_within(
    nodes: np.ndarray, edges: np.ndarray, num_nodes: int, dim: int
) -> list[np.ndarray]:
    """Maximal rigid components (global node ids) of the subgraph induced by sorted ``nodes``."""
    inside = edges[induced_edge_mask(edges, nodes, num_nodes)]
    if inside.size == 0:
        return []
    local = np.searchsorted(nodes, inside)
    return [nodes[comp] for comp in maximal_rigid_components(nodes.size, local, dim=dim)]


def _drop_contained(patches: list[np.ndarray], num_nodes: int) -> list[np.ndarray]:
    """Distinct patches, largest first, without those contained in another.

    A subset adds no information to the stitching.
    """
    unique = {tuple(p.tolist()): p for p in patches}
    candidates = sorted(unique.values(), key=lambda p: (-p.size, p.tolist()))
    if not candidates:
        return []
    overlap = patch_overlaps(candidates, num_nodes)
    kept: list[int] = []
    for i, p in enumerate(candidates):
        row = overlap.getrow(i)
        bigger = row.indices[(row.indices < i) & (row.data >= p.size)]
        if not np.any(np.isin(bigger, kept)):
            kept.append(i)
    return [candidates[i] for i in kept]


def _patch_components(patches: list[np.ndarray], num_nodes: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Patch-graph edges (overlap >= 2), component labels, and the label covering most nodes.

    Isolated patches are components of their own and lose to any component with an edge.
    """
    overlap = sp.triu(patch_overlaps(patches, num_nodes), k=1).tocoo()
    sufficient = overlap.data >= MIN_OVERLAP
    pairs = np.stack([overlap.row[sufficient], overlap.col[sufficient]], axis=1).astype(np.int64)
    _, labels = connected_components(len(patches), pairs)
    covered = np.zeros(labels.max() + 1)
    for label in np.unique(labels):
        members = np.flatnonzero(labels == label)
        if members.size > 1:
            covered[label] = np.unique(np.concatenate([patches[i] for i in members])).size
    return pairs, labels, int(np.argmax(covered))


def _extend_until_connected(
    num_nodes: int, edges: np.ndarray, patches: list[np.ndarray], dim: int, max_rounds: int
) -> list[np.ndarray]:
    """The seed's second remedy: grow the patches outside the main component of G_P by 1 hop."""
    adj = None  # built at the first disconnected round: G_P is usually connected
    for round_ in range(max_rounds):
        if len(patches) <= 1:
            return patches
        _, labels, main = _patch_components(patches, num_nodes)
        outside = np.flatnonzero(labels != main)
        if outside.size == 0:
            return patches
        if adj is None:
            adj = adjacency(num_nodes, edges)
        grown = list(patches)
        grew = 0
        for i in outside:
            patch = patches[i]
            extended = extend_by_neighbours(patch, adj, num_nodes)
            # The patch is rigid, so it lies within one maximal rigid component of any
            # subgraph containing its edges: the component holding all of it.
            for comp in _rigid_components_within(extended, edges, num_nodes, dim):
                if comp.size > patch.size and np.all(np.isin(patch, comp, assume_unique=True)):
                    grown[i] = comp
                    grew += 1
                    break
        logger.info(
            "patch graph: %d components; extension round %d grew %d of %d patches outside the main one",
            labels.max() + 1, round_ + 1, grew, outside.size,
        )
        if grew == 0:
            break
        patches = _drop_contained(grown, num_nodes)
    return patches


def patch_graph(patches: list[np.ndarray], num_nodes: int) -> tuple[list[np.ndarray], np.ndarray]:
    """The connected patch graph G_P: edges between patches sharing at least two nodes.

    Patches without such an overlap cannot be registered (3.2) and are removed; of a
    disconnected graph the connected component covering most nodes is kept (the first remedy
    of section 3.1; :func:`rigid_patches` tries the second one first).

    Parameters
    ----------
    patches : list of ndarray
        Sorted node ids of every patch.
    num_nodes : int

    Returns
    -------
    patches : list of ndarray
        The patches kept, in their input order.
    patch_edges : ndarray of int64, shape (q, 2)
        Edges (i, j), i < j, over the returned patches.
    """
    if len(patches) <= 1:
        return list(patches), np.empty((0, 2), dtype=np.int64)
    pairs, labels, best = _patch_components(patches, num_nodes)
    if pairs.size == 0:
        logger.warning("no two of the %d rigid patches share %d nodes; keeping the largest", len(patches), MIN_OVERLAP)
        return patches[:1], np.empty((0, 2), dtype=np.int64)
    keep = np.flatnonzero(labels == best)
    if keep.size < len(patches):
        logger.warning(
            "patch graph: keeping a connected component of %d of %d patches", keep.size, len(patches)
        )
    remap = -np.ones(len(patches), dtype=np.int64)
    remap[keep] = np.arange(keep.size)
    pairs = remap[pairs]
    pairs = pairs[np.all(pairs >= 0, axis=1)]
    return [patches[i] for i in keep], pairs


def patch_graph_components(
    patches: list[np.ndarray], num_nodes: int
) -> list[tuple[list[np.ndarray], np.ndarray]]:
    """Every connected component of the patch graph G_P (overlaps of at least two nodes) as
    ``(patches, patch_edges)``, edges over the component's own patch indices; an isolated
    patch is a component of its own. First the component :func:`patch_graph` keeps, then the
    others by the nodes they cover, most first.
    """
    if len(patches) <= 1:
        return [(list(patches), np.empty((0, 2), dtype=np.int64))] if patches else []
    pairs, labels, best = _patch_components(patches, num_nodes)
    if pairs.size == 0:
        best = 0  # no overlaps: patch_graph keeps the largest patch, the first
    def covered(label: int) -> int:
        members = np.flatnonzero(labels == label)
        return np.unique(np.concatenate([patches[i] for i in members])).size
    others = sorted((label for label in np.unique(labels) if label != best),
                    key=lambda label: (-covered(label), int(label)))
    components = []
    for label in [best, *others]:
        keep = np.flatnonzero(labels == label)
        remap = -np.ones(len(patches), dtype=np.int64)
        remap[keep] = np.arange(keep.size)
        local = remap[pairs]
        components.append(([patches[i] for i in keep], local[np.all(local >= 0, axis=1)]))
    return components
