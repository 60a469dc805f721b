"""Synthetic location problems: random graphs and the noise model (5.1) of the seed."""

from __future__ import annotations

import numpy as np

from ..core.graph import degrees, require_connected
from ..core.options import check_number
from ..motion.rigidity import is_parallel_rigid


def erdos_renyi_edges(num_nodes: int, average_degree: float, rng: np.random.Generator) -> np.ndarray:
    """Edges of G(n, p) with p chosen for the requested average degree, as (m, 2) with i < j."""
    p = min(average_degree / (num_nodes - 1), 1.0)
    i, j = np.triu_indices(num_nodes, k=1)
    keep = rng.random(i.size) < p
    return np.stack([i[keep], j[keep]], axis=1).astype(np.int64)


def random_rigid_graph(
    num_nodes: int,
    average_degree: float,
    min_degree: int,
    rng: np.random.Generator,
    *,
    dim: int = 3,
    max_tries: int = 100,
) -> np.ndarray:
    """A random parallel rigid graph with the given average degree and minimum degree.

    The seed (section 5.1) asks for graphs with average degree ``n/4`` and minimum degree
    ``3n/100`` without saying how they were drawn. Our reading: an Erdos-Renyi graph with the
    average degree (whose own minimum degree is far higher), in which one random node keeps only
    ``min_degree`` of its edges, so that the minimum degree is exactly ``min_degree``; a draw that
    is not parallel rigid in R^dim (or leaves a node below ``min_degree``) is redrawn.
    """
    for _ in range(max_tries):
        edges = erdos_renyi_edges(num_nodes, average_degree, rng)
        low = int(rng.integers(num_nodes))
        incident = np.flatnonzero((edges[:, 0] == low) | (edges[:, 1] == low))
        if incident.size < min_degree:
            continue
        drop = rng.choice(incident, size=incident.size - min_degree, replace=False)
        edges = np.delete(edges, drop, axis=0)
        if degrees(num_nodes, edges).min() < min_degree:
            continue
        try:
            require_connected(num_nodes, edges)
        except ValueError:
            continue
        if is_parallel_rigid(num_nodes, edges, dim=dim, random_seed=int(rng.integers(2**31))):
            return edges
    raise RuntimeError(
        f"no parallel rigid graph with n={num_nodes}, average degree {average_degree}, "
        f"minimum degree {min_degree} in {max_tries} draws"
    )


def noisy_directions(
    locations: np.ndarray,
    edges: np.ndarray,
    sigma: float,
    outlier_probability: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Unit directions by the noise model (5.1).

    With probability ``p`` an edge's direction is uniform on the sphere; otherwise it is the
    true unit direction plus ``sigma`` times a standard normal vector. Every direction is then
    normalised.

    Raises
    ------
    ValueError
        ``sigma`` is negative or not finite, or ``outlier_probability`` is outside [0, 1].
    """
    values = {"sigma": sigma, "outlier_probability": outlier_probability}
    check_number(values, "sigma", low=0.0)
    check_number(values, "outlier_probability", low=0.0, high=1.0)
    diff = locations[edges[:, 0]] - locations[edges[:, 1]]
    clean = diff / np.linalg.norm(diff, axis=1, keepdims=True)
    noisy = clean + sigma * rng.standard_normal(clean.shape)
    outliers = rng.random(edges.shape[0]) < outlier_probability
    uniform = rng.standard_normal(clean.shape)
    noisy[outliers] = uniform[outliers]
    return noisy / np.linalg.norm(noisy, axis=1, keepdims=True)
