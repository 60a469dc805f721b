"""The low-rank SDR's optimality certificate (locations/certificate.py): exact definiteness by a
factorisation, the certificate above the dense limit (dn > 600), and the proven gap bound.

The failure these guard against: above the dense limit the certificate used to rest on LOBPCG,
whose Ritz values can only over-estimate lambda_min(S), so an eigensolver that stopped early
(as it did at n = 1000, at its iteration cap) certified whatever point it was shown.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from colmap_sdr import LowRankOptions
from colmap_sdr.locations import LocationProblem, Status
from colmap_sdr.locations.certificate import (
    dual_slack,
    laplacian_scale,
    positive_definite,
    slack_is_psd,
)
from colmap_sdr.locations.clarabel import solve_sdr_clarabel
from colmap_sdr.locations.ls import DENSE_MAX_DIM, centroid_basis, lift_translations
from colmap_sdr.locations.dual_slack import lobpcg_min_eigen, lobpcg_start
from colmap_sdr.locations.lowrank import solve_sdr_lowrank
from colmap_sdr.locations.synthetic import noisy_directions, random_rigid_graph

PATHS = {"dense": 10**6, "sparse": 0}  # dense_max_dim selecting potrf or the sparse LDL^T


@pytest.mark.parametrize("path", sorted(PATHS))
@pytest.mark.parametrize("seed", range(4))
def test_positive_definite_agrees_with_the_spectrum(path, seed):
    a = sp.random(200, 200, density=0.03, random_state=seed)
    a = (a + a.T).tocsr()
    eigenvalues = np.linalg.eigvalsh(a.toarray())
    for shift, expected in ((-eigenvalues[0] + 1e-6, True), (-eigenvalues[0] - 1e-6, False),
                            (-eigenvalues[3], False)):
        matrix = (a + shift * sp.identity(200)).tocsr()
        verdict, direction = positive_definite(matrix, dense_max_dim=PATHS[path])
        assert verdict is expected
        if not expected:
            # The failing pivot gives a direction of non-positive curvature.
            assert direction @ (matrix @ direction) <= 0


def dense_slack_spectrum(problem: LocationProblem, z: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues of S(z) on the centred subspace, by a dense eigh (the reference)."""
    basis = centroid_basis(problem.num_nodes, problem.dim)
    return np.linalg.eigvalsh(lift_translations(dual_slack(problem, z).toarray(), basis))


@pytest.fixture(scope="module")
def problem() -> LocationProblem:
    """n = 205 (dn = 615, above the dense limit) with 5 % outliers: T* has rank > 1, so a
    rank-1 factor stops at a stationary point that is not optimal (7 % above the optimum)."""
    rng = np.random.default_rng(2)
    n = 205
    edges = random_rigid_graph(n, 12, 3, rng)
    truth = rng.standard_normal((n, 3))
    directions = noisy_directions(truth, edges, 0.01, 0.05, rng)
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=n)
    assert n * problem.dim > DENSE_MAX_DIM
    return problem


@pytest.fixture(scope="module")
def optimum(problem):
    return solve_sdr_lowrank(problem)


def stopped_lobpcg(a, x, B=None, M=None, Y=None, tol=None, maxiter=None, largest=True, **kwargs):
    """LOBPCG stopped before its first iteration: the Rayleigh-Ritz pairs of its start block."""
    if Y is not None:
        x = x - Y @ (Y.T @ x)
    q = np.linalg.qr(x)[0]
    values, w = np.linalg.eigh(q.T @ (a @ q))
    return values, q @ w


def test_a_genuine_optimum_above_the_dense_limit_is_certified(problem, optimum):
    tau = LowRankOptions().certificate_tolerance * laplacian_scale(problem)
    assert optimum.status is Status.SOLVED and optimum.certified is True
    # The factorisation decided (the dense path reports the eigenvalue itself instead).
    assert optimum.dual_slack_lower_bound == -tau
    # ... and a dense eigendecomposition agrees.
    assert dense_slack_spectrum(problem, optimum.multipliers)[0] >= -tau
    assert 0.0 <= optimum.optimality_gap_bound <= 1e-5 * optimum.objective


def test_an_early_stopped_eigensolver_cannot_certify_a_non_optimal_point(monkeypatch, problem, optimum):
    # Stop the solver at rank 1 (options) and the eigensolver before it iterates: the point is
    # stationary with a tight primal-dual gap, but not optimal.
    monkeypatch.setattr(spla, "lobpcg", stopped_lobpcg)
    stuck = solve_sdr_lowrank(problem, LowRankOptions(initial_rank=1, max_rank=1))
    assert stuck.objective > (1 + 1e-3) * optimum.objective
    assert abs(stuck.objective - stuck.dual_objective) <= 1e-5 * stuck.objective
    # The stopped eigensolver sees no negative curvature there: on its word alone (the old
    # test) the point would have been certified ...
    tau = LowRankOptions().certificate_tolerance * laplacian_scale(problem)
    slack = dual_slack(problem, stuck.multipliers)
    u = centroid_basis(problem.num_nodes, problem.dim)
    start = lobpcg_start(stuck.factor, u, np.random.default_rng(0), 4)
    assert lobpcg_min_eigen(problem, slack, start, u, 4)[0].min() >= -tau
    # ... but it is not: the factorisation says so, and the solver does not certify it.
    assert dense_slack_spectrum(problem, stuck.multipliers)[0] < -tau
    assert slack_is_psd(problem, stuck.multipliers, tau)[0] is False
    assert stuck.certified is False
    assert stuck.status is not Status.SOLVED
    # Its proven gap bound is honest, that is, no smaller than its true gap.
    assert stuck.optimality_gap_bound >= stuck.objective - optimum.objective


@pytest.mark.parametrize("path", sorted(PATHS))
def test_perturbed_multipliers_are_judged_exactly(problem, optimum, path):
    """Raising one multiplier of a certified dual point takes curvature away from S (on the
    range of T*, where S is ~0); lowering one adds some. The verdict matches a dense eigh."""
    tau = LowRankOptions().certificate_tolerance * laplacian_scale(problem)
    z = optimum.multipliers
    edge = int(np.argmax(z))
    for change in (10.0, 1.0, -0.5 * z[edge]):
        perturbed = z.copy()
        perturbed[edge] += change
        expected = bool(dense_slack_spectrum(problem, perturbed)[0] >= -tau)
        verdict, direction = slack_is_psd(problem, perturbed, tau, dense_max_dim=PATHS[path])
        assert verdict is expected
        if not expected:
            slack = dual_slack(problem, perturbed)
            assert direction @ (slack @ direction) < -0.5 * tau * (direction @ direction)
    assert slack_is_psd(problem, z, tau, dense_max_dim=PATHS[path])[0] is True


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gap_bound_brackets_the_clarabel_optimum(seed):
    rng = np.random.default_rng(seed)
    n = 8
    edges = random_rigid_graph(n, 4.5, 3, rng)
    truth = rng.standard_normal((n, 3))
    problem = LocationProblem(edges=edges, directions=noisy_directions(truth, edges, 0.1, 0.1, rng), num_nodes=n)
    oracle = solve_sdr_clarabel(problem)
    solution = solve_sdr_lowrank(problem)
    assert solution.certified is True
    # p* lies in [objective - bound, objective] up to the feasibility rescaling (1e-7) and
    # Clarabel's own tolerance.
    slack = 1e-6 * oracle.objective
    assert solution.objective - solution.optimality_gap_bound <= oracle.objective + slack
    assert 0.0 <= solution.optimality_gap_bound <= 1e-4 * oracle.objective


def test_inexact_inner_solves_reach_the_same_certified_optimum(problem, optimum):
    """Inner solves stopped in proportion to the outer merit (the default) and run to a
    gradient of 1e-12 every time certify the same optimum."""
    tight = solve_sdr_lowrank(problem, LowRankOptions(inner_tolerance_of_merit=0.0))
    assert tight.certified and optimum.certified
    assert optimum.objective == pytest.approx(tight.objective, rel=1e-5)
    t_tight, t_default = tight.factor @ tight.factor.T, optimum.factor @ optimum.factor.T
    assert np.linalg.norm(t_default - t_tight) <= 1e-3 * np.linalg.norm(t_tight)


@pytest.mark.parametrize("dense_max_dim", [10**6, 0])
def test_inverse_operator_solves_on_both_paths(dense_max_dim, problem):
    from colmap_sdr.core.linalg import inverse_operator

    lap = problem.laplacian()
    matrix = (lap + 1e-3 * sp.identity(lap.shape[0])).tocsr()
    rhs = np.random.default_rng(0).standard_normal((lap.shape[0], 3))
    solution = inverse_operator(matrix, dense_max_dim=dense_max_dim) @ rhs
    np.testing.assert_allclose(matrix @ solution, rhs, atol=1e-8 * np.abs(rhs).max())
