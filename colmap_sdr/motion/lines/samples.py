"""The subspace samples nu_ij^k of the seed's (4.3b): normals of the epipolar planes.

The seed's R_i is camera-to-world; COLMAP's ``cam_from_world`` rotation is its transpose, so the
world-frame viewing ray of a normalised image point p is ``rotations[i].T @ [p, 1]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...core.view_graph import ViewGraph
from .segments import check_segments, segment_ids

# Samples whose world rays are gathered at once when computing (4.3b); bounds the temporaries.
_RAY_CHUNK_SAMPLES = 1 << 18


@dataclass(frozen=True)
class SubspaceSamples:
    """The samples nu_ij^k of (4.3b) for a set of edges, flat with CSR offsets.

    Rows ``offsets[e]:offsets[e + 1]`` belong to edge ``e``. ``rays1`` and ``rays2`` are the unit
    world-frame viewing rays R_i [q_i; 1] and R_j [q_j; 1] of each correspondence (seed notation),
    ``samples`` their normalised cross product, zero where the rays are parallel (Theta[0] = 0).
    """

    samples: np.ndarray  # (K, 3) unit vectors (or zero), nu_ij^k of (4.3b)
    offsets: np.ndarray  # (m + 1,) int64
    rays1: np.ndarray  # (K, 3) unit world rays from camera i
    rays2: np.ndarray  # (K, 3) unit world rays from camera j
    parallax_deg: np.ndarray  # (K,) angle between rays1 and rays2

    def __post_init__(self) -> None:
        check_segments(self.samples, self.offsets, min_count=0)
        k = self.samples.shape[0]
        for name, shape in (("rays1", (k, 3)), ("rays2", (k, 3)), ("parallax_deg", (k,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name}.shape={getattr(self, name).shape} but expected {shape}")


def check_rotations(rotations: np.ndarray, num_nodes: int, nodes: np.ndarray) -> np.ndarray:
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.shape != (num_nodes, 3, 3):
        raise ValueError(f"rotations.shape={rotations.shape} but expected ({num_nodes}, 3, 3)")
    used = rotations[nodes]
    if not np.all(np.isfinite(used)):
        bad = nodes[np.flatnonzero(~np.isfinite(used).all(axis=(1, 2)))[0]]
        raise ValueError(f"rotations[{bad}] is not finite but node {bad} has an edge to fit")
    error = np.linalg.norm(
        np.einsum("nji,njk->nik", used, used) - np.eye(3), axis=(1, 2)
    ) + np.abs(np.linalg.det(used) - 1.0)
    if np.any(error > 1e-6):
        bad = nodes[int(np.argmax(error))]
        raise ValueError(f"rotations[{bad}] is not a rotation matrix (R^T R != I or det != 1)")
    return rotations


def check_edge_indices(edge_indices: np.ndarray | None, num_edges: int) -> np.ndarray:
    if edge_indices is None:
        return np.arange(num_edges, dtype=np.int64)
    arr = np.asarray(edge_indices)
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"edge_indices must be a 1D integer array, got {arr.shape} {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= num_edges):
        raise ValueError(f"edge_indices must index edges 0..{num_edges - 1}")
    if np.unique(arr).size != arr.size:
        raise ValueError("edge_indices lists an edge more than once")
    return arr.astype(np.int64)


def _world_rays(points: np.ndarray, rotations: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Unit world-frame rays R^T [p, 1] of normalised points p seen by cam_from_world R."""
    rays = np.empty((points.shape[0], 3))
    for lo in range(0, points.shape[0], _RAY_CHUNK_SAMPLES):
        hi = min(lo + _RAY_CHUNK_SAMPLES, points.shape[0])
        homogeneous = np.concatenate([points[lo:hi], np.ones((hi - lo, 1))], axis=1)
        rays[lo:hi] = np.einsum("kji,kj->ki", rotations[nodes[lo:hi]], homogeneous)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays


def subspace_samples(
    view_graph: ViewGraph, rotations: np.ndarray, edge_indices: np.ndarray | None = None,
    *, max_per_edge: int = 0,
) -> SubspaceSamples:
    """The subspace samples nu_ij^k of (4.3b) for every inlier correspondence of some edges.

    Parameters
    ----------
    view_graph : ViewGraph
        Edges with their normalised inlier correspondences.
    rotations : ndarray, shape (n, 3, 3)
        COLMAP ``cam_from_world`` rotation of every node (the seed's R_i transposed). Rows of
        nodes without a selected edge are not read and may be NaN.
    edge_indices : ndarray of int, optional
        Rows of ``view_graph.edges`` to compute, in this order (default: all).
    max_per_edge : int
        At most this many correspondences per edge, evenly spaced through its list (0: all).

    Returns
    -------
    SubspaceSamples
        Unit samples with CSR offsets over the selected edges, the world rays and the parallax.
    """
    selected = check_edge_indices(edge_indices, view_graph.num_edges)
    edges = view_graph.edges[selected]
    rotations = check_rotations(rotations, view_graph.num_nodes, np.unique(edges))
    available = np.diff(view_graph.points_offsets)[selected]
    counts = np.minimum(available, max_per_edge) if max_per_edge > 0 else available
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    seg = segment_ids(offsets)
    # Rows of the view graph's flat point arrays, edge after edge in the selected order; k of
    # an edge's c kept samples is its correspondence floor(k n / c) of n.
    local = np.arange(offsets[-1]) - offsets[:-1][seg]
    rows = view_graph.points_offsets[selected][seg] + local * available[seg] // np.maximum(
        counts[seg], 1)
    rays1 = _world_rays(view_graph.points1[rows], rotations, edges[seg, 0])
    rays2 = _world_rays(view_graph.points2[rows], rotations, edges[seg, 1])
    # (4.3b): the normal of the epipolar plane through both rays, Theta[0] = 0.
    normals = np.cross(rays1, rays2)
    sine = np.linalg.norm(normals, axis=1)
    samples = np.divide(normals, sine[:, None], out=np.zeros_like(normals), where=sine[:, None] > 0)
    parallax_deg = np.degrees(np.arctan2(sine, np.einsum("ki,ki->k", rays1, rays2)))
    return SubspaceSamples(
        samples=samples, offsets=offsets, rays1=rays1, rays2=rays2, parallax_deg=parallax_deg
    )
