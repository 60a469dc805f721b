"""Synthetic problems: random graphs of section 5.1 and the noise model (5.1)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from colmap_sdr.core.graph import degrees, require_connected, validate_edges
from colmap_sdr.motion.rigidity import is_parallel_rigid
from colmap_sdr.locations.synthetic import erdos_renyi_edges, noisy_directions, random_rigid_graph


def complete_edges(n: int) -> np.ndarray:
    i, j = np.triu_indices(n, k=1)
    return np.stack([i, j], axis=1)


def clean_directions(locations: np.ndarray, edges: np.ndarray) -> np.ndarray:
    diff = locations[edges[:, 0]] - locations[edges[:, 1]]
    return diff / np.linalg.norm(diff, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def many_edges() -> tuple[np.ndarray, np.ndarray]:
    """K_200: 19,900 edges, enough for the sample statistics below."""
    locations = np.random.default_rng(7).standard_normal((200, 3))
    return locations, complete_edges(200)


def test_no_noise_gives_the_true_directions(many_edges, rng):
    locations, edges = many_edges
    directions = noisy_directions(locations, edges, 0.0, 0.0, rng)
    np.testing.assert_allclose(directions, clean_directions(locations, edges), atol=1e-15)


@pytest.mark.parametrize(("sigma", "p"), [(0.0, 0.0), (0.1, 0.0), (0.0, 0.5), (1.0, 0.2)])
def test_directions_are_unit_vectors(many_edges, sigma, p, rng):
    locations, edges = many_edges
    directions = noisy_directions(locations, edges, sigma, p, rng)
    assert directions.shape == edges.shape[:1] + (3,)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, atol=1e-14)


def test_p_one_gives_uniform_directions(many_edges, rng):
    """gamma^U of (5.1): uniform on S^2, whatever the truth."""
    locations, edges = many_edges
    directions = noisy_directions(locations, edges, 0.0, 1.0, rng)
    count = edges.shape[0]
    # Mean zero and second moment I/3 within about 4 standard errors.
    assert np.abs(directions.mean(axis=0)).max() < 4.0 / np.sqrt(3.0 * count)
    np.testing.assert_allclose(directions.T @ directions / count, np.eye(3) / 3.0, atol=0.015)
    # Archimedes: each coordinate of a uniform point on S^2 is uniform on [-1, 1].
    for axis in range(3):
        assert stats.kstest(directions[:, axis], stats.uniform(loc=-1.0, scale=2.0).cdf).pvalue > 1e-3
    # No trace of the true directions left.
    along = np.abs(np.sum(directions * clean_directions(locations, edges), axis=1))
    assert stats.kstest(along, stats.uniform().cdf).pvalue > 1e-3


def test_outlier_fraction_is_p(many_edges, rng):
    locations, edges = many_edges
    p = 0.3
    directions = noisy_directions(locations, edges, 0.0, p, rng)
    kept = np.all(np.abs(directions - clean_directions(locations, edges)) < 1e-12, axis=1)
    count = edges.shape[0]
    assert abs((1.0 - kept.mean()) - p) < 4.0 * np.sqrt(p * (1.0 - p) / count)


def test_small_gaussian_noise_has_the_expected_spread(many_edges, rng):
    """gamma0 + sigma N(0, I_3), normalised: to first order the error is sigma times the
    component of the Gaussian orthogonal to gamma0, so E ||gamma - gamma0||^2 = 2 sigma^2 and the
    error is orthogonal to gamma0 on average."""
    locations, edges = many_edges
    sigma = 0.01
    clean = clean_directions(locations, edges)
    error = noisy_directions(locations, edges, sigma, 0.0, rng) - clean
    mean_sq = np.mean(np.sum(error**2, axis=1))
    assert mean_sq == pytest.approx(2.0 * sigma**2, rel=0.03)
    along = np.sum(error * clean, axis=1)
    assert np.mean(np.abs(along)) < 0.01 * np.sqrt(mean_sq)


def test_noise_is_reproducible(many_edges):
    locations, edges = many_edges
    a = noisy_directions(locations, edges, 0.1, 0.1, np.random.default_rng(3))
    b = noisy_directions(locations, edges, 0.1, 0.1, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(("n", "average_degree"), [(60, 10.0), (200, 50.0), (30, 100.0)])
def test_erdos_renyi_edges(n, average_degree, rng):
    edges = erdos_renyi_edges(n, average_degree, rng)
    validate_edges(edges, n)  # no self-loop, no duplicate, indices in range
    assert np.all(edges[:, 0] < edges[:, 1])
    expected = min(average_degree, n - 1)
    m_mean = expected * n / 2
    # m is binomial with mean n * degree / 2; allow 4 standard deviations.
    p = expected / (n - 1)
    assert abs(edges.shape[0] - m_mean) <= 4.0 * np.sqrt(m_mean * (1.0 - p)) + 1e-9


@pytest.mark.parametrize(("n", "dim"), [(100, 3), (40, 2)])
def test_random_rigid_graph_matches_section_5_1(n, dim, rng):
    """Average degree n/4, minimum degree exactly 3n/100 (at least dim), parallel rigid."""
    min_degree = max(3 * n // 100, dim)
    edges = random_rigid_graph(n, n / 4, min_degree, rng, dim=dim)
    validate_edges(edges, n)
    require_connected(n, edges)
    deg = degrees(n, edges)
    assert deg.min() == min_degree
    assert abs(deg.mean() - n / 4) < 0.15 * n / 4
    assert is_parallel_rigid(n, edges, dim=dim, random_seed=11)


def test_random_rigid_graph_gives_up_on_impossible_requests(rng):
    # A minimum degree above the Erdos-Renyi degree can never be met.
    with pytest.raises(RuntimeError, match="no parallel rigid graph"):
        random_rigid_graph(30, 3.0, 20, rng, max_tries=5)


@pytest.mark.parametrize(("sigma", "p", "message"), [
    (0.1, 2.0, r"outlier_probability=2.0 but expected a number in \[0, 1\]"),
    (0.1, -0.5, r"outlier_probability=-0.5 but expected a number in \[0, 1\]"),
    (-1.0, 0.0, r"sigma=-1.0 but expected a number >= 0"),
    (float("nan"), 0.0, r"sigma=nan but expected a number >= 0"),
])
def test_the_noise_model_refuses_values_outside_its_range(many_edges, rng, sigma, p, message):
    locations, edges = many_edges
    with pytest.raises(ValueError, match=message):
        noisy_directions(locations, edges, sigma, p, rng)
