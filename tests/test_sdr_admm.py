import numpy as np

import pytest

from colmap_sdr import AdmmOptions, LocationProblem, LowRankOptions, Status
from colmap_sdr.locations.admm import solve_sdr_admm
from colmap_sdr.locations.admm_operators import EdgeOperators
from colmap_sdr.locations.lowrank import solve_sdr_lowrank
from colmap_sdr.locations.synthetic import erdos_renyi_edges, noisy_directions, random_rigid_graph


def _problem(n: int = 12, seed: int = 1) -> LocationProblem:
    rng = np.random.default_rng(seed)
    truth = rng.standard_normal((n, 3))
    edges = erdos_renyi_edges(n, 6, rng)
    return LocationProblem(
        edges=edges, directions=noisy_directions(truth, edges, 0.05, 0.0, rng), num_nodes=n
    )


def test_matrix_free_eigensolver_follows_the_dense_iterates():
    # The LOBPCG path on F = sparse - low rank must reproduce the dense eigh path of (C.18d).
    problem = _problem()
    dense = solve_sdr_admm(problem, AdmmOptions(max_iterations=150, dense_max_dim=10_000))
    lobpcg = solve_sdr_admm(problem, AdmmOptions(max_iterations=150, dense_max_dim=0))
    assert abs(dense.objective - lobpcg.objective) <= 1e-8 * abs(dense.objective)
    t_dense = dense.factor @ dense.factor.T
    t_lobpcg = lobpcg.factor @ lobpcg.factor.T
    assert np.linalg.norm(t_dense - t_lobpcg) <= 1e-6 * np.linalg.norm(t_dense)


def test_lemma_c1_inverse_matches_the_dense_operator():
    # (B~ B~* + I)^-1 applied through the n x n signless Laplacian equals the explicit m x m inverse.
    problem = _problem(n=9, seed=3)
    ops = EdgeOperators(problem)
    n, d, m = problem.num_nodes, problem.dim, problem.num_edges
    rows = []
    for i, j in problem.edges:
        a = np.zeros(n)
        a[i], a[j] = 1.0, -1.0
        rows.append(np.kron(np.outer(a, a), np.eye(d)).ravel())
    b = np.array(rows)
    z = np.random.default_rng(0).standard_normal(m)
    expected = np.linalg.solve(b @ b.T + np.eye(m), z)
    np.testing.assert_allclose(ops.solve_bbstar_plus_identity(z), expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ops.bbstar(z), b @ b.T @ z, rtol=1e-12)


def test_adm_reaches_the_certified_optimum():
    # Issue 13, item 4: at a moderate n the ADM's objective meets the certified low-rank optimum
    # to 1e-4 relative. This instance takes 686 iterations with the defaults (measured); the
    # defaults before the adaptive penalty and step 1.6 are not required to pass it.
    rng = np.random.default_rng(7)
    n = 30
    edges = random_rigid_graph(n, n / 4, 3, rng)
    truth = rng.standard_normal((n, 3))
    problem = LocationProblem(
        edges=edges, directions=noisy_directions(truth, edges, 0.05, 0.05, rng), num_nodes=n
    )
    reference = solve_sdr_lowrank(problem, LowRankOptions())
    assert reference.certified is True
    solution = solve_sdr_admm(problem, AdmmOptions(max_iterations=1500))
    assert solution.status is Status.SOLVED
    assert solution.objective == pytest.approx(reference.objective, rel=1e-4)
    # The returned T is the PSD iterate T_hat, feasible to the tolerance.
    w = solution.factor.reshape(n, 3, -1)
    diff = w[edges[:, 0]] - w[edges[:, 1]]
    # (pinf < 1e-5 bounds every violation by 1e-5 (1 + sqrt m) < 2e-4.)
    assert np.einsum("mdr,mdr->m", diff, diff).min() >= 1.0 - 2e-4


def test_step_size_outside_the_convergent_range_is_refused():
    with pytest.raises(ValueError, match="step_size"):
        AdmmOptions(step_size=1.7)
