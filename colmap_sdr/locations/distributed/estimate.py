"""Distributed SDR for large view graphs: seed section 3 and Table 1, step 9'.

The parallel rigid graph is cut into overlapping rigid patches (section 3.1), the SDR (2.6) is
solved on every patch independently (in a process pool or on a Dask cluster), the patches'
unknown negations are fixed by the pairwise registrations (3.2) and the eigenvector method over
Z2, and the sign-corrected patches are stitched by the second-order cone program (3.3).
Proposition 3.1: on noiseless local coordinates and a connected patch graph whose edges are the
overlaps of at least two nodes, the stitched locations are congruent to the truth.

Partitioning (section 3.1). The seed bisects recursively with the spectral clustering of Ng,
Jordan & Weiss and extends every part by its full 1-hop neighbourhood, keeping extended parts
of at most ``N_max`` nodes. On the well-mixed graphs of the seed's own experiments (average
degree n/4, section 5.1) one node's neighbourhood alone exceeds ``N_max`` = 70 at n = 200, so
the literal rule never terminates. Our reading keeps the rule where it applies and otherwise
bounds the extension: a part whose full neighbourhood fits becomes a patch as in the seed; a
part of at most ``core_fraction * max_patch_size`` nodes stops being bisected and is extended
by its best-connected 1-hop neighbours (most edges into the part) up to ``max_patch_size``.
At n = 200, ``N_max`` = 70 this gives the seed's eight patches (cores of 25 nodes).

This module takes numpy arrays only and never imports pycolmap.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Literal

import clarabel
import numpy as np
import scipy.sparse as sp
from scipy.cluster.vq import kmeans2
from scipy.sparse import linalg as spla
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from ...core.graph import adjacency, connected_components, validate_edges
from ...core.status import Status
from ..estimate import estimate_locations
from ..problem import LocationOptions, LocationProblem, LocationResult
from ...motion.rigidity import maximal_rigid_components
from ..clarabel import _STATUS as _CLARABEL_STATUS  # Clarabel's status names, mapped once
from ..clarabel import solve_linear_conic

logger = logging.getLogger(__name__)

# A patch needs at least two nodes shared with a neighbour (Proposition 3.1) and enough nodes of
# its own for a meaningful SDR; a single edge is rigid but carries no scale information.
_MIN_OVERLAP = 2
# Dense eigensolvers are exact and fast up to this many rows (spectral bisection, EVM).
_DENSE_EIG_MAX = 400

PatchSolver = Callable[[np.ndarray, np.ndarray, int, LocationOptions], LocationResult]


@dataclass(kw_only=True)
class DistributedOptions:
    """Options of :func:`estimate_locations_distributed`."""

    max_patch_size: int = 150  # N_max of section 3.1: the most nodes in one patch SDR
    # Parts of at most this fraction of max_patch_size stop being bisected and are extended by
    # their best-connected neighbours; the rest of the budget is overlap with other patches.
    core_fraction: float = 0.5
    min_patch_size: int = 4  # rigid components with fewer nodes are not used as patches
    # A disconnected patch graph G_P (section 3.1): "extend" grows the patches outside its main
    # component by their 1-hop neighbourhoods until G_P is connected (falling back to "largest"
    # when that stops helping); "largest" keeps the component covering most nodes at once.
    disconnected_patch_graph: Literal["extend", "largest"] = "extend"
    max_extension_rounds: int = 3  # 1-hop extensions tried before falling back to "largest"
    local: LocationOptions = field(default_factory=LocationOptions)  # SDR (2.6) per patch
    executor: Literal["process", "dask", "serial"] = "process"  # where the patch SDRs run
    num_workers: int | None = None  # process pool size; None: all cores
    scheduler_address: str | None = None  # Dask scheduler, e.g. "tcp://host:8786"
    client: Any | None = None  # a dask.distributed.Client; takes precedence over the address
    max_retries: int = 2  # resubmissions of a patch whose worker raised or was lost
    # BLAS/OpenMP threads inside one patch SDR. The executor already runs one patch per core;
    # letting every worker's BLAS spawn a thread per core as well oversubscribes the machine
    # (measured: n = 1000, 19 patches, 2 cores: 72.5 s with the BLAS default, 12.0 s with 1).
    # None leaves the libraries' own setting.
    threads_per_patch: int | None = 1
    show_progress: bool = True  # tqdm bar over the patch SDRs
    random_seed: int = 0  # seeds the k-means of the spectral bisection
    stitch_tolerance: float = 1e-8  # Clarabel's gap and feasibility tolerances for (3.3)
    # Replaces estimate_locations for the patch SDRs (same signature); a test hook for failing
    # workers. Must be picklable for the process and Dask executors.
    patch_solver: PatchSolver | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.max_patch_size, (int, np.integer)) or self.max_patch_size < 2 * _MIN_OVERLAP:
            raise ValueError(f"max_patch_size={self.max_patch_size!r} but expected an integer >= 4")
        if not 0.0 < float(self.core_fraction) < 1.0:
            raise ValueError(f"core_fraction={self.core_fraction!r} but expected a number in (0, 1)")
        if not isinstance(self.min_patch_size, (int, np.integer)) or self.min_patch_size < 3:
            raise ValueError(f"min_patch_size={self.min_patch_size!r} but expected an integer >= 3")
        if self.executor not in ("process", "dask", "serial"):
            raise ValueError(f"executor={self.executor!r} but expected 'process', 'dask' or 'serial'")
        if self.num_workers is not None and (not isinstance(self.num_workers, int) or self.num_workers < 1):
            raise ValueError(f"num_workers={self.num_workers!r} but expected None or a positive integer")
        if self.threads_per_patch is not None and (
            not isinstance(self.threads_per_patch, int) or self.threads_per_patch < 1
        ):
            raise ValueError(f"threads_per_patch={self.threads_per_patch!r} but expected None or a positive integer")
        if self.disconnected_patch_graph not in ("extend", "largest"):
            raise ValueError(
                f"disconnected_patch_graph={self.disconnected_patch_graph!r} but expected 'extend' or 'largest'"
            )
        if not isinstance(self.max_extension_rounds, int) or self.max_extension_rounds < 0:
            raise ValueError(f"max_extension_rounds={self.max_extension_rounds!r} but expected a non-negative integer")
        if not isinstance(self.max_retries, int) or self.max_retries < 0:
            raise ValueError(f"max_retries={self.max_retries!r} but expected a non-negative integer")
        if self.executor == "dask" and self.client is None and not self.scheduler_address:
            raise ValueError("executor='dask' needs a scheduler_address or a client")


@dataclass(frozen=True)
class StitchResult:
    """The solution of the stitching program (3.3)."""

    locations: np.ndarray  # (N, d) global locations of the covered nodes, in ``nodes`` order
    nodes: np.ndarray  # node ids, sorted
    scales: np.ndarray  # (P,) c^i >= 1 of the sign-corrected patches
    translations: np.ndarray  # (P, d) t^i
    objective: float  # sum of the unsquared residual norms (3.3a)
    status: Status
    iterations: int


@dataclass(frozen=True)
class DistributedResult:
    """Estimated locations of the distributed SDR and how they were obtained."""

    locations: np.ndarray  # (n, d), centred over the located nodes; NaN rows for ``dropped``
    dropped: np.ndarray  # node ids outside every usable patch
    patches: list[np.ndarray]  # node ids of every patch that entered the stitching
    patch_signs: np.ndarray  # (P,) z^i from the EVM
    patch_scales: np.ndarray  # (P,) c^i of (3.3), signed: z^i c^i
    patch_results: list[LocationResult]  # the local SDR of every stitched patch
    # SOLVED: every patch and the stitching solved, every node located; PARTIAL: some nodes are
    # NaN (listed in ``dropped``); NUMERICAL_ERROR: the stitching program failed.
    status: Status
    stitch_status: Status
    timings: dict[str, float]  # seconds per stage: partition, rigid_patches, patch_sdrs, signs, stitching
    num_failed_patches: int = 0  # patches whose SDR raised on every try

    @property
    def certified(self) -> list[bool | None]:
        """The optimality certificate of every patch SDR (low-rank solver only)."""
        return [r.certified for r in self.patch_results]


# ------------------------------------------------------------------------------------------
# 3.1 partitioning


def _bisect(nodes: np.ndarray, adj: sp.csr_matrix, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Split ``nodes`` in two by the spectral clustering of Ng, Jordan & Weiss (k = 2)."""
    sub = adj[nodes][:, nodes]
    deg = np.asarray(sub.sum(axis=1)).ravel()
    inv_sqrt = 1.0 / np.sqrt(np.maximum(deg, 1.0))
    # NJW: the two leading eigenvectors of D^-1/2 A D^-1/2, rows normalised, then k-means.
    norm_adj = sp.diags(inv_sqrt) @ sub @ sp.diags(inv_sqrt)
    if nodes.size <= _DENSE_EIG_MAX:
        _, vecs = np.linalg.eigh(norm_adj.toarray())
        vecs = vecs[:, -2:]
    else:
        v0 = rng.standard_normal(nodes.size)
        _, vecs = spla.eigsh(norm_adj.tocsr(), k=2, which="LA", v0=v0)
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


def _extend(core: np.ndarray, adj: sp.csr_matrix, budget: int) -> np.ndarray:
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
    if max_patch_size < 2 * _MIN_OVERLAP:
        raise ValueError(f"max_patch_size={max_patch_size} but expected >= {2 * _MIN_OVERLAP}")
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
            full = _extend(half, adj, num_nodes)
            if full.size <= max_patch_size:
                parts.append(full)
            elif half.size <= core_max:
                parts.append(_extend(half, adj, max_patch_size))
            else:
                pending.append(half)
    return parts


# ------------------------------------------------------------------------------------------
# rigid patches and the patch graph


def _induced(nodes: np.ndarray, edges: np.ndarray, member: np.ndarray) -> np.ndarray:
    """Indices of the edges with both ends in ``nodes`` (``member`` is a scratch bool array)."""
    member[:] = False
    member[nodes] = True
    return np.flatnonzero(member[edges[:, 0]] & member[edges[:, 1]])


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
        Node sets from :func:`partition_graph`.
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
    if disconnected not in ("extend", "largest"):
        raise ValueError(f"disconnected={disconnected!r} but expected 'extend' or 'largest'")
    edges, num_nodes = validate_edges(edges, num_nodes)
    member = np.zeros(num_nodes, dtype=bool)
    found: dict[tuple[int, ...], np.ndarray] = {}
    for part in parts:
        part = np.asarray(part, dtype=np.int64)
        for nodes in _rigid_components_within(part, edges, member, dim):
            if nodes.size >= min_patch_size:
                found.setdefault(tuple(nodes.tolist()), nodes)
    patches = _drop_contained(list(found.values()), num_nodes)
    if disconnected == "extend":
        patches = _extend_until_connected(num_nodes, edges, patches, dim, max_extension_rounds)
    return patch_graph(patches, num_nodes)


def _rigid_components_within(
    nodes: np.ndarray, edges: np.ndarray, member: np.ndarray, dim: int
) -> list[np.ndarray]:
    """Maximal rigid components (global node ids) of the subgraph induced by sorted ``nodes``."""
    inside = edges[_induced(nodes, edges, member)]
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
    sufficient = overlap.data >= _MIN_OVERLAP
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
    adj = member = None  # built at the first disconnected round: G_P is usually connected
    for round_ in range(max_rounds):
        if len(patches) <= 1:
            return patches
        _, labels, main = _patch_components(patches, num_nodes)
        outside = np.flatnonzero(labels != main)
        if outside.size == 0:
            return patches
        if adj is None:
            adj = adjacency(num_nodes, edges)
            member = np.zeros(num_nodes, dtype=bool)
        grown = list(patches)
        grew = 0
        for i in outside:
            patch = patches[i]
            extended = _extend(patch, adj, num_nodes)
            # The patch is rigid, so it lies within one maximal rigid component of any
            # subgraph containing its edges: the component holding all of it.
            for comp in _rigid_components_within(extended, edges, member, dim):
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
        logger.warning("no two of the %d rigid patches share %d nodes; keeping the largest", len(patches), _MIN_OVERLAP)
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


# ------------------------------------------------------------------------------------------
# 3.2 signs


def pairwise_patch_signs(
    patches: list[np.ndarray],
    local_coordinates: list[np.ndarray],
    patch_edges: np.ndarray,
) -> np.ndarray:
    """Relative signs z^ij = sign(c^ij*) of the registrations (3.2), by their closed form.

    For the overlap K = P_i intersect P_j, (3.2) is least squares in (c^ij, t^ij); with both
    point sets centred over K, c^ij* = <t^i_K - mean, t^j_K - mean> / ||t^j_K - mean||^2.

    Parameters
    ----------
    patches : list of ndarray
        Sorted node ids of every patch.
    local_coordinates : list of ndarray, shape (|P_i|, d)
        Row r of ``local_coordinates[i]`` is node ``patches[i][r]`` in patch i's frame.
    patch_edges : ndarray, shape (q, 2)

    Returns
    -------
    ndarray, shape (q,)
        +1 or -1 per patch edge (+1 when c^ij* is exactly zero).
    """
    signs = np.ones(len(patch_edges))
    for e, (i, j) in enumerate(np.asarray(patch_edges, dtype=np.int64)):
        common, ri, rj = np.intersect1d(patches[i], patches[j], assume_unique=True, return_indices=True)
        if common.size < _MIN_OVERLAP:
            raise ValueError(f"patches {i} and {j} share {common.size} node(s) but (3.2) needs >= 2")
        a = local_coordinates[i][ri]
        b = local_coordinates[j][rj]
        a = a - a.mean(axis=0)
        b = b - b.mean(axis=0)
        signs[e] = -1.0 if float(np.sum(a * b)) < 0 else 1.0
    return signs


def synchronize_signs(num_patches: int, patch_edges: np.ndarray, pairwise: np.ndarray) -> np.ndarray:
    """Patch signs z^i from relative signs z^ij by the eigenvector method over Z2.

    The signs of the leading eigenvector of the symmetric matrix with entries z^ij on the patch
    graph's edges maximise, in relaxation, the number of satisfied z^i z^j = z^ij; the global
    sign is fixed so that z^0 = +1.

    Parameters
    ----------
    num_patches : int
    patch_edges : ndarray, shape (q, 2)
    pairwise : ndarray, shape (q,)

    Returns
    -------
    ndarray, shape (num_patches,)
        +1 or -1 per patch.
    """
    patch_edges = np.asarray(patch_edges, dtype=np.int64).reshape(-1, 2)
    pairwise = np.asarray(pairwise, dtype=float)
    if pairwise.shape != (patch_edges.shape[0],):
        raise ValueError(f"{pairwise.shape=} but expected ({patch_edges.shape[0]},)")
    if num_patches == 1 or patch_edges.size == 0:
        return np.ones(num_patches)
    z = sp.coo_matrix((pairwise, (patch_edges[:, 0], patch_edges[:, 1])), shape=(num_patches,) * 2)
    z = (z + z.T).tocsr()
    if num_patches <= _DENSE_EIG_MAX:
        _, vecs = np.linalg.eigh(z.toarray())
        lead = vecs[:, -1]
    else:
        _, vecs = spla.eigsh(z, k=1, which="LA", v0=np.ones(num_patches))
        lead = vecs[:, 0]
    signs = np.where(lead >= 0, 1.0, -1.0)
    return signs * signs[0]


# ------------------------------------------------------------------------------------------
# 3.3 stitching

def stitch_patches(
    patches: list[np.ndarray],
    local_coordinates: list[np.ndarray],
    signs: np.ndarray,
    *,
    tolerance: float = 1e-8,
) -> StitchResult:
    """Global locations from sign-corrected patches by the convex program (3.3) with Clarabel.

    min sum_i sum_{k in P_i} || t_k - (c^i z^i t^i_k + t^i) ||_2  subject to  c^i >= 1.

    Variables x = [t_k (N d), c^i (P), t^i (P d)]; every residual is a second-order cone
    (u_ik, r_ik) with the epigraph u_ik >= ||r_ik|| appended to x. The global translation is
    fixed by t^0 = 0, which changes no minimiser's shape (the cost is translation invariant).

    Parameters
    ----------
    patches : list of ndarray
        Sorted node ids of every patch.
    local_coordinates : list of ndarray, shape (|P_i|, d)
    signs : ndarray, shape (P,)
        z^i from :func:`synchronize_signs`.
    tolerance : float
        Clarabel's gap and feasibility tolerances.

    Returns
    -------
    StitchResult
    """
    num_patches = len(patches)
    if num_patches == 0 or len(local_coordinates) != num_patches or np.shape(signs) != (num_patches,):
        raise ValueError(
            f"{num_patches} patches, {len(local_coordinates)} local coordinate sets and "
            f"{np.shape(signs)=}: expected one of each per patch, at least one patch"
        )
    nodes = np.unique(np.concatenate(patches))
    dim = local_coordinates[0].shape[1]
    n_loc = nodes.size
    col_c = n_loc * dim  # c^i columns follow the t_k columns
    col_t = col_c + num_patches  # then t^i for i >= 1
    num_terms = sum(p.size for p in patches)
    col_u = col_t + (num_patches - 1) * dim  # then one epigraph variable per residual
    nvar = col_u + num_terms
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    term = 0
    offsets = np.arange(dim)
    for i, (patch, coords) in enumerate(zip(patches, local_coordinates)):
        k = np.searchsorted(nodes, patch)
        size = patch.size
        cone_base = (term + np.arange(size)) * (dim + 1)  # first row of each cone
        # Cone rows s = b - A x with s = (u_ik, t_k - c^i z^i that_k - t^i), b = 0.
        rows.append(cone_base)
        cols.append(col_u + term + np.arange(size))
        vals.append(-np.ones(size))
        r = (cone_base[:, None] + 1 + offsets[None, :]).ravel()
        rows.append(r)
        cols.append((k[:, None] * dim + offsets[None, :]).ravel())
        vals.append(-np.ones(size * dim))
        rows.append(r)
        cols.append(np.full(size * dim, col_c + i))
        vals.append((signs[i] * coords).ravel())
        if i > 0:
            rows.append(r)
            cols.append(np.tile(col_t + (i - 1) * dim + offsets, size))
            vals.append(np.ones(size * dim))
        term += size
    soc_rows = num_terms * (dim + 1)
    # (3.3b) c^i >= 1 as s = c^i - 1 >= 0, i.e. A = -e_c, b = -1.
    rows.append(soc_rows + np.arange(num_patches))
    cols.append(col_c + np.arange(num_patches))
    vals.append(-np.ones(num_patches))
    a_mat = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(soc_rows + num_patches, nvar),
    )
    b = np.concatenate([np.zeros(soc_rows), -np.ones(num_patches)])
    q = np.zeros(nvar)
    q[col_u:] = 1.0  # (3.3a)
    cones = [clarabel.SecondOrderConeT(dim + 1)] * num_terms + [clarabel.NonnegativeConeT(num_patches)]
    sol = solve_linear_conic(q, a_mat, b, cones, tolerance)
    status = _CLARABEL_STATUS.get(str(sol.status), Status.NUMERICAL_ERROR)
    x = np.asarray(sol.x)
    translations = np.zeros((num_patches, dim))
    translations[1:] = x[col_t:col_u].reshape(num_patches - 1, dim)
    return StitchResult(
        locations=x[:col_c].reshape(n_loc, dim),
        nodes=nodes,
        scales=x[col_c:col_t].copy(),
        translations=translations,
        objective=float(np.sum(x[col_u:])),
        status=status,
        iterations=int(sol.iterations),
    )


# ------------------------------------------------------------------------------------------
# executors


def _solve_patch(
    solver: PatchSolver | None,
    edges: np.ndarray,
    directions: np.ndarray,
    num_nodes: int,
    options: LocationOptions,
    threads: int | None,
) -> LocationResult:
    """One patch SDR; module level so that process pools and Dask can pickle it."""
    with threadpool_limits(limits=threads):
        return (solver or estimate_locations)(edges, directions, num_nodes, options)


def _run_process_pool(tasks: list[tuple], options: DistributedOptions, bar: tqdm) -> list[LocationResult | None]:
    """Run the tasks in a process pool, resubmitting failures; a broken pool is rebuilt."""
    results: list[LocationResult | None] = [None] * len(tasks)
    tries = [0] * len(tasks)
    todo = list(range(len(tasks)))
    workers = options.num_workers or os.cpu_count() or 1
    while todo:
        retry: list[int] = []
        with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo))) as pool:
            futures = {pool.submit(_solve_patch, *tasks[i]): i for i in todo}
            for future in cf.as_completed(futures):
                i = futures[future]
                try:
                    results[i] = future.result()
                    bar.update(1)
                except Exception as exc:  # noqa: BLE001 - a worker's failure is retried, not fatal
                    tries[i] += 1
                    _log_failure(i, tries[i], options.max_retries, exc)
                    if tries[i] <= options.max_retries:
                        retry.append(i)
                    else:
                        bar.update(1)
        todo = sorted(retry)
    return results


def _run_dask(tasks: list[tuple], options: DistributedOptions, bar: tqdm) -> list[LocationResult | None]:
    """Run the tasks on a Dask cluster with the same retry rule as the process pool."""
    from dask.distributed import Client, as_completed

    client = options.client
    own = client is None
    if own:
        client = Client(options.scheduler_address)
    try:
        results: list[LocationResult | None] = [None] * len(tasks)
        tries = [0] * len(tasks)
        # pure=False: a retried patch must run again, not reuse the failed key.
        futures = {client.submit(_solve_patch, *tasks[i], pure=False): i for i in range(len(tasks))}
        queue = as_completed(list(futures))
        for future in queue:
            i = futures.pop(future)
            try:
                results[i] = future.result()
                bar.update(1)
            except Exception as exc:  # noqa: BLE001 - includes a lost worker (KilledWorker)
                tries[i] += 1
                _log_failure(i, tries[i], options.max_retries, exc)
                if tries[i] <= options.max_retries:
                    again = client.submit(_solve_patch, *tasks[i], pure=False)
                    futures[again] = i
                    queue.add(again)
                else:
                    bar.update(1)
        return results
    finally:
        if own:
            client.close()


def _run_serial(tasks: list[tuple], options: DistributedOptions, bar: tqdm) -> list[LocationResult | None]:
    """Run the tasks one after the other in this process, with the same retry rule."""
    results: list[LocationResult | None] = [None] * len(tasks)
    for i, task in enumerate(tasks):
        for attempt in range(1, options.max_retries + 2):
            try:
                results[i] = _solve_patch(*task)
                break
            except Exception as exc:  # noqa: BLE001 - same rule as the parallel executors
                _log_failure(i, attempt, options.max_retries, exc)
        bar.update(1)
    return results


def _log_failure(patch: int, attempt: int, max_retries: int, exc: BaseException) -> None:
    if attempt <= max_retries:
        logger.warning("patch %d: SDR failed (%s: %s); retry %d of %d", patch, type(exc).__name__, exc, attempt, max_retries)
    else:
        logger.warning("patch %d: SDR failed %d times (%s: %s); patch dropped", patch, attempt, type(exc).__name__, exc)


_EXECUTORS = {"process": _run_process_pool, "dask": _run_dask, "serial": _run_serial}


def solve_patches(
    edges: np.ndarray,
    directions: np.ndarray,
    patches: list[np.ndarray],
    options: DistributedOptions,
) -> list[LocationResult | None]:
    """The SDR (2.6) of every patch's induced subgraph, through the chosen executor.

    Returns one result per patch in patch order; None for a patch that failed on all
    ``1 + max_retries`` tries. The process pool, Dask and serial runs give the same results
    (the patch SDR is deterministic for fixed options).
    """
    num_nodes = int(max(p.max() for p in patches)) + 1 if patches else 0
    num_nodes = max(num_nodes, int(edges.max()) + 1)
    member = np.zeros(num_nodes, dtype=bool)
    tasks = []
    for patch in patches:
        inside = _induced(patch, edges, member)
        local = np.searchsorted(patch, edges[inside])
        tasks.append(
            (options.patch_solver, local, directions[inside], int(patch.size), options.local, options.threads_per_patch)
        )
    executor = options.executor
    if executor == "process" and (options.num_workers == 1 or len(tasks) == 1):
        executor = "serial"  # a pool of one only adds start-up and pickling
    with tqdm(total=len(tasks), desc="patch SDRs", unit="patch", disable=not options.show_progress) as bar:
        return _EXECUTORS[executor](tasks, options, bar)


# ------------------------------------------------------------------------------------------
# the pipeline


def _unit_rms(locations: np.ndarray) -> np.ndarray:
    """Centred and scaled to unit RMS radius: patches enter (3.3) on a common scale."""
    centred = locations - locations.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
    return centred / rms if rms > 0 else centred


def estimate_locations_distributed(
    edges: np.ndarray,
    directions: np.ndarray,
    num_nodes: int | None = None,
    options: DistributedOptions | None = None,
) -> DistributedResult:
    """Estimate locations from pairwise lines by the distributed SDR of seed section 3.

    Parameters
    ----------
    edges : array_like, shape (m, 2)
        Node pairs of a connected (ideally parallel rigid) graph.
    directions : array_like, shape (m, d)
        Vectors along ``t_i - t_j`` per edge; normalised here, sign ignored.
    num_nodes : int, optional
        Defaults to ``edges.max() + 1``.
    options : DistributedOptions, optional

    Returns
    -------
    DistributedResult
        ``locations`` up to a global translation, scale and sign; rows of nodes outside every
        usable patch are NaN and listed in ``dropped``.

    Examples
    --------
    >>> import numpy as np
    >>> from colmap_sdr import estimate_locations_distributed, DistributedOptions, nrmse
    >>> from colmap_sdr.synthetic import erdos_renyi_edges
    >>> rng = np.random.default_rng(0)
    >>> t = rng.normal(size=(60, 3))
    >>> edges = erdos_renyi_edges(60, 20, rng)
    >>> opts = DistributedOptions(max_patch_size=30, executor="serial", show_progress=False)
    >>> result = estimate_locations_distributed(edges, t[edges[:, 0]] - t[edges[:, 1]], 60, opts)
    >>> bool(nrmse(result.locations, t) < 1e-4)
    True
    """
    options = options or DistributedOptions()
    if num_nodes is None:
        num_nodes = int(np.max(np.asarray(edges))) + 1 if np.size(edges) else 0
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=num_nodes)
    edges, directions, n, dim = problem.edges, problem.directions, problem.num_nodes, problem.dim
    rng = np.random.default_rng(options.random_seed)
    timings: dict[str, float] = {}

    start = time.perf_counter()
    parts = partition_graph(n, edges, options.max_patch_size, rng, core_fraction=options.core_fraction)
    timings["partition"] = time.perf_counter() - start
    logger.info("partition ... done in %.2f s: %d parts of %d nodes", timings["partition"], len(parts), n)

    start = time.perf_counter()
    patches, patch_edges = rigid_patches(
        n, edges, parts, dim=dim, min_patch_size=options.min_patch_size,
        disconnected=options.disconnected_patch_graph, max_extension_rounds=options.max_extension_rounds,
    )
    timings["rigid_patches"] = time.perf_counter() - start
    logger.info(
        "rigid patches ... done in %.2f s: %d patches, %d patch-graph edges",
        timings["rigid_patches"], len(patches), len(patch_edges),
    )

    start = time.perf_counter()
    solved = solve_patches(edges, directions, patches, options) if patches else []
    timings["patch_sdrs"] = time.perf_counter() - start
    logger.info("patch SDRs ... done in %.2f s", timings["patch_sdrs"])
    failed = sum(r is None for r in solved)
    if failed:
        # A failed patch leaves the patch graph; recompute its connected part without it (the
        # largest component: extending patches now would mean solving new SDRs).
        good = [p for p, r in zip(patches, solved) if r is not None]
        results = [r for r in solved if r is not None]
        kept, patch_edges = patch_graph(good, n)
        index = {tuple(p.tolist()): r for p, r in zip(good, results)}
        patches = kept
        solved = [index[tuple(p.tolist())] for p in patches]
    results = [r for r in solved if r is not None]

    start = time.perf_counter()
    coords = [_unit_rms(r.locations) for r in results]
    pairwise = pairwise_patch_signs(patches, coords, patch_edges)
    signs = synchronize_signs(len(patches), patch_edges, pairwise)
    timings["signs"] = time.perf_counter() - start

    start = time.perf_counter()
    locations = np.full((n, dim), np.nan)
    if patches:
        stitched = stitch_patches(patches, coords, signs, tolerance=options.stitch_tolerance)
        located = stitched.locations - stitched.locations.mean(axis=0)
        locations[stitched.nodes] = located
        stitch_status, scales = stitched.status, stitched.scales * signs
    else:
        stitch_status, scales = Status.NUMERICAL_ERROR, np.empty(0)
    timings["stitching"] = time.perf_counter() - start
    logger.info("stitching ... done in %.2f s: %s", timings["stitching"], stitch_status.name)

    dropped = np.flatnonzero(np.isnan(locations[:, 0]))
    if stitch_status is not Status.SOLVED:
        status = Status.NUMERICAL_ERROR
        logger.warning("stitching program (3.3) ended with status %s", stitch_status.name)
    elif dropped.size or failed:
        status = Status.PARTIAL
        logger.warning("distributed SDR: %d of %d nodes outside every usable patch", dropped.size, n)
    else:
        status = Status.SOLVED
    return DistributedResult(
        locations=locations,
        dropped=dropped,
        patches=patches,
        patch_signs=signs,
        patch_scales=scales,
        patch_results=results,
        status=status,
        stitch_status=stitch_status,
        timings=timings,
        num_failed_patches=failed,
    )
