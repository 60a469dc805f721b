"""Checks and small utilities for undirected view graphs given as (m, 2) edge arrays.

Every numerical stage takes its graph as an integer array of node pairs; the checks that a
user's array is one live here, once, so every stage words its errors the same way.
"""

from __future__ import annotations

import numbers
import reprlib

import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph


def array_argument(value: object, name: str, expected: str) -> np.ndarray:
    """``value`` as a numpy array; ValueError naming ``name`` when it is none (None, ragged
    rows, other objects), which numpy would keep as an object array or refuse itself."""
    try:
        array = np.asarray(value)
    except ValueError:  # rows of different lengths
        array = np.empty((), dtype=object)
    if array.dtype == object:
        raise ValueError(f"{name}={reprlib.repr(value)} but expected {expected}")
    return array


def number_array(value: object, name: str, expected: str) -> np.ndarray:
    """``value`` as a float64 array; ValueError naming ``name`` unless it holds integers or
    floats (None, ragged rows, strings, booleans are refused, not converted)."""
    array = array_argument(value, name, expected)
    if not (np.issubdtype(array.dtype, np.integer) or np.issubdtype(array.dtype, np.floating)):
        raise ValueError(f"{name} must hold numbers, got dtype {array.dtype}")
    return array.astype(np.float64)


def validate_edges(edges: np.ndarray, num_nodes: int | None = None) -> tuple[np.ndarray, int]:
    """Check an undirected edge list and return it as int64 with the node count.

    Parameters
    ----------
    edges : array_like, shape (m, 2)
        Node index pairs. Orientation is irrelevant; (i, j) and (j, i) are the same edge.
    num_nodes : int, optional
        Number of nodes. Defaults to ``edges.max() + 1``.

    Returns
    -------
    edges : ndarray of int64, shape (m, 2)
    num_nodes : int

    Raises
    ------
    ValueError
        Not an array (None, ragged rows), wrong shape, non-integer or negative indices, indices
        not below ``num_nodes``, a ``num_nodes`` that is no positive integer, self-loops, or the
        same pair listed twice.
    """
    arr = array_argument(edges, "edges", "an (m, 2) array of node indices")
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"edges.shape={arr.shape} but expected (m, 2)")
    if arr.shape[0] == 0:
        raise ValueError("edges is empty: the graph needs at least one edge")
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.issubdtype(arr.dtype, np.floating) or not np.all(np.isfinite(arr)) or np.any(
            arr != np.round(arr)
        ):
            raise ValueError(f"edges must hold integer node indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    if arr.min() < 0:
        raise ValueError(f"edges holds a negative node index ({arr.min()})")
    inferred = int(arr.max()) + 1
    if num_nodes is None:
        num_nodes = inferred
    else:
        if isinstance(num_nodes, bool) or not isinstance(num_nodes, (numbers.Integral, float)) \
                or not float(num_nodes).is_integer() or num_nodes < 1:
            raise ValueError(f"num_nodes={num_nodes!r} but expected a positive integer")
        num_nodes = int(num_nodes)
        if inferred > num_nodes:
            raise ValueError(f"edges holds node index {inferred - 1} but num_nodes={num_nodes}")
    loops = np.flatnonzero(arr[:, 0] == arr[:, 1])
    if loops.size:
        raise ValueError(f"edge {loops[0]} is a self-loop ({arr[loops[0], 0]}, {arr[loops[0], 1]})")
    lo = np.minimum(arr[:, 0], arr[:, 1])
    hi = np.maximum(arr[:, 0], arr[:, 1])
    key = lo * num_nodes + hi
    _, first, counts = np.unique(key, return_index=True, return_counts=True)
    if np.any(counts > 1):
        dup = first[np.flatnonzero(counts > 1)[0]]
        raise ValueError(f"edge ({lo[dup]}, {hi[dup]}) is listed more than once")
    return arr, num_nodes


def adjacency(num_nodes: int, edges: np.ndarray) -> sp.csr_matrix:
    """Symmetric 0/1 adjacency matrix of an undirected graph."""
    m = edges.shape[0]
    ones = np.ones(2 * m)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return sp.csr_matrix((ones, (rows, cols)), shape=(num_nodes, num_nodes))


def weighted_laplacian(num_nodes: int, edges: np.ndarray, weights: np.ndarray) -> sp.csr_matrix:
    """Graph Laplacian sum_l w_l (e_i - e_j)(e_i - e_j)^T of edge weights w."""
    off = sp.coo_matrix((weights, (edges[:, 0], edges[:, 1])), shape=(num_nodes, num_nodes))
    off = off + off.T
    return (sp.diags(np.asarray(off.sum(axis=1)).ravel()) - off).tocsr()


def connected_components(num_nodes: int, edges: np.ndarray) -> tuple[int, np.ndarray]:
    """Number of connected components and the component label of each node."""
    count, labels = csgraph.connected_components(adjacency(num_nodes, edges), directed=False)
    return int(count), labels


def largest_connected_component(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """Sorted node ids of the largest connected component (ties: the lowest label)."""
    _, labels = connected_components(num_nodes, edges)
    sizes = np.bincount(labels)
    return np.flatnonzero(labels == int(np.argmax(sizes)))


def degrees(num_nodes: int, edges: np.ndarray) -> np.ndarray:
    """Degree of every node."""
    return np.bincount(edges.ravel(), minlength=num_nodes)


def require_connected(num_nodes: int, edges: np.ndarray) -> None:
    """Raise ValueError when a node has no edge or the graph has several components."""
    touched = np.unique(edges)
    if touched.size < num_nodes:
        # Counted from the nodes the edges touch: a count per node of a num_nodes of 10**12
        # would not fit in memory.
        gaps = np.flatnonzero(touched != np.arange(touched.size))
        first = int(gaps[0]) if gaps.size else touched.size
        raise ValueError(
            f"node {first} has no edge ({num_nodes - touched.size} isolated node(s) of "
            f"{num_nodes})"
        )
    count, labels = connected_components(num_nodes, edges)
    if count > 1:
        sizes = np.bincount(labels)
        raise ValueError(
            f"the graph is disconnected: {count} components of sizes {sorted(sizes.tolist(), reverse=True)[:5]}"
        )


def induced_edge_mask(edges: np.ndarray, nodes: np.ndarray, num_nodes: int | None = None) -> np.ndarray:
    """Boolean mask of the edges with both ends in ``nodes``.

    Parameters
    ----------
    edges : ndarray of int, shape (m, 2)
    nodes : array_like of int
        Node ids of the subgraph (any order, repeats allowed).
    num_nodes : int, optional
        Size of the node index space; defaults to one past the largest id seen.
    """
    nodes = np.asarray(nodes, dtype=np.int64)
    if edges.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    size = num_nodes if num_nodes is not None else int(max(edges.max(), nodes.max(initial=-1))) + 1
    member = np.zeros(size, dtype=bool)
    member[nodes] = True
    return member[edges[:, 0]] & member[edges[:, 1]]


def signed_incidence(num_nodes: int, edges: np.ndarray) -> sp.csr_matrix:
    """(m x n) signed incidence matrix A: row l of ``A @ x`` is ``x_i - x_j`` for edge l = (i, j)."""
    m = edges.shape[0]
    rows = np.repeat(np.arange(m), 2)
    vals = np.tile([1.0, -1.0], m)
    return sp.csr_matrix((vals, (rows, edges.ravel())), shape=(m, num_nodes))


def minimum_spanning_forest_edges(num_nodes: int, edges: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Indices of the edges of a minimum spanning forest under the given edge weights.

    Parameters
    ----------
    num_nodes : int
    edges : ndarray of int, shape (m, 2)
        Undirected edges, no pair twice (as :func:`validate_edges` checks).
    weights : ndarray, shape (m,)
        Finite weights; only their order matters.

    Returns
    -------
    ndarray of int64
        Sorted edge indices: one spanning tree per connected component.
    """
    weights = np.asarray(weights, dtype=np.float64)
    if edges.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    # csgraph reads an explicit zero as a missing edge: shifting every weight above zero keeps
    # the order, and every spanning tree has the same edge count, so the tree is the same.
    shifted = weights - weights.min() + 1.0
    lo = np.minimum(edges[:, 0], edges[:, 1])
    hi = np.maximum(edges[:, 0], edges[:, 1])
    graph = sp.csr_matrix((shifted, (lo, hi)), shape=(num_nodes, num_nodes))
    tree = csgraph.minimum_spanning_tree(graph).tocoo()
    keys = lo * num_nodes + hi
    order = np.argsort(keys)
    a, b = tree.row.astype(np.int64), tree.col.astype(np.int64)
    found = order[np.searchsorted(keys[order], np.minimum(a, b) * num_nodes + np.maximum(a, b))]
    return np.sort(found).astype(np.int64)
