"""Distributed SDR (seed section 3): partition, signs (3.2) + EVM, stitching (3.3), executors."""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from colmap_sdr import DistributedOptions, Status, estimate_locations, estimate_locations_distributed
from colmap_sdr.locations.distributed import estimate as distributed
from colmap_sdr.locations.distributed import (
    partition_graph,
    pairwise_patch_signs,
    rigid_patches,
    stitch_patches,
    synchronize_signs,
)
from colmap_sdr.locations import LocationOptions
from colmap_sdr.core.metrics import nrmse
from colmap_sdr.motion.rigidity import maximal_rigid_components
from colmap_sdr.locations.synthetic import erdos_renyi_edges, noisy_directions, random_rigid_graph


def _serial(**kwargs) -> DistributedOptions:
    return DistributedOptions(executor="serial", show_progress=False, **kwargs)


def _congruence_residual(estimate: np.ndarray, truth: np.ndarray) -> float:
    """Relative residual of the best fit estimate = a * truth + b over a in R (any sign)."""
    e = estimate - estimate.mean(axis=0)
    t = truth - truth.mean(axis=0)
    a = np.sum(e * t) / np.sum(t * t)
    return float(np.linalg.norm(e - a * t) / np.linalg.norm(e))


def _chain_of_patches(n: int, num_patches: int, overlap: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Overlapping node windows over a random order: consecutive windows share ``overlap`` nodes."""
    order = rng.permutation(n)
    size = (n + (num_patches - 1) * overlap) // num_patches + 1
    step = size - overlap
    patches = [np.sort(order[s : s + size]) for s in range(0, n - overlap, step)]
    return [p for p in patches if p.size > overlap]


@pytest.fixture(scope="module")
def noisy_instance() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(7)
    n = 60
    truth = rng.normal(size=(n, 3))
    edges = random_rigid_graph(n, 18, 6, rng)
    directions = noisy_directions(truth, edges, 0.01, 0.0, rng)
    return truth, edges, directions


@pytest.fixture(scope="module")
def serial_run(noisy_instance):
    truth, edges, directions = noisy_instance
    return estimate_locations_distributed(edges, directions, truth.shape[0], _serial(max_patch_size=30))


# --- Proposition 3.1: noiseless local coordinates stitch exactly ------------------------------


@pytest.mark.parametrize("overlap", [2, 5])
def test_noiseless_local_coordinates_stitch_exactly(rng, overlap):
    n, dim = 80, 3
    truth = rng.normal(size=(n, dim))
    patches = _chain_of_patches(n, 6, overlap, rng)
    # (3.1): t_k = c^i t_k^i + t^i with signed scales and random translations per patch.
    scales = rng.uniform(0.3, 3.0, len(patches)) * rng.choice([-1.0, 1.0], len(patches))
    shifts = rng.normal(size=(len(patches), dim))
    local = [(truth[p] - shifts[i]) / scales[i] for i, p in enumerate(patches)]
    patch_edges = np.array([(i, i + 1) for i in range(len(patches) - 1)])
    pairwise = pairwise_patch_signs(patches, local, patch_edges)
    # Appendix D: (3.2) gives z^ij = sign(c^j / c^i) exactly.
    np.testing.assert_array_equal(pairwise, np.sign(scales[patch_edges[:, 0]] * scales[patch_edges[:, 1]]))
    signs = synchronize_signs(len(patches), patch_edges, pairwise)
    global_sign = signs[0] * np.sign(scales[0])
    np.testing.assert_array_equal(signs, global_sign * np.sign(scales))
    result = stitch_patches(patches, local, signs, tolerance=1e-10)
    assert result.status is Status.SOLVED
    np.testing.assert_array_equal(result.nodes, np.arange(n))
    assert _congruence_residual(result.locations, truth) < 1e-6
    # (D.5b): r^i / s^i is one constant c for every patch, s^i proportional to |c^i|; c^i >= 1.
    ratio = result.scales / np.abs(scales)
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-6)
    assert result.scales.min() >= 1 - 1e-8
    assert result.objective == pytest.approx(0.0, abs=1e-5)


def test_signed_lines_fix_each_patch_where_one_bad_registration_flips_the_evm(rng):
    """A chain of patches whose second patch has the two nodes it shares with the third swapped
    (a patch solve wrong where it overlaps): the registration (3.2) of that bridge comes out
    negated, so the EVM flips every patch beyond it; each patch's own signed lines still give
    its true sign, and unsigned lines fall back to the EVM."""
    from colmap_sdr.locations.distributed import line_patch_signs
    from colmap_sdr.locations.distributed.estimate import _patch_signs

    n, dim = 60, 3
    truth = rng.normal(size=(n, dim))
    patches = _chain_of_patches(n, 4, 2, rng)
    scales = rng.uniform(0.5, 2.0, len(patches)) * rng.choice([-1.0, 1.0], len(patches))
    local = [truth[p] / scales[i] for i, p in enumerate(patches)]
    shared = np.intersect1d(patches[1], patches[2])
    rows = np.searchsorted(patches[1], shared)
    local[1][rows] = local[1][rows[::-1]]
    patch_edges = np.array([(i, i + 1) for i in range(len(patches) - 1)])
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    directions = truth[edges[:, 0]] - truth[edges[:, 1]]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)

    evm = _patch_signs(patches, patch_edges, local, edges, directions, "evm")
    relative = evm * np.sign(scales)
    assert relative[0] == relative[1] and np.all(relative[2:] == -relative[0])  # flipped beyond
    signs, agreement = line_patch_signs(patches, local, edges, directions)
    np.testing.assert_array_equal(signs, np.sign(scales))
    assert np.all(agreement > 0.9)
    np.testing.assert_array_equal(
        _patch_signs(patches, patch_edges, local, edges, directions, "lines"), np.sign(scales))
    # Lines of random signs carry no sign: about half agree, and the EVM's signs are used.
    unsigned = directions * rng.choice([-1.0, 1.0], (len(edges), 1))
    assert np.all(line_patch_signs(patches, local, edges, unsigned)[1] < 0.75)
    np.testing.assert_array_equal(
        _patch_signs(patches, patch_edges, local, edges, unsigned, "lines"), evm)


def test_pairwise_sign_is_the_least_squares_solution_of_32(rng):
    patches = [np.arange(0, 12), np.arange(6, 18)]
    for _ in range(20):
        local = [rng.normal(size=(12, 3)), rng.normal(size=(12, 3))]
        common = np.arange(6, 12)
        a, b = local[0][6:], local[1][:6]
        # (3.2) by generic least squares in (c^ij, t^ij): unknowns [c, tx, ty, tz].
        design = np.concatenate([b.reshape(-1, 1), np.tile(np.eye(3), (common.size, 1))], axis=1)
        c_ls = np.linalg.lstsq(design, a.ravel(), rcond=None)[0][0]
        sign = pairwise_patch_signs(patches, local, np.array([[0, 1]]))
        assert sign[0] == (1.0 if c_ls >= 0 else -1.0)


def test_pairwise_signs_need_two_shared_nodes(rng):
    patches = [np.arange(0, 5), np.arange(4, 9)]
    local = [rng.normal(size=(5, 3)), rng.normal(size=(5, 3))]
    with pytest.raises(ValueError, match="share 1 node"):
        pairwise_patch_signs(patches, local, np.array([[0, 1]]))


def test_evm_corrects_a_minority_of_wrong_relative_signs(rng):
    p = 30
    truth = rng.choice([-1.0, 1.0], p)
    i, j = np.triu_indices(p, k=1)
    pairwise = truth[i] * truth[j]
    wrong = rng.random(i.size) < 0.1
    pairwise[wrong] *= -1
    signs = synchronize_signs(p, np.stack([i, j], axis=1), pairwise)
    np.testing.assert_array_equal(signs * signs[0], truth * truth[0])
    assert signs[0] == 1.0


def test_noisy_stitching_is_optimal_and_feasible(rng):
    n, dim = 60, 3
    truth = rng.normal(size=(n, dim))
    patches = _chain_of_patches(n, 4, 6, rng)
    local = [truth[p] + 0.05 * rng.normal(size=(p.size, dim)) for p in patches]
    signs = np.ones(len(patches))
    result = stitch_patches(patches, local, signs, tolerance=1e-9)
    assert result.status is Status.SOLVED
    assert np.all(result.scales >= 1 - 1e-7)
    # Objective (3.3a) recomputed from the returned variables matches Clarabel's epigraph sum.
    cost = sum(
        np.linalg.norm(result.locations[np.searchsorted(result.nodes, p)] - (result.scales[i] * local[i] + result.translations[i]), axis=1).sum()
        for i, p in enumerate(patches)
    )
    assert cost == pytest.approx(result.objective, rel=1e-5)
    # The truth is feasible (c = 1, t^i = 0) and cannot beat the minimiser.
    truth_cost = sum(np.linalg.norm(truth[p] - local[i], axis=1).sum() for i, p in enumerate(patches))
    assert result.objective <= truth_cost + 1e-6
    assert nrmse(result.locations, truth) < 0.1


# --- partition and rigid patches (section 3.1) -----------------------------------------------


def test_partition_covers_graph_with_bounded_overlapping_parts():
    rng = np.random.default_rng(3)
    n = 200
    edges = erdos_renyi_edges(n, n / 4, rng)
    parts = partition_graph(n, edges, 70, np.random.default_rng(0))
    assert all(p.size <= 70 for p in parts)
    np.testing.assert_array_equal(np.unique(np.concatenate(parts)), np.arange(n))
    # Seed section 5.1: n = 200 with N_max = 70 gave eight patches.
    assert 6 <= len(parts) <= 12
    again = partition_graph(n, edges, 70, np.random.default_rng(0))
    assert all(np.array_equal(a, b) for a, b in zip(parts, again))
    assert len(partition_graph(n, edges, n, np.random.default_rng(0))) == 1


def test_rigid_patches_drop_contained_patches_and_build_the_patch_graph():
    a = np.arange(0, 10)
    b = np.arange(7, 17)
    edges = np.array([(i, j) for block in (a, b) for i in block for j in block if i < j])
    edges = np.unique(edges, axis=0)
    parts = [a, b, np.arange(2, 8)]  # the third is contained in the first
    patches, patch_edges = rigid_patches(17, edges, parts)
    assert [p.tolist() for p in patches] == [a.tolist(), b.tolist()]
    np.testing.assert_array_equal(patch_edges, [[0, 1]])


@pytest.mark.parametrize("remedy", ["extend", "largest"])
def test_disconnected_patch_graph_keeps_the_largest_connected_part(remedy):
    # Two cliques sharing a single node: a flexible graph, no overlap of two nodes is possible,
    # so extending the patches cannot help and both remedies keep the larger side.
    big, small = np.arange(0, 12), np.arange(11, 19)
    edges = np.array([(i, j) for block in (big, small) for i in block for j in block if i < j])
    edges = np.unique(edges, axis=0)
    patches, patch_edges = rigid_patches(19, edges, [big, small], disconnected=remedy)
    assert [p.tolist() for p in patches] == [big.tolist()]
    assert patch_edges.shape == (0, 2)


def _bridged_bodies(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two dense bodies A (35 nodes) and B (25 nodes) joined by a rigid bridge.

    Three nodes of B each have three edges into A, so A's rigid component extended by one hop
    takes them in; given A and B as parts, the patches A and B share no node.
    """
    a, b = np.arange(0, 35), np.arange(35, 60)
    body_a = np.array([(i, j) for i in a for j in a if i < j and rng.random() < 0.5])
    body_b = np.array([(i, j) for i in b for j in b if i < j and rng.random() < 0.6])
    bridge = np.array([(int(x), int(y)) for y in (35, 36, 37) for x in rng.choice(a, 3, replace=False)])
    edges = np.unique(np.sort(np.concatenate([body_a, body_b, bridge]), axis=1), axis=0)
    return edges, a, b


def test_disconnected_patch_graph_is_connected_by_one_hop_extensions():
    edges, a, b = _bridged_bodies(np.random.default_rng(4))
    assert len(maximal_rigid_components(60, edges)) == 1  # the whole graph is rigid
    patches, patch_edges = rigid_patches(60, edges, [a, b], disconnected="largest")
    assert [p.tolist() for p in patches] == [a.tolist()]
    patches, patch_edges = rigid_patches(60, edges, [a, b], disconnected="extend")
    assert len(patches) == 2
    np.testing.assert_array_equal(patch_edges, [[0, 1]])
    np.testing.assert_array_equal(np.unique(np.concatenate(patches)), np.arange(60))
    # A is the main component and stays; B grows by the A nodes its bridge reaches.
    assert any(np.array_equal(p, a) for p in patches)
    grown = next(p for p in patches if not np.array_equal(p, a))
    assert set(b.tolist()) < set(grown.tolist())
    assert np.intersect1d(grown, a).size >= 2
    # No rounds allowed: the extension is never tried and the larger side is kept.
    patches, _ = rigid_patches(60, edges, [a, b], disconnected="extend", max_extension_rounds=0)
    assert [p.tolist() for p in patches] == [a.tolist()]


@pytest.mark.parametrize(("remedy", "located"), [("extend", 60), ("largest", 35)])
def test_disconnected_patch_graph_remedies_end_to_end(monkeypatch, remedy, located):
    rng = np.random.default_rng(4)
    edges, a, b = _bridged_bodies(rng)
    truth = rng.normal(size=(60, 3))
    # The partition is forced to the two bodies: spectral bisection would not cut this graph
    # into parts without a shared node, and the remedies are what is under test.
    monkeypatch.setattr(distributed, "partition_graph", lambda *args, **kwargs: [a, b])
    options = _serial(max_patch_size=40, disconnected_patch_graph=remedy,
                      separate_components=False)
    result = estimate_locations_distributed(edges, truth[edges[:, 0]] - truth[edges[:, 1]], 60, options)
    assert np.sum(~np.isnan(result.locations[:, 0])) == located
    assert result.status is (Status.SOLVED if located == 60 else Status.PARTIAL)
    kept = ~np.isnan(result.locations[:, 0])
    assert _congruence_residual(result.locations[kept], truth[kept]) < 1e-5
    assert len(result.components) == 1 and result.components[0].size == located


def test_components_the_remedy_cannot_join_are_located_each_in_its_own_frame(monkeypatch):
    rng = np.random.default_rng(4)
    edges, a, b = _bridged_bodies(rng)
    truth = rng.normal(size=(60, 3))
    monkeypatch.setattr(distributed, "partition_graph", lambda *args, **kwargs: [a, b])
    options = _serial(max_patch_size=40, disconnected_patch_graph="largest")
    result = estimate_locations_distributed(edges, truth[edges[:, 0]] - truth[edges[:, 1]], 60, options)
    # Every node located, in two frames: the main body A, then B without the nodes A holds.
    assert result.status is Status.PARTIAL
    assert len(result.components) == 2 and result.dropped.size == 0
    np.testing.assert_array_equal(result.components[0], a)
    np.testing.assert_array_equal(result.components[1], np.setdiff1d(b, a))
    for nodes in result.components:
        assert _congruence_residual(result.locations[nodes], truth[nodes]) < 1e-5
    # One frame for both would not fit: the two are placed independently.
    both = np.concatenate(result.components)
    assert _congruence_residual(result.locations[both], truth[both]) > 1e-3


def test_disconnected_patch_graph_end_to_end_reports_dropped_nodes():
    rng = np.random.default_rng(5)
    truth = rng.normal(size=(70, 3))
    # Dense body of 45 nodes and a body of 26 nodes hinged at node 44: not parallel rigid.
    body_a = erdos_renyi_edges(45, 20, rng)
    body_b = erdos_renyi_edges(26, 15, rng) + 44
    edges = np.unique(np.sort(np.concatenate([body_a, body_b]), axis=1), axis=0)
    directions = truth[edges[:, 0]] - truth[edges[:, 1]]
    options = _serial(max_patch_size=30, separate_components=False)
    result = estimate_locations_distributed(edges, directions, 70, options)
    assert result.status is Status.PARTIAL
    located = np.flatnonzero(~np.isnan(result.locations[:, 0]))
    np.testing.assert_array_equal(np.sort(np.concatenate([located, result.dropped])), np.arange(70))
    # The kept bodies are one rigid side of the hinge, recovered exactly.
    assert set(located.tolist()) <= set(range(45)) or set(located.tolist()) <= set(range(44, 70))
    assert located.size >= 26
    assert nrmse(result.locations[located], truth[located]) < 1e-5
    # By default the other side is a component of its own, recovered exactly in its frame.
    result = estimate_locations_distributed(edges, directions, 70, _serial(max_patch_size=30))
    assert result.status is Status.PARTIAL and len(result.components) == 2
    assert sorted(c.size for c in result.components) == [25, 45]
    for nodes in result.components:
        assert set(nodes.tolist()) <= set(range(45)) or set(nodes.tolist()) <= set(range(44, 70))
        assert _congruence_residual(result.locations[nodes], truth[nodes]) < 1e-5


# --- Remark 3: noiseless lines end to end ------------------------------------------------------


def test_noiseless_lines_recover_congruent_locations():
    rng = np.random.default_rng(11)
    n = 90
    truth = rng.normal(size=(n, 3))
    edges = random_rigid_graph(n, 20, 6, rng)
    result = estimate_locations_distributed(edges, truth[edges[:, 0]] - truth[edges[:, 1]], n, _serial(max_patch_size=35))
    assert len(result.patches) > 2
    assert result.status is Status.SOLVED
    assert result.dropped.size == 0
    assert _congruence_residual(result.locations, truth) < 1e-5
    assert set(result.timings) == {"partition", "rigid_patches", "patch_sdrs", "signs", "stitching"}
    assert np.all(np.abs(result.patch_scales) >= 1 - 1e-7)


def test_noisy_distributed_is_close_to_the_full_sdr(noisy_instance, serial_run):
    truth, edges, directions = noisy_instance
    full = estimate_locations(edges, directions, truth.shape[0])
    assert len(serial_run.patches) > 1
    assert serial_run.status is Status.SOLVED
    assert nrmse(serial_run.locations, truth) < 1.5 * nrmse(full.locations, truth) + 0.02


def test_a_graph_within_one_patch_equals_the_full_sdr(noisy_instance):
    truth, edges, directions = noisy_instance
    result = estimate_locations_distributed(edges, directions, truth.shape[0], _serial(max_patch_size=100))
    full = estimate_locations(edges, directions, truth.shape[0])
    assert len(result.patches) == 1
    assert nrmse(result.locations, full.locations) < 1e-6


# --- executors ---------------------------------------------------------------------------------


def _assert_same_result(a, b) -> None:
    assert len(a.patches) == len(b.patches)
    assert all(np.array_equal(p, q) for p, q in zip(a.patches, b.patches))
    np.testing.assert_array_equal(a.patch_signs, b.patch_signs)
    np.testing.assert_allclose(a.locations, b.locations, rtol=0, atol=1e-9)


def test_process_pool_equals_serial(noisy_instance, serial_run):
    truth, edges, directions = noisy_instance
    options = DistributedOptions(max_patch_size=30, executor="process", num_workers=2, show_progress=False)
    _assert_same_result(estimate_locations_distributed(edges, directions, truth.shape[0], options), serial_run)


def test_dask_local_cluster_equals_serial(noisy_instance, serial_run):
    distributed = pytest.importorskip("dask.distributed")
    truth, edges, directions = noisy_instance
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        with distributed.Client(cluster) as client:
            options = DistributedOptions(max_patch_size=30, executor="dask", show_progress=False)
            result = estimate_locations_distributed(edges, directions, truth.shape[0], options, client=client)
            _assert_same_result(result, serial_run)
        # The scheduler-address path opens and closes its own client.
        options = DistributedOptions(
            max_patch_size=30, executor="dask", scheduler_address=cluster.scheduler_address, show_progress=False
        )
        _assert_same_result(estimate_locations_distributed(edges, directions, truth.shape[0], options), serial_run)


class FailFirstCall:
    """Patch solver whose first call anywhere raises (or kills its worker process, like a lost
    machine); a file marks it across processes."""

    def __init__(self, marker: Path, kill_worker: bool = False) -> None:
        self.marker, self.kill_worker = str(marker), kill_worker

    def __call__(self, edges, directions, num_nodes, options):
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            return estimate_locations(edges, directions, num_nodes, options)
        if self.kill_worker:
            os._exit(1)
        raise RuntimeError("injected worker failure")


class FailOnPatch:
    """Patch solver that always raises on the patch with the given (normalised) directions and
    counts those calls in a folder."""

    def __init__(self, folder: Path, directions: np.ndarray) -> None:
        self.folder, self.directions = str(folder), directions

    def __call__(self, edges, directions, num_nodes, options):
        if directions.shape == self.directions.shape and np.allclose(directions, self.directions, rtol=0, atol=1e-12):
            count = len(os.listdir(self.folder))
            Path(self.folder, f"call{count}").touch()
            raise RuntimeError("injected permanent failure")
        return estimate_locations(edges, directions, num_nodes, options)


@pytest.mark.parametrize("kill_worker", [False, True], ids=["raises", "lost-worker"])
def test_a_failed_worker_patch_is_retried(noisy_instance, serial_run, tmp_path, caplog, kill_worker):
    truth, edges, directions = noisy_instance
    options = DistributedOptions(max_patch_size=30, executor="process", num_workers=2, show_progress=False)
    solver = FailFirstCall(tmp_path / "failed-once", kill_worker)
    with caplog.at_level(logging.WARNING, logger="colmap_sdr.locations.distributed"):
        result = estimate_locations_distributed(edges, directions, truth.shape[0], options, patch_solver=solver)
    assert (tmp_path / "failed-once").exists()
    assert "retry 1 of 2" in caplog.text
    assert result.num_failed_patches == 0
    _assert_same_result(result, serial_run)


def test_a_patch_failing_every_try_is_dropped_after_the_retries(noisy_instance, serial_run, tmp_path):
    truth, edges, directions = noisy_instance
    # The patch SDR sees the induced edges in input order, directions normalised.
    patch = serial_run.patches[-1]
    inside = directions[np.isin(edges[:, 0], patch) & np.isin(edges[:, 1], patch)]
    target = inside / np.linalg.norm(inside, axis=1, keepdims=True)
    options = _serial(max_patch_size=30, max_retries=2, max_split_depth=0)  # not cut smaller
    result = estimate_locations_distributed(
        edges, directions, truth.shape[0], options, patch_solver=FailOnPatch(tmp_path, target)
    )
    assert len(os.listdir(tmp_path)) == 3  # one try and two retries
    assert result.num_failed_patches == 1
    assert len(result.patches) < len(serial_run.patches)
    assert result.status is Status.PARTIAL
    located = ~np.isnan(result.locations[:, 0])
    np.testing.assert_array_equal(np.flatnonzero(~located), result.dropped)
    assert nrmse(result.locations[located], truth[located]) < 0.3


class StatusOnPatch:
    """Patch solver that solves every patch but reports ``status`` on the patch with the given
    (normalised) directions, like an SDR that hit its iteration limit."""

    def __init__(self, directions: np.ndarray, status: Status) -> None:
        self.directions, self.status = directions, status

    def __call__(self, edges, directions, num_nodes, options):
        result = estimate_locations(edges, directions, num_nodes, options)
        if directions.shape == self.directions.shape and np.allclose(directions, self.directions, rtol=0, atol=1e-12):
            return dataclasses.replace(result, status=self.status)
        return result


def _patch_directions(edges: np.ndarray, directions: np.ndarray, patch: np.ndarray) -> np.ndarray:
    """The directions the patch SDR sees: induced edges in input order, normalised."""
    inside = directions[np.isin(edges[:, 0], patch) & np.isin(edges[:, 1], patch)]
    return inside / np.linalg.norm(inside, axis=1, keepdims=True)


def test_a_patch_stopped_at_its_work_limit_is_stitched_as_the_full_sdr_would_return_it(
    noisy_instance, serial_run
):
    truth, edges, directions = noisy_instance
    patch = serial_run.patches[-1]
    solver = StatusOnPatch(_patch_directions(edges, directions, patch), Status.MAX_ITERATIONS)
    options = _serial(max_patch_size=30, max_split_depth=0)
    result = estimate_locations_distributed(edges, directions, truth.shape[0], options,
                                            patch_solver=solver)
    assert result.num_failed_patches == 0
    assert any(np.array_equal(p, patch) for p in result.patches)
    assert [r.status for r in result.patch_results].count(Status.MAX_ITERATIONS) == 1
    # Every node located, but the result says a patch did not meet its tolerances.
    assert result.dropped.size == 0
    assert result.status is Status.MAX_ITERATIONS
    np.testing.assert_allclose(result.locations, serial_run.locations, atol=1e-9)


def test_a_patch_that_broke_down_is_dropped_not_stitched(noisy_instance, serial_run):
    truth, edges, directions = noisy_instance
    patch = serial_run.patches[-1]
    solver = StatusOnPatch(_patch_directions(edges, directions, patch), Status.NUMERICAL_ERROR)
    options = _serial(max_patch_size=30, max_split_depth=0)
    result = estimate_locations_distributed(edges, directions, truth.shape[0], options,
                                            patch_solver=solver)
    assert result.num_failed_patches == 1
    assert not any(np.array_equal(p, patch) for p in result.patches)
    # patch_results are those of the patches stitched, every one SOLVED.
    assert len(result.patch_results) == len(result.patches)
    assert all(r.status is Status.SOLVED for r in result.patch_results)
    assert result.status is Status.PARTIAL
    located = ~np.isnan(result.locations[:, 0])
    np.testing.assert_array_equal(np.flatnonzero(~located), result.dropped)
    # Nodes the other patches cover are still located, and well.
    covered = np.unique(np.concatenate(result.patches))
    np.testing.assert_array_equal(np.flatnonzero(located), covered)
    assert nrmse(result.locations[located], truth[located]) < 0.3


class UnfinishedAbove:
    """Patch solver whose SDR on more than ``max_nodes`` nodes stops with ``status`` and wrong
    locations (a piece reflected, as an untight relaxation leaves it); smaller ones solve."""

    def __init__(self, max_nodes: int, status: Status) -> None:
        self.max_nodes, self.status = max_nodes, status

    def __call__(self, edges, directions, num_nodes, options):
        result = estimate_locations(edges, directions, num_nodes, options)
        if num_nodes <= self.max_nodes:
            return result
        wrong = result.locations.copy()
        wrong[: num_nodes // 3] *= -1
        return dataclasses.replace(result, status=self.status, locations=wrong)


@pytest.mark.parametrize("status", [Status.MAX_ITERATIONS, Status.NUMERICAL_ERROR])
def test_unfinished_patches_are_solved_again_as_smaller_patches(status, caplog):
    rng = np.random.default_rng(11)
    n = 90
    truth = rng.normal(size=(n, 3))
    edges = random_rigid_graph(n, 20, 6, rng)
    directions = truth[edges[:, 0]] - truth[edges[:, 1]]
    solver = UnfinishedAbove(24, status)
    with caplog.at_level(logging.INFO, logger="colmap_sdr.locations.distributed.splitting"):
        result = estimate_locations_distributed(edges, directions, n, _serial(max_patch_size=40),
                                                patch_solver=solver)
    assert "solved again as" in caplog.text
    # Every stitched patch is one the solver finished; the noiseless lines are recovered.
    assert max(p.size for p in result.patches) <= 24
    assert all(r.status is Status.SOLVED for r in result.patch_results)
    assert result.status is Status.SOLVED and result.dropped.size == 0
    assert _congruence_residual(result.locations, truth) < 1e-5
    # Without the splitting the unfinished patches are stitched as they are (or dropped) and
    # the locations are wrong.
    unsplit = estimate_locations_distributed(edges, directions, n,
                                             _serial(max_patch_size=40, max_split_depth=0),
                                             patch_solver=solver)
    assert unsplit.status is not Status.SOLVED
    if status is Status.MAX_ITERATIONS:
        assert _congruence_residual(unsplit.locations, truth) > 0.1


def test_a_patch_too_small_to_split_is_stitched_as_it_is():
    rng = np.random.default_rng(3)
    n = 30
    truth = rng.normal(size=(n, 3))
    edges = random_rigid_graph(n, 12, 6, rng)
    directions = truth[edges[:, 0]] - truth[edges[:, 1]]
    # min_patch_size 16: no half of a 30-node patch may be a patch.
    options = _serial(max_patch_size=40, min_patch_size=16)
    result = estimate_locations_distributed(edges, directions, n, options,
                                            patch_solver=UnfinishedAbove(10, Status.MAX_ITERATIONS))
    assert len(result.patches) == 1 and result.status is Status.MAX_ITERATIONS


def test_a_stitching_that_did_not_solve_gives_no_locations(noisy_instance, monkeypatch):
    truth, edges, directions = noisy_instance
    n = truth.shape[0]
    real = distributed.stitch_patches

    def unsolved(*args, **kwargs):
        return dataclasses.replace(real(*args, **kwargs), status=Status.MAX_ITERATIONS)

    monkeypatch.setattr(distributed, "stitch_patches", unsolved)
    result = estimate_locations_distributed(edges, directions, n, _serial(max_patch_size=30))
    assert result.stitch_status is Status.MAX_ITERATIONS
    assert result.status is Status.NUMERICAL_ERROR
    assert np.all(np.isnan(result.locations))
    np.testing.assert_array_equal(result.dropped, np.arange(n))
    assert np.all(np.isnan(result.patch_scales))


# --- bad input ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"max_patch_size": 3}, "max_patch_size"),
        ({"executor": "mpi"}, "executor"),
        ({"max_retries": -1}, "max_retries"),
        ({"num_workers": 0}, "num_workers"),
        ({"core_fraction": 1.5}, "core_fraction"),
        ({"disconnected_patch_graph": "drop"}, "disconnected_patch_graph"),
        ({"max_extension_rounds": -1}, "max_extension_rounds"),
        ({"threads_per_patch": 0}, "threads_per_patch"),
    ],
)
def test_bad_options_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DistributedOptions(**kwargs)


def test_dask_without_a_scheduler_or_a_client_raises_at_the_call():
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    options = DistributedOptions(executor="dask", show_progress=False)
    with pytest.raises(ValueError, match="scheduler_address"):
        estimate_locations_distributed(edges, np.ones((3, 3)), 3, options)


def test_dask_not_installed_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # the import raises ImportError
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    options = DistributedOptions(executor="dask", scheduler_address="tcp://127.0.0.1:8786", show_progress=False)
    with pytest.raises(ImportError, match=re.escape('pip install "colmap-sdr[dask]"')):
        estimate_locations_distributed(edges, np.ones((3, 3)), 3, options)


def test_options_are_plain_data():
    options = DistributedOptions(max_patch_size=70, executor="dask", scheduler_address="tcp://host:8786")
    assert DistributedOptions.from_dict(options.to_dict()) == options
    assert dataclasses.asdict(options)["local"]["method"] == "sdr"


def test_bad_input_raises(rng):
    edges = np.array([[0, 1], [1, 2], [0, 2]])
    with pytest.raises(ValueError, match="directions.shape"):
        estimate_locations_distributed(edges, np.ones((2, 3)), 3, _serial())
    with pytest.raises(ValueError, match="disconnected"):
        estimate_locations_distributed(np.array([[0, 1], [2, 3]]), np.ones((2, 3)), 4, _serial())
    with pytest.raises(ValueError, match="self-loop"):
        estimate_locations_distributed(np.array([[0, 0], [0, 1]]), np.ones((2, 3)), 2, _serial())
    with pytest.raises(ValueError, match="one of each per patch"):
        stitch_patches([np.arange(3)], [], np.ones(1))
    with pytest.raises(ValueError, match="pairwise.shape"):
        synchronize_signs(3, np.array([[0, 1]]), np.ones(2))


def test_the_process_pool_runs_an_unguarded_script_once(tmp_path):
    # A user's script without `if __name__ == "__main__":`. The pool's start method is chosen
    # (fork where there is one): spawn and forkserver would import the script again in every
    # worker, run its solve there, and break the pool.
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent("""
        import numpy as np
        from colmap_sdr import DistributedOptions, estimate_locations_distributed
        from colmap_sdr.locations.synthetic import noisy_directions, random_rigid_graph

        print("top level", flush=True)
        rng = np.random.default_rng(7)
        truth = rng.normal(size=(60, 3))
        edges = random_rigid_graph(60, 18, 6, rng)
        directions = noisy_directions(truth, edges, 0.01, 0.0, rng)
        options = DistributedOptions(max_patch_size=30, executor="process", num_workers=2,
                                     show_progress=False, max_retries=0)
        result = estimate_locations_distributed(edges, directions, 60, options)
        print(result.status.name, len(result.patch_results), flush=True)
    """))
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.split("\n")
    assert lines.count("top level") == 1, run.stdout
    status, patches = lines[1].split()
    assert status == "SOLVED" and int(patches) >= 2, run.stdout
