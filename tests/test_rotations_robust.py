"""The robust rotation stage of issue 12: the ROBUST outlier rule and the IRLS refinement.

Synthetic graphs with known rotations, in the spirit of the noise model (5.1) of seed section
5.1: every relative rotation is perturbed by Gaussian rotation-vector noise, and a fraction of
them is replaced by uniformly random rotations.
"""

from __future__ import annotations

import typing

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from colmap_sdr.core.graph import connected_components, minimum_spanning_forest_edges
from colmap_sdr.core.options import Options
from colmap_sdr.core.status import Status
from colmap_sdr.motion.rotation_refine import (
    RobustLoss,
    RotationRefineOptions,
    loss_scale_deg,
    refine_rotations,
    residual_vectors,
    robust_threshold_deg,
)
from colmap_sdr.motion.rotations import (
    RotationOptions,
    RotationStop,
    aligned_rotation_errors_deg,
    estimate_rotations,
)

NO_REFINE = RotationRefineOptions(enabled=False)
# The seed's rule as it was the default before issue 12.
OLD_RULE = RotationOptions(outlier_rule="mean_std", refine=NO_REFINE)


def sparse_graph(rng: np.random.Generator, n: int, chords_per_node: int) -> np.ndarray:
    """A ring plus chords between nearby nodes (a camera path, as in a walk around a scene)."""
    pairs = {(k, (k + 1) % n) if k + 1 < n else (0, n - 1) for k in range(n)}
    while len(pairs) < n * (1 + chords_per_node):
        a = int(rng.integers(n))
        b = (a + int(rng.integers(2, 8))) % n
        pairs.add((min(a, b), max(a, b)))
    return np.array(sorted(pairs), dtype=np.int64)


def noisy_problem(seed: int, n: int, sigma_deg: float, outlier_fraction: float, chords: int = 4,
                  heavy_tail: bool = False):
    """Known rotations, a ring-and-chords graph, noisy relative rotations and random outliers.

    With ``heavy_tail`` each edge has its own noise level, log-normally spread around
    ``sigma_deg`` (real pairs: a few degrees off, some much more, as on dino).
    """
    rng = np.random.default_rng(seed)
    truth = Rotation.random(n, random_state=seed).as_matrix()
    edges = sparse_graph(rng, n, chords)
    m = edges.shape[0]
    relative = truth[edges[:, 1]] @ np.swapaxes(truth[edges[:, 0]], 1, 2)
    sigma = sigma_deg * (np.exp(0.7 * rng.normal(size=m)) if heavy_tail else np.ones(m))
    noise = rng.normal(size=(m, 3)) * np.radians(sigma)[:, None] / np.sqrt(3)
    relative = Rotation.from_rotvec(noise).as_matrix() @ relative
    outliers = rng.random(m) < outlier_fraction
    relative[outliers] = Rotation.random(int(outliers.sum()), random_state=seed + 1).as_matrix()
    return truth, edges, relative, outliers


def errors_deg(result, truth: np.ndarray) -> np.ndarray:
    nodes = result.kept_nodes
    return aligned_rotation_errors_deg(result.rotations[nodes], truth[nodes])


def test_noisy_graph_keeps_its_edges_and_beats_the_old_rule():
    """Heavy-tailed noise of about 3 degrees and 3 % outliers on sparse camera paths (about 10
    edges per camera): the old MEAN_STD rule keeps cutting the noise tail (a third of the clean
    edges go); the new default keeps over 80 % of them in one connected graph, no outlier, and
    a lower error than the old rule on every seed."""
    old_means, new_means = [], []
    for seed in range(4):
        truth, edges, relative, outliers = noisy_problem(seed, 120, 3.0, 0.03, chords=5,
                                                         heavy_tail=True)
        n = truth.shape[0]
        old = estimate_rotations(n, edges, relative, OLD_RULE)
        new = estimate_rotations(n, edges, relative)
        assert new.status is Status.SOLVED and new.stop_reason is RotationStop.CONVERGED
        assert new.kept_nodes.size == n
        assert connected_components(n, edges[new.inlier_edges])[0] == 1
        kept = np.zeros(edges.shape[0], dtype=bool)
        kept[new.inlier_edges] = True
        assert not np.any(kept & outliers)
        clean = np.count_nonzero(~outliers)
        assert np.count_nonzero(kept) >= 0.8 * clean
        assert old.inlier_edges.size < 0.75 * clean
        old_means.append(errors_deg(old, truth).mean())
        new_means.append(errors_deg(new, truth).mean())
    assert np.all(np.array(new_means) < np.array(old_means))
    assert np.sum(new_means) < 0.9 * np.sum(old_means)


def test_refinement_lowers_the_error_under_heavy_tailed_noise():
    """The ROBUST passes alone keep the edges within the noise threshold with equal weight; the
    Geman-McClure IRLS down-weights the noisier ones and lowers the error on every seed."""
    for seed in range(4):
        truth, edges, relative, _ = noisy_problem(seed, 120, 3.0, 0.03, chords=5, heavy_tail=True)
        evm = estimate_rotations(120, edges, relative, RotationOptions(refine=NO_REFINE))
        refined = estimate_rotations(120, edges, relative)
        assert refined.refine_status is Status.SOLVED
        assert errors_deg(refined, truth).mean() < 0.95 * errors_deg(evm, truth).mean()


def test_noiseless_graph_is_recovered_exactly_and_keeps_every_edge():
    truth, edges, relative, _ = noisy_problem(4, 40, 0.0, 0.0)
    result = estimate_rotations(truth.shape[0], edges, relative)
    assert result.status is Status.SOLVED and result.refine_status is Status.SOLVED
    assert result.inlier_edges.tolist() == list(range(edges.shape[0]))
    assert errors_deg(result, truth).max() < 1e-6
    assert result.iterations == 1
    assert result.refine_iterations <= 2


def test_outliers_removed_and_reported_with_refinement():
    truth, edges, relative, outliers = noisy_problem(5, 80, 1.0, 0.2, chords=6)
    result = estimate_rotations(truth.shape[0], edges, relative)
    assert result.status is Status.SOLVED
    kept = np.zeros(edges.shape[0], dtype=bool)
    kept[result.inlier_edges] = True
    assert not np.any(kept & outliers)
    assert np.count_nonzero(kept & ~outliers) >= 0.9 * np.count_nonzero(~outliers)
    assert result.inlier_threshold_deg >= RotationOptions().min_outlier_error_deg
    # The consistency errors say why: every removed edge is beyond the reported threshold,
    # unless it is a spanning-tree edge (it is then kept).
    assert np.all(result.consistency_errors_deg[~kept] > result.inlier_threshold_deg - 1e-9)
    assert errors_deg(result, truth).mean() < 0.5


def test_refinement_lowers_the_error_of_a_single_evm_pass():
    """One EVM pass on a graph with 20 % outliers is dragged off by them; the robust IRLS after it
    recovers the rotations to within the noise."""
    truth, edges, relative, _ = noisy_problem(6, 60, 1.0, 0.2, chords=6)
    n = truth.shape[0]
    single = estimate_rotations(n, edges, relative, RotationOptions(max_iterations=1, refine=NO_REFINE))
    refined = estimate_rotations(n, edges, relative, RotationOptions(max_iterations=1))
    assert refined.refine_status is Status.SOLVED and refined.refine_iterations > 1
    before, after = errors_deg(single, truth), errors_deg(refined, truth)
    assert before.mean() > 2.0
    assert after.mean() < 0.25 * before.mean()
    assert after.mean() < 0.6


@pytest.mark.parametrize("loss", typing.get_args(RobustLoss))
def test_refine_rotations_converges_to_exact_rotations(loss):
    rng = np.random.default_rng(7)
    truth, edges, relative, _ = noisy_problem(7, 30, 0.0, 0.0)
    start = Rotation.from_rotvec(rng.normal(size=(30, 3)) * 0.05).as_matrix() @ truth
    result = refine_rotations(start, edges, relative, RotationRefineOptions(loss=loss))
    assert result.status is Status.SOLVED
    assert aligned_rotation_errors_deg(result.rotations, truth).max() < 1e-5
    assert result.residuals_deg.max() < 1e-5


def test_refine_is_a_geman_mcclure_descent():
    """The IRLS objective sum rho(theta_e) goes down from the EVM's start (Geman-McClure)."""
    truth, edges, relative, _ = noisy_problem(8, 60, 2.0, 0.15, chords=6)
    start = estimate_rotations(60, edges, relative, RotationOptions(max_iterations=1, refine=NO_REFINE))
    options = RotationRefineOptions(loss_scale_deg=5.0)
    result = refine_rotations(start.rotations, edges, relative, options)

    def cost(rotations):
        theta = np.degrees(np.linalg.norm(residual_vectors(rotations, edges, relative), axis=1))
        return np.sum(theta**2 / (theta**2 + 25.0))

    assert cost(result.rotations) < 0.8 * cost(start.rotations)
    assert result.loss_scale_deg == 5.0


def test_residual_vectors_are_the_logarithm():
    rng = np.random.default_rng(9)
    rotations = Rotation.random(6, random_state=9).as_matrix()
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [0, 5]])
    relative = Rotation.random(6, random_state=10).as_matrix()
    relative[0] = rotations[1] @ rotations[0].T  # exact: zero residual
    expected = Rotation.from_matrix(relative @ rotations[edges[:, 0]] @ np.swapaxes(
        rotations[edges[:, 1]], 1, 2)).as_rotvec()
    np.testing.assert_allclose(residual_vectors(rotations, edges, relative), expected, atol=1e-9)
    assert rng is not None


def test_robust_threshold_follows_the_noise_not_the_outliers():
    rng = np.random.default_rng(11)
    clean = np.abs(rng.normal(size=900)) * 2.0
    with_outliers = np.concatenate([clean, rng.uniform(30, 180, size=100)])
    low = robust_threshold_deg(clean, 3.0, 1.0)
    high = robust_threshold_deg(with_outliers, 3.0, 1.0)
    assert 4.0 < low < 9.0 and low <= high < 1.3 * low
    assert robust_threshold_deg(np.zeros(50), 3.0, 2.0) == 2.0


def test_loss_scale_tied_to_noise_with_floor():
    angles = np.full(10, 1.5382 * 2.0)  # per-axis sigma 2 degrees
    assert loss_scale_deg(angles, RotationRefineOptions()) == pytest.approx(8.0)
    assert loss_scale_deg(np.zeros(5), RotationRefineOptions()) == 0.5
    assert loss_scale_deg(angles, RotationRefineOptions(loss_scale_deg=5.0)) == 5.0


def test_minimum_spanning_forest_edges():
    edges = np.array([[0, 1], [1, 2], [0, 2], [3, 4]])
    weights = np.array([0.0, 5.0, 1.0, 2.0])
    assert minimum_spanning_forest_edges(5, edges, weights).tolist() == [0, 2, 3]


def test_per_pass_cap_limits_removals():
    truth, edges, relative, outliers = noisy_problem(12, 60, 1.0, 0.3, chords=6)
    options = RotationOptions(max_pass_removed_fraction=0.05, refine=NO_REFINE)
    result = estimate_rotations(60, edges, relative, options)
    for before, after in zip(result.history, result.history[1:]):
        assert before.num_flagged <= int(0.05 * before.num_edges)
        assert after.num_edges == before.num_edges - before.num_flagged + before.num_readmitted
    assert result.stop_reason is RotationStop.CONVERGED
    kept = np.zeros(edges.shape[0], dtype=bool)
    kept[result.inlier_edges] = True
    assert not np.any(kept & outliers)


def test_spanning_tree_keeps_two_clusters_together():
    """Two clusters joined by two edges that disagree by 20 degrees: both are far beyond the
    noise threshold, and the old rule cuts both (the smaller cluster is lost); the new rule keeps
    one of them, every camera, and the rotations of both clusters."""
    truth_a, edges_a, relative_a, _ = noisy_problem(13, 30, 0.3, 0.0)
    small = 8
    truth = np.concatenate([truth_a, Rotation.random(small, random_state=14).as_matrix()])
    edges_b = np.array([(30 + a, 30 + b) for a in range(small) for b in range(a + 1, small)])
    bridge = np.array([[0, 30], [5, 33]])
    edges = np.concatenate([edges_a, edges_b, bridge])
    relative = np.concatenate([
        relative_a, truth[edges_b[:, 1]] @ np.swapaxes(truth[edges_b[:, 0]], 1, 2),
        truth[bridge[:, 1]] @ np.swapaxes(truth[bridge[:, 0]], 1, 2)])
    # The two joining edges disagree: +10 and -10 degrees about the same axis.
    for row, angle in ((-2, 10.0), (-1, -10.0)):
        relative[row] = Rotation.from_rotvec([0.0, 0.0, np.radians(angle)]).as_matrix() @ relative[row]
    n = truth.shape[0]
    old = estimate_rotations(n, edges, relative, OLD_RULE)
    assert old.kept_nodes.size == 30
    for options in (RotationOptions(), RotationOptions(refine=NO_REFINE)):
        result = estimate_rotations(n, edges, relative, options)
        assert result.kept_nodes.size == n
        assert connected_components(n, edges[result.inlier_edges])[0] == 1
        joining = np.isin(result.inlier_edges, [edges.shape[0] - 2, edges.shape[0] - 1])
        assert np.count_nonzero(joining) >= 1
        # One cluster is off by at most the 10 degrees of a joining edge, each one rigid.
        errors_a = aligned_rotation_errors_deg(result.rotations[:30], truth[:30])
        errors_b = aligned_rotation_errors_deg(result.rotations[30:], truth[30:])
        assert errors_a.max() < 0.5 and errors_b.max() < 0.5


@pytest.mark.parametrize(
    ("cls", "kwargs"),
    [
        (RotationOptions, {"num_mad": -1.0}),
        (RotationOptions, {"max_pass_removed_fraction": 0.0}),
        (RotationOptions, {"outlier_rule": "ROBUST"}),
        (RotationOptions, {"refine": {"enabled": False}}),
        (RotationRefineOptions, {"enabled": 1}),
        (RotationRefineOptions, {"loss": "cauchy"}),
        (RotationRefineOptions, {"loss_scale_deg": 0.0}),
        (RotationRefineOptions, {"noise_scale_multiple": float("nan")}),
        (RotationRefineOptions, {"max_iterations": 0}),
        (RotationRefineOptions, {"step_tolerance_deg": -1e-3}),
    ],
)
def test_bad_options_refused(cls, kwargs):
    with pytest.raises((ValueError, TypeError)):
        cls(**kwargs)


def test_options_from_a_toml_table():
    options = RotationOptions.from_dict(
        {"outlier_rule": "robust", "refine": {"loss": "l_half", "loss_scale_deg": 3.0}}
    )
    assert isinstance(options, Options)
    assert options.outlier_rule == "robust"
    assert options.refine.loss == "l_half" and options.refine.loss_scale_deg == 3.0
    assert RotationOptions.from_dict(options.to_dict()) == options
