import numpy as np

from colmap_sdr import AdmmOptions, LocationProblem
from colmap_sdr.locations.admm import _EdgeOperators, solve_sdr_admm
from colmap_sdr.locations.synthetic import erdos_renyi_edges, noisy_directions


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
    ops = _EdgeOperators(problem)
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
