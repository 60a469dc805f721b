"""Iterative EVM rotations (seed section 4.1) against synthetic ground truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_sdr.core.status import Status
from colmap_sdr.motion import evm
from colmap_sdr.motion.rotations import (
    RotationOptions,
    RotationRefineOptions,
    RotationStop,
    aligned_rotation_errors_deg,
    eigenvector_method,
    estimate_rotations,
)


# The seed's single EVM pass (its reference [3]), without the robust refinement.
NO_REFINE = RotationRefineOptions(enabled=False)
SINGLE_PASS = RotationOptions(max_iterations=1, refine=NO_REFINE)


def random_graph(rng: np.random.Generator, n: int, m: int) -> np.ndarray:
    """A ring (so the graph is connected) plus random chords, m edges in all, i < j."""
    pairs = {tuple(sorted((k, (k + 1) % n))) for k in range(n)}
    while len(pairs) < m:
        a, b = rng.integers(n, size=2)
        if a != b:
            pairs.add((min(a, b), max(a, b)))
    return np.array(sorted(pairs), dtype=np.int64)


def relative_of(truth: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """COLMAP's cam2_from_cam1 rotation R_j R_i^T of each edge."""
    return truth[edges[:, 1]] @ np.swapaxes(truth[edges[:, 0]], 1, 2)


def perturb(rng: np.random.Generator, rotations: np.ndarray, sigma_deg: float) -> np.ndarray:
    axis_angle = rng.normal(size=(rotations.shape[0], 3)) * np.radians(sigma_deg) / np.sqrt(3)
    return Rotation.from_rotvec(axis_angle).as_matrix() @ rotations


def aligned_errors_deg(estimate: np.ndarray, truth: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    return aligned_rotation_errors_deg(estimate[nodes], truth[nodes])


def corrupted_problem(rng, n=60, m=400, sigma_deg=0.5, outlier_fraction=0.15):
    truth = Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()
    edges = random_graph(rng, n, m)
    relative = perturb(rng, relative_of(truth, edges), sigma_deg)
    outliers = rng.random(m) < outlier_fraction
    relative[outliers] = Rotation.random(int(outliers.sum()), random_state=7).as_matrix()
    return truth, edges, relative, outliers


def test_exact_measurements_are_recovered_exactly(rng):
    n = 30
    truth = Rotation.random(n, random_state=1).as_matrix()
    edges = random_graph(rng, n, 90)
    result = estimate_rotations(n, edges, relative_of(truth, edges))
    assert result.status is Status.SOLVED and result.stop_reason is RotationStop.CONVERGED
    assert result.kept_nodes.tolist() == list(range(n))
    assert result.inlier_edges.tolist() == list(range(90))
    assert aligned_errors_deg(result.rotations, truth, result.kept_nodes).max() < 1e-6
    # Exact data: the three leading eigenvalues of D^-1/2 H D^-1/2 are 1.
    np.testing.assert_allclose(result.eigenvalues[:3], 1.0, atol=1e-9)
    assert result.spectral_gap > 0.05
    # Returned rotations are proper rotations.
    r = result.rotations
    np.testing.assert_allclose(r @ np.swapaxes(r, 1, 2), np.broadcast_to(np.eye(3), r.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-9)


def test_convention_matches_seed_consistency_error(rng):
    """||R_j R_i^T - R_rel||_F equals the seed's ||S_i^T S_j - R_ij||_F with S = R^T, R_ij = R_rel^T."""
    truth, edges, relative, _ = corrupted_problem(rng, n=20, m=60, outlier_fraction=0.0)
    s = np.swapaxes(truth, 1, 2)
    seed = np.linalg.norm(
        (np.swapaxes(s[edges[:, 0]], 1, 2) @ s[edges[:, 1]] - np.swapaxes(relative, 1, 2)).reshape(-1, 9),
        axis=1,
    )
    np.testing.assert_allclose(evm._chordal_errors(truth, edges, relative), seed, atol=1e-12)


def test_noisy_measurements_within_noise(rng):
    n = 80
    truth = Rotation.random(n, random_state=2).as_matrix()
    edges = random_graph(rng, n, 600)
    relative = perturb(rng, relative_of(truth, edges), 1.0)
    result = estimate_rotations(n, edges, relative)
    errors = aligned_errors_deg(result.rotations, truth, result.kept_nodes)
    # Averaging ~15 edges per camera shrinks the 1 degree edge noise well below 1 degree.
    assert errors.mean() < 0.5
    assert errors.max() < 1.0


@pytest.mark.parametrize(
    "options",
    [
        RotationOptions(),
        RotationOptions(refine=NO_REFINE),
        RotationOptions(outlier_rule="mean_std", refine=NO_REFINE),
        RotationOptions(outlier_rule="fraction", outlier_fraction=0.1, refine=NO_REFINE),
        RotationOptions(outlier_rule="threshold", max_consistency_error_deg=15.0,
                        refine=NO_REFINE),
    ],
    ids=["default", "robust_rule", "mean_std", "fraction", "threshold"],
)
def test_iterative_evm_removes_outliers_and_beats_single_pass(rng, options):
    truth, edges, relative, outliers = corrupted_problem(rng)
    single = estimate_rotations(truth.shape[0], edges, relative, SINGLE_PASS)
    robust = estimate_rotations(truth.shape[0], edges, relative, options)
    assert robust.status is Status.SOLVED and robust.stop_reason is RotationStop.CONVERGED
    assert robust.iterations > 1
    kept = np.zeros(edges.shape[0], dtype=bool)
    kept[robust.inlier_edges] = True
    assert not np.any(kept & outliers), "a corrupted relative rotation survived"
    # Most clean edges stay: the floor keeps the rules from eating the clean tail.
    assert np.count_nonzero(kept) >= 0.85 * np.count_nonzero(~outliers)
    single_errors = aligned_errors_deg(single.rotations, truth, single.kept_nodes)
    robust_errors = aligned_errors_deg(robust.rotations, truth, robust.kept_nodes)
    assert robust_errors.mean() < 0.5
    assert robust_errors.mean() < 0.25 * single_errors.mean()
    # The reported consistency errors single out the corrupted edges.
    assert np.nanmin(robust.consistency_errors_deg[outliers]) > np.nanmax(
        robust.consistency_errors_deg[~outliers]
    )


def test_aligned_errors_remove_the_gauge(rng):
    truth = Rotation.random(10, random_state=8).as_matrix()
    gauge = Rotation.random(random_state=9).as_matrix()
    np.testing.assert_allclose(aligned_rotation_errors_deg(truth @ gauge, truth), 0.0, atol=1e-6)
    tilted = truth.copy()
    tilted[0] = Rotation.from_rotvec([0.0, 0.0, np.radians(10.0)]).as_matrix() @ tilted[0]
    errors = aligned_rotation_errors_deg(tilted @ gauge, truth)
    assert 8.0 < errors[0] < 10.0 and np.all(errors[1:] < 1.1)


def test_history_records_each_pass(rng):
    truth, edges, relative, outliers = corrupted_problem(rng)
    result = estimate_rotations(truth.shape[0], edges, relative, RotationOptions(refine=NO_REFINE))
    assert len(result.history) == result.iterations
    assert result.history[0].num_edges == edges.shape[0]
    assert result.history[-1].num_edges == result.inlier_edges.size
    means = [h.mean_error_deg for h in result.history]
    assert means[-1] < means[0]


def test_keeps_largest_component_and_marks_the_rest(rng):
    truth = Rotation.random(12, random_state=3).as_matrix()
    big = random_graph(rng, 8, 16)
    small = np.array([[8, 9], [9, 10], [10, 11], [8, 11]])
    edges = np.concatenate([big, small])
    result = estimate_rotations(12, edges, relative_of(truth, edges))
    assert result.kept_nodes.tolist() == list(range(8))
    assert np.all(np.isnan(result.rotations[8:]))
    assert result.inlier_edges.tolist() == list(range(big.shape[0]))
    assert np.all(np.isnan(result.consistency_errors_deg[big.shape[0]:]))
    assert aligned_errors_deg(result.rotations, truth, result.kept_nodes).max() < 1e-6


def test_removal_budget_stops_the_loop(rng):
    truth, edges, relative, _ = corrupted_problem(rng)
    result = estimate_rotations(truth.shape[0], edges, relative, RotationOptions(max_removed_fraction=0.0))
    assert result.stop_reason is RotationStop.MAX_REMOVED and result.status is Status.MAX_ITERATIONS
    assert result.inlier_edges.size == edges.shape[0]


def test_sparse_and_dense_eigensolvers_agree(rng, monkeypatch):
    n = 250  # 750 > the dense limit: the sparse path
    truth = Rotation.random(n, random_state=4).as_matrix()
    edges = random_graph(rng, n, 1500)
    relative = perturb(rng, relative_of(truth, edges), 2.0)
    sparse, sparse_values = eigenvector_method(n, edges, relative)
    monkeypatch.setattr(evm, "_DENSE_EIGEN_MAX_SIZE", 10 * n)
    dense, dense_values = eigenvector_method(n, edges, relative)
    np.testing.assert_allclose(sparse_values, dense_values, atol=1e-8)
    assert aligned_errors_deg(sparse, dense, np.arange(n)).max() < 1e-5


def test_edge_orientation_is_respected(rng):
    """Flipping an edge to (j, i) with the inverse rotation describes the same measurement."""
    n = 20
    truth = Rotation.random(n, random_state=5).as_matrix()
    edges = random_graph(rng, n, 50)
    relative = relative_of(truth, edges)
    flip = rng.random(50) < 0.5
    edges[flip] = edges[flip, ::-1]
    relative[flip] = np.swapaxes(relative[flip], 1, 2)
    result = estimate_rotations(n, edges, relative)
    assert aligned_errors_deg(result.rotations, truth, result.kept_nodes).max() < 1e-6


@pytest.mark.parametrize(
    ("edges", "relative", "message"),
    [
        (np.array([[0, 1], [1, 2]]), np.tile(np.eye(3), (3, 1, 1)), r"relative_rotations.shape"),
        (np.array([[0, 1], [1, 2]]), np.stack([np.eye(3), 2 * np.eye(3)]), "not a rotation"),
        (np.array([[0, 1], [1, 2]]), np.stack([np.eye(3), -np.eye(3)]), "not a rotation"),
        (np.array([[0, 0], [1, 2]]), np.tile(np.eye(3), (2, 1, 1)), "self-loop"),
        (np.array([[0, 1], [1, 2]]), np.stack([np.eye(3), np.full((3, 3), np.nan)]), "non-finite"),
    ],
)
def test_bad_input_raises(edges, relative, message):
    with pytest.raises(ValueError, match=message):
        estimate_rotations(3, edges, relative)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"num_std": 0.0},
        {"outlier_fraction": 1.0},
        {"max_iterations": 0},
        {"max_removed_fraction": 1.0},
        {"outlier_rule": "median"},
        {"min_outlier_error_deg": -1.0},
        {"num_mad": 0.0},
        {"max_pass_removed_fraction": 0.0},
        {"max_pass_removed_fraction": 1.5},
    ],
)
def test_bad_options_raise(kwargs):
    with pytest.raises(ValueError):
        RotationOptions(**kwargs)
