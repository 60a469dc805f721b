"""Loosely placed cameras: the soft modes of the location Laplacian (locations/softness.py) and
the location stage that leaves such cameras to resection."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_sdr.locations.softness import line_softness
from colmap_sdr.locations.synthetic import noisy_directions
from colmap_sdr.motion.rigidity import is_parallel_rigid
from colmap_sdr.pipeline.options import MapperOptions
from colmap_sdr.pipeline.results import LineStage, RigidityStage
from colmap_sdr.pipeline.stages import LOOSE, firm_cameras, location_stage


def _nearest_edges(points: np.ndarray, k: int) -> set[tuple[int, int]]:
    distances = np.linalg.norm(points[:, None] - points[None], axis=2)
    edges = set()
    for i in range(points.shape[0]):
        for j in np.argsort(distances[i])[1:k + 1]:
            edges.add((min(i, int(j)), max(i, int(j))))
    return edges


def cloud_with_chain(rng: np.random.Generator, num_cloud: int = 60, num_chain: int = 15,
                     jitter: float = 0.002) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras in a 10 m cube, each joined to its 10 nearest, and a dead-end chain of
    ``num_chain`` cameras leaving it sideways along x (1 m apart, ``jitter`` off the axis),
    each joined to its next three, the first two to the cloud. Returns locations, edges and the chain's node ids."""
    cloud = rng.uniform(0, 10, size=(num_cloud, 3))
    anchor = int(np.argmax(cloud[:, 0]))
    steps = np.arange(1, num_chain + 1)[:, None] * np.array([1.0, 0, 0])
    chain = cloud[anchor] + steps + rng.normal(scale=jitter, size=(num_chain, 3))
    locations = np.vstack([cloud, chain])
    edges = _nearest_edges(cloud, 10)
    path = [anchor, *range(num_cloud, num_cloud + num_chain)]
    # The chain's first two cameras also see the cloud's three nearest to them: attached at
    # one camera only, the chain would be a hinge, not parallel rigid.
    for c in range(num_cloud, num_cloud + 2):
        for j in np.argsort(np.linalg.norm(cloud - locations[c], axis=1))[:3]:
            edges.add((int(j), c))
    for a in range(len(path)):
        for b in range(a + 1, min(a + 4, len(path))):
            edges.add((min(path[a], path[b]), max(path[a], path[b])))
    return locations, np.array(sorted(edges), dtype=np.int64), np.arange(num_cloud, num_cloud + num_chain)


def test_a_dead_end_chain_is_soft_and_the_cloud_is_not(rng):
    locations, edges, chain = cloud_with_chain(rng)
    assert is_parallel_rigid(locations.shape[0], edges)
    directions = noisy_directions(locations, edges, 0.001, 0.0, rng)
    softness = line_softness(edges, directions, locations.shape[0])
    ratio = softness / np.median(softness)
    cloud = np.setdiff1d(np.arange(locations.shape[0]), chain)
    assert ratio[cloud].max() < 10
    # The chain beyond its first two cameras, which see the cloud.
    assert ratio[chain[2:]].min() > 10


def test_a_hinge_is_an_infinitely_soft_mode(rng):
    """Two rigid clouds sharing one camera: one may scale about it (not parallel rigid), a zero
    eigenvalue beyond the gauge."""
    first = rng.uniform(0, 5, size=(20, 3))
    second = first[0] + rng.uniform(-5, 0, size=(20, 3))
    second[0] = first[0]
    locations = np.vstack([first, second[1:]])
    edges = _nearest_edges(first, 8) | {
        (min(0 if i == 0 else 19 + i, 0 if j == 0 else 19 + j),
         max(0 if i == 0 else 19 + i, 0 if j == 0 else 19 + j))
        for i, j in _nearest_edges(second, 8)
    }
    edges = np.array(sorted(edges), dtype=np.int64)
    assert not is_parallel_rigid(locations.shape[0], edges)
    softness = line_softness(edges, noisy_directions(locations, edges, 0.0, 0.0, rng),
                             locations.shape[0])
    assert np.isinf(softness).sum() >= 19


def test_firm_cameras_leave_out_the_chain_only_when_it_is_a_minority(rng):
    locations, edges, chain = cloud_with_chain(rng)
    directions = noisy_directions(locations, edges, 0.001, 0.0, rng)
    n = locations.shape[0]
    on = MapperOptions(loose_camera_ratio_max=10)
    firm = firm_cameras(edges, directions, n, on)
    assert firm[: n - chain.size].all()
    assert not firm[chain[2:]].any()
    # Off (the default), or a model as soft as its chain: every camera stays.
    assert firm_cameras(edges, directions, n, MapperOptions()).all()
    assert firm_cameras(edges, directions, n,
                        MapperOptions(loose_camera_ratio_max=10,
                                      loose_cameras_max_fraction=0.01)).all()


def test_location_stage_hands_loose_cameras_to_resection(rng):
    """The loose cameras leave the located model with their reason; the rest is located as
    one SDR and keeps its accuracy."""
    locations, edges, chain = cloud_with_chain(rng)
    directions = noisy_directions(locations, edges, 0.001, 0.0, rng)
    n = locations.shape[0]
    lines = LineStage(edges=edges, directions=directions, num_lines=edges.shape[0], num_degenerate=0)
    rigidity = RigidityStage(models=(np.arange(n),), component_sizes=(n,))

    class Names:
        image_names = [f"image{k}" for k in range(n)]

    stage = location_stage(Names(), lines, rigidity, MapperOptions(loose_camera_ratio_max=10))
    (model,) = stage.models
    loose = model.loose
    assert np.isin(chain[2:], loose).all()
    assert not np.isin(np.arange(n - chain.size), loose).any()
    assert np.intersect1d(model.nodes, loose).size == 0
    assert all(stage.left_out[node] == LOOSE for node in loose)
    # The located centres match the truth up to a similarity.
    truth = locations[model.nodes]
    x = model.centres - model.centres.mean(axis=0)
    y = truth - truth.mean(axis=0)
    u, s, vt = np.linalg.svd(y.T @ x)
    d = np.diag([1, 1, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ d @ vt
    scale = np.trace(np.diag(s) @ d) / (x ** 2).sum()
    assert np.median(np.linalg.norm(scale * x @ rotation.T - y, axis=1)) < 0.05
