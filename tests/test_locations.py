"""Camera locations from lines: the SDR (2.6) by every solver, the LS baseline (2.2), input checks.

Truth comes from three places: synthetic locations (Proposition 2.2: noiseless lines on a parallel
rigid graph are recovered exactly), Clarabel's interior point as the oracle of the SDR optimum on
small instances, and an independent dense eigendecomposition for the LS eigenvector method.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from colmap_sdr import AdmmOptions, LocationOptions, LowRankOptions, estimate_locations, nrmse
from colmap_sdr.locations.ls import centroid_basis
from colmap_sdr.locations import LocationProblem, SdrSolution, Status
from colmap_sdr.locations.admm import solve_sdr_admm
from colmap_sdr.locations.clarabel import solve_sdr_clarabel
from colmap_sdr.locations.estimate import round_solution, spectral_gap
from colmap_sdr.locations.lowrank import solve_sdr_lowrank
from colmap_sdr.locations.synthetic import erdos_renyi_edges, noisy_directions, random_rigid_graph

# ADM on noiseless lines: the default penalty scale (10) stalls, since every multiplier of
# (2.6b) is zero at the optimum while the shortest edge's constraint is active (no strict
# complementarity), and the iterates creep sublinearly (measured: objective 0.31 instead of 0 after
# 50,000 iterations on K_8). A 100x larger initial penalty weighs dual feasibility enough; with
# the adaptive penalty and step 1.6 these instances take 1,523 (planar) and 2,116 (3D) iterations
# (measured; the default initial penalty still hits 4,000 on the 3D one).
NOISELESS_ADMM = AdmmOptions(max_iterations=3000, tolerance=1e-6, initial_penalty_scale=1000.0)
# On the noisy instances below the defaults converge in 323-660 iterations (measured; 2,300-2,500
# before the adaptive penalty and step 1.6).
NOISY_ADMM = AdmmOptions(max_iterations=1500, tolerance=1e-5)


def rigid_instance(
    rng: np.random.Generator, n: int, average_degree: float, dim: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian locations on a random parallel rigid graph (minimum degree 3 in R^3, 2 in R^2)."""
    locations = rng.standard_normal((n, dim))
    edges = random_rigid_graph(n, average_degree, dim, rng, dim=dim)
    return locations, edges


def exact_directions(locations: np.ndarray, edges: np.ndarray) -> np.ndarray:
    diff = locations[edges[:, 0]] - locations[edges[:, 1]]
    return diff / np.linalg.norm(diff, axis=1, keepdims=True)


def sdr_options(solver: str) -> LocationOptions:
    admm = NOISELESS_ADMM if solver == "admm" else AdmmOptions()
    return LocationOptions(solver=solver, admm=admm)


# --------------------------------------------------------------------------------------------
# Proposition 2.2: exact recovery from noiseless lines on a parallel rigid graph


# NRMSE bounds at each solver's tolerance. Clarabel stops at a duality gap of 1e-8, where the
# interior point's T* still carries weight of order sqrt(gap) on the other eigenvectors (NRMSE
# measured 1e-7 to 1.2e-5 on such instances); the ADM stops on relative residuals of 1e-6
# (NRMSE measured 5e-9 to 9e-5).
@pytest.mark.parametrize(
    ("solver", "n", "dim", "max_nrmse"),
    [
        ("lowrank", 30, 3, 1e-6),
        ("lowrank", 30, 2, 1e-6),
        ("clarabel", 8, 3, 1e-4),
        ("clarabel", 8, 2, 1e-4),
        ("admm", 8, 3, 1e-3),
        ("admm", 8, 2, 1e-3),
    ],
)
def test_noiseless_lines_are_recovered_exactly(solver, n, dim, max_nrmse, rng):
    truth, edges = rigid_instance(rng, n, average_degree=n / 3, dim=dim)
    result = estimate_locations(edges, exact_directions(truth, edges), n, sdr_options(solver))
    assert result.status is Status.SOLVED
    # T* = alpha T0 is rank 1 (the proof of Proposition 2.2) ...
    assert result.spectral_gap > 0.999
    # ... and its rounding is congruent to the truth.
    assert nrmse(result.locations, truth) < max_nrmse
    assert result.locations.shape == (n, dim)
    np.testing.assert_allclose(result.locations.mean(axis=0), 0.0, atol=1e-12)
    if solver == "lowrank":
        assert result.certified is True


def test_ls_recovers_noiseless_lines_too(rng):
    """(2.2) is exact without noise as well: t0 spans the null space of L0 off the translations."""
    truth, edges = rigid_instance(rng, 40, average_degree=10)
    result = estimate_locations(edges, exact_directions(truth, edges), 40, LocationOptions(method="ls"))
    assert nrmse(result.locations, truth) < 1e-8
    assert result.objective < 1e-12


# --------------------------------------------------------------------------------------------
# The three SDR solvers reach the same optimum of (2.6) and satisfy its constraints


def edge_constraint_values(solution: SdrSolution, problem: LocationProblem) -> np.ndarray:
    """Tr(C^ij T) = ||W_i - W_j||_F^2 for T = W W^T (2.5)."""
    w = solution.factor.reshape(problem.num_nodes, problem.dim, -1)
    diff = w[problem.edges[:, 0]] - w[problem.edges[:, 1]]
    return np.einsum("mdr,mdr->m", diff, diff)


NOISY_CASES = {
    "gaussian": dict(sigma=0.1, p=0.0, dim=3),
    "outliers": dict(sigma=0.02, p=0.2, dim=3),
    "planar": dict(sigma=0.1, p=0.1, dim=2),
}


@pytest.fixture(params=sorted(NOISY_CASES), scope="module")
def noisy_problem(request) -> tuple[LocationProblem, SdrSolution]:
    """A small noisy instance with its Clarabel optimum (the oracle)."""
    case = NOISY_CASES[request.param]
    rng = np.random.default_rng(sorted(NOISY_CASES).index(request.param) + 101)
    truth, edges = rigid_instance(rng, 8, average_degree=4.5, dim=case["dim"])
    directions = noisy_directions(truth, edges, case["sigma"], case["p"], rng)
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=8)
    oracle = solve_sdr_clarabel(problem)
    assert oracle.status is Status.SOLVED
    return problem, oracle


SOLVERS = {
    "lowrank": (lambda problem: solve_sdr_lowrank(problem, LowRankOptions()), 1e-6),
    "admm": (lambda problem: solve_sdr_admm(problem, NOISY_ADMM), 1e-4),
    "clarabel": (lambda problem: solve_sdr_clarabel(problem), 1e-6),
}


@pytest.mark.parametrize("solver", sorted(SOLVERS))
def test_solvers_reach_the_clarabel_optimum(noisy_problem, solver):
    problem, oracle = noisy_problem
    solve, feasibility_tol = SOLVERS[solver]
    solution = solve(problem)
    assert solution.status is Status.SOLVED
    # Same optimum of (2.6a): relative difference below 1e-4 (ADM measured at about 2e-5).
    assert abs(solution.objective - oracle.objective) <= 1e-4 * oracle.objective
    # The reported objective is Tr(L T) of the returned T.
    t = solution.factor @ solution.factor.T
    trace_lt = float(np.sum(problem.laplacian().toarray() * t))
    assert trace_lt == pytest.approx(solution.objective, rel=1e-6, abs=1e-10)
    # (2.6b) repulsion constraints, up to the solver's tolerance.
    assert edge_constraint_values(solution, problem).min() >= 1.0 - feasibility_tol
    # (2.6c) Tr(HT) = ||sum_i W_i||_F^2 = 0: the factor is centred.
    block_sums = solution.factor.reshape(problem.num_nodes, problem.dim, -1).sum(axis=0)
    assert np.sum(block_sums**2) <= 1e-10 * np.trace(t)
    # (2.6d) T is PSD (it is returned as a factor; check the product does not lose that).
    assert np.linalg.eigvalsh(t).min() >= -1e-9 * np.trace(t)
    if solver == "lowrank":
        assert solution.certified is True
        # The certificate's dual bound sum(z) meets the primal cost (zero gap).
        assert solution.dual_objective == pytest.approx(solution.objective, rel=1e-4)


def test_estimate_locations_reports_the_solution(noisy_problem):
    """The public result carries T*'s spectrum and the rounding of its leading eigenvector."""
    problem, oracle = noisy_problem
    result = estimate_locations(problem.edges, problem.directions, problem.num_nodes,
                                LocationOptions(solver="clarabel"))
    t = oracle.factor @ oracle.factor.T
    eigenvalues = np.linalg.eigvalsh(t)[::-1]
    np.testing.assert_allclose(result.eigenvalues, eigenvalues[:5], rtol=1e-6, atol=1e-9)
    assert result.spectral_gap == pytest.approx((eigenvalues[0] - eigenvalues[1]) / eigenvalues[0])
    assert result.objective == pytest.approx(oracle.objective)
    # Rounding: the leading eigenvector times sqrt(lambda_1), centred.
    _, vecs = np.linalg.eigh(t)
    lead = vecs[:, -1].reshape(problem.num_nodes, problem.dim) * np.sqrt(eigenvalues[0])
    assert min(np.abs(result.locations - lead).max(), np.abs(result.locations + lead).max()) < 1e-6


# --------------------------------------------------------------------------------------------
# The LS method (2.2) exactly as the seed defines it


@pytest.mark.parametrize("n", [20, 210])  # dn = 60: dense eigh; dn = 630: shift-invert Lanczos
def test_ls_minimises_2_2_over_centred_unit_vectors(n, rng):
    truth = rng.standard_normal((n, 3))
    edges = random_rigid_graph(n, 8, 3, rng)
    directions = noisy_directions(truth, edges, 0.05, 0.0, rng)
    result = estimate_locations(edges, directions, n, LocationOptions(method="ls"))
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=n)
    # Independent minimiser: an orthonormal basis of the centred subspace (2.2b) and the bottom
    # eigenpair of L restricted to it.
    basis = sla.null_space(centroid_basis(n, 3).T)
    restricted = basis.T @ (problem.laplacian().toarray() @ basis)
    values, vectors = np.linalg.eigh(restricted)
    expected = (basis @ vectors[:, 0]).reshape(n, 3)
    t = result.locations
    assert np.sum(t * t) == pytest.approx(1.0)
    np.testing.assert_allclose(t.sum(axis=0), 0.0, atol=1e-10)
    assert result.objective == pytest.approx(values[0], rel=1e-6)
    assert problem.cost(t) == pytest.approx(values[0], rel=1e-6)
    assert abs(float(np.sum(t * expected))) == pytest.approx(1.0, abs=1e-6)


def test_ls_and_zero_solutions_report_no_spectral_gap(rng):
    """LS has no T* and T* = 0 has no leading eigenvalue: the gap is NaN, not 1 (tight)."""
    truth, edges = rigid_instance(rng, 12, average_degree=5)
    result = estimate_locations(edges, exact_directions(truth, edges), 12, LocationOptions(method="ls"))
    assert np.isnan(result.spectral_gap)
    assert np.isnan(spectral_gap(round_solution(np.zeros((36, 2)), 12, 3)[1]))
    assert np.isnan(spectral_gap(round_solution(np.zeros((36, 0)), 12, 3)[1]))
    assert spectral_gap(np.array([2.0])) == 1.0  # a rank-1 factor is tight
    assert spectral_gap(np.array([2.0, 0.5, 0.0])) == pytest.approx(0.75)


def collapse_instance(
    rng: np.random.Generator, n: int, average_degree: float, angle_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian locations whose last node has degree 2, its two lines meeting at ``angle_deg``.

    Nodes 0..n-2 form an Erdos-Renyi graph. The last node sits next to the midpoint of two of
    them, offset perpendicularly so that its lines to them meet at the given angle. This is the
    structure behind the seed's collapse (section 2.2): putting nearly all the unit norm of (2.2)
    on that node, along its two nearly parallel lines, costs about 1 - cos(angle) (0.06 at 20
    degrees), while the true configuration pays the noise on every edge (about the average
    degree times sigma^2, 0.12 at degree 12 and sigma 0.1). The SDR's repulsion constraints
    (2.6b) rule the collapsed cluster out.
    """
    truth = rng.standard_normal((n, 3))
    edges = erdos_renyi_edges(n - 1, average_degree, rng)
    j1, j2 = rng.choice(n - 1, size=2, replace=False)
    half = 0.5 * np.linalg.norm(truth[j1] - truth[j2])
    axis = (truth[j1] - truth[j2]) / (2.0 * half)
    perp = rng.standard_normal(3)
    perp -= (perp @ axis) * axis
    perp /= np.linalg.norm(perp)
    truth[n - 1] = 0.5 * (truth[j1] + truth[j2]) + half * np.tan(np.radians(angle_deg) / 2) * perp
    edges = np.concatenate([edges, [[n - 1, j1], [n - 1, j2]]])
    return truth, edges


def test_ls_collapses_on_a_low_degree_node_where_the_sdr_does_not():
    # With this construction LS collapsed on every one of seeds 0-5 (NRMSE 0.98-1.0, 93-97 % of
    # the norm on the degree-2 node), so the fixed seed is not a lucky draw.
    rng = np.random.default_rng(2015)
    n = 40
    truth, edges = collapse_instance(rng, n, average_degree=12, angle_deg=20)
    directions = noisy_directions(truth, edges, 0.1, 0.0, rng)
    ls = estimate_locations(edges, directions, n, LocationOptions(method="ls"))
    share_on_low_node = np.sum(ls.locations[-1] ** 2) / np.sum(ls.locations**2)
    assert nrmse(ls.locations, truth) > 0.9
    assert share_on_low_node > 0.9
    # Certified, so this is the SDR optimum, not a stall of the solver.
    sdr = estimate_locations(edges, directions, n)
    assert sdr.certified is True
    assert nrmse(sdr.locations, truth) < 0.3
    assert np.sum(sdr.locations[-1] ** 2) / np.sum(sdr.locations**2) < 0.1


def test_lowrank_default_options_from_a_collapsed_ls_start():
    # Regression: the warm start used to be scaled by the shortest LS edge, which a collapsed LS
    # solution makes ~0, so the start blew up and the augmented Lagrangian stalled.
    rng = np.random.default_rng(6)
    n = 12
    truth, edges = collapse_instance(rng, n, average_degree=5, angle_deg=15)
    directions = noisy_directions(truth, edges, 0.1, 0.0, rng)
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=n)
    oracle = solve_sdr_clarabel(problem)
    solution = solve_sdr_lowrank(problem)
    assert solution.status is Status.SOLVED
    assert abs(solution.objective - oracle.objective) <= 1e-4 * oracle.objective


def street_instance(n: int = 100, neighbours: int = 8, sigma: float = 0.001):
    """Cameras along a gently curving street, each seeing its next ``neighbours``: the lines
    are nearly parallel, so L is near-singular off the translations, as on the patches of a
    driving collection (the 500-frame synthetic street of bench_mapper_scale)."""
    rng = np.random.default_rng(0)
    s = np.arange(n, dtype=float)
    truth = np.stack([s, 3.0 * np.sin(s / n * np.pi), 0.3 * rng.standard_normal(n)], axis=1)
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, min(i + neighbours + 1, n))])
    directions = noisy_directions(truth, edges, sigma, 0.0, rng)
    return LocationProblem(edges=edges, directions=directions, num_nodes=n)


def test_the_preconditioner_certifies_a_barely_rigid_street():
    problem = street_instance()
    preconditioned = solve_sdr_lowrank(problem)
    plain = solve_sdr_lowrank(problem, LowRankOptions(precondition=False))
    assert preconditioned.status is Status.SOLVED and preconditioned.certified is True
    # Without it L-BFGS creeps: measured 32 updates and no certificate with one scipy, 15 and a
    # certificate with scipy 1.17. Either way it stops well before the 100-update cap, and what
    # it reports is honest: certified at the same optimum, or a gap bound that covers its
    # distance to the certified one.
    assert plain.iterations < LowRankOptions().max_outer_iterations
    assert plain.objective >= preconditioned.objective - 1e-5 * preconditioned.objective
    if plain.certified:
        assert plain.status is Status.SOLVED
        assert abs(plain.objective - preconditioned.objective) <= 1e-5 * preconditioned.objective
    else:
        assert plain.status is Status.MAX_ITERATIONS
        assert (plain.optimality_gap_bound
                >= plain.objective - preconditioned.objective - 1e-5 * preconditioned.objective)


@pytest.mark.parametrize("precondition", [True, False])
def test_preconditioned_and_plain_solves_reach_the_clarabel_optimum(noisy_problem, precondition):
    problem, oracle = noisy_problem
    solution = solve_sdr_lowrank(problem, LowRankOptions(precondition=precondition))
    assert solution.status is Status.SOLVED and solution.certified is True
    assert abs(solution.objective - oracle.objective) <= 1e-4 * oracle.objective


# --------------------------------------------------------------------------------------------
# Invariances: edge orientation, direction signs, node labels


@pytest.mark.parametrize("method", ["sdr", "ls"])
def test_orientation_and_signs_do_not_change_the_result(method, rng):
    n = 15
    truth, edges = rigid_instance(rng, n, average_degree=6)
    directions = noisy_directions(truth, edges, 0.05, 0.0, rng)
    options = LocationOptions(method=method)
    reference = estimate_locations(edges, directions, n, options)
    flip = rng.random(edges.shape[0]) < 0.5
    swapped = np.where(flip[:, None], edges[:, ::-1], edges)
    negate = np.where(rng.random(edges.shape[0]) < 0.5, -1.0, 1.0)[:, None]
    for e, g in ((swapped, directions), (edges, negate * directions)):
        result = estimate_locations(e, g, n, options)
        assert result.objective == pytest.approx(reference.objective, rel=1e-7)
        assert nrmse(result.locations, reference.locations) < 1e-5


def test_relabelling_nodes_permutes_the_locations(rng):
    n = 15
    truth, edges = rigid_instance(rng, n, average_degree=6)
    directions = noisy_directions(truth, edges, 0.05, 0.0, rng)
    reference = estimate_locations(edges, directions, n)
    perm = rng.permutation(n)  # old node k becomes node perm[k]
    order = rng.permutation(edges.shape[0])
    result = estimate_locations(perm[edges][order], directions[order], n)
    assert result.objective == pytest.approx(reference.objective, rel=1e-6)
    assert nrmse(result.locations[perm], reference.locations) < 1e-4


def test_scaled_directions_are_normalised(rng):
    n = 10
    truth, edges = rigid_instance(rng, n, average_degree=5)
    directions = noisy_directions(truth, edges, 0.05, 0.0, rng)
    scales = rng.uniform(0.1, 10.0, size=(edges.shape[0], 1))
    a = estimate_locations(edges, directions, n, LocationOptions(method="ls"))
    b = estimate_locations(edges, scales * directions, n, LocationOptions(method="ls"))
    np.testing.assert_allclose(a.locations, b.locations, atol=1e-9)


def test_planar_noisy_lines(rng):
    """d = 2 on a larger noisy instance: certified, near the truth, and better than LS here."""
    n = 30
    truth, edges = rigid_instance(rng, n, average_degree=8, dim=2)
    directions = noisy_directions(truth, edges, 0.05, 0.0, rng)
    result = estimate_locations(edges, directions, n)
    assert result.locations.shape == (n, 2)
    assert result.certified is True
    assert result.spectral_gap > 0.9
    assert nrmse(result.locations, truth) < 0.2


# --------------------------------------------------------------------------------------------
# Input checks


def square() -> tuple[np.ndarray, np.ndarray]:
    """K_4 with valid directions, the base that each bad input below breaks in one way."""
    t = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    edges = np.array([(i, j) for i in range(4) for j in range(i + 1, 4)])
    return edges, exact_directions(t, edges)


def _with(array: np.ndarray, index, value) -> np.ndarray:
    out = np.array(array, dtype=float if array.dtype.kind == "f" else array.dtype)
    out[index] = value
    return out


EDGES, DIRECTIONS = square()
BAD_INPUTS = {
    "edges_shape": (EDGES[:, :1], DIRECTIONS, None, r"edges\.shape"),
    "edges_3_columns": (np.hstack([EDGES, EDGES[:, :1]]), DIRECTIONS, None, r"edges\.shape"),
    "edges_empty": (np.zeros((0, 2), dtype=int), np.zeros((0, 3)), None, "empty"),
    "edges_float": (EDGES + 0.5, DIRECTIONS, None, "integer"),
    "edges_negative": (_with(EDGES, (0, 0), -1), DIRECTIONS, None, "negative"),
    "edges_beyond_num_nodes": (EDGES, DIRECTIONS, 3, "num_nodes"),
    "num_nodes_zero": (EDGES, DIRECTIONS, 0, "num_nodes"),
    "directions_rows": (EDGES, DIRECTIONS[:-1], None, r"directions\.shape"),
    "directions_1d": (EDGES, DIRECTIONS[:, :1], None, r"directions\.shape"),
    "directions_flat": (EDGES, DIRECTIONS.ravel(), None, r"directions\.shape"),
    "nan": (EDGES, _with(DIRECTIONS, (2, 1), np.nan), None, r"directions\[2\] is not finite"),
    "inf": (EDGES, _with(DIRECTIONS, (4, 0), np.inf), None, r"directions\[4\] is not finite"),
    "zero_length": (EDGES, _with(DIRECTIONS, 3, 0.0), None, r"directions\[3\] has zero length"),
    "self_loop": (_with(EDGES, (1, 1), 0), DIRECTIONS, None, "self-loop"),
    "duplicate": (np.vstack([EDGES, EDGES[2, ::-1]]), np.vstack([DIRECTIONS, DIRECTIONS[2]]),
                  None, r"edge \(0, 3\) is listed more than once"),
    "isolated_node": (EDGES, DIRECTIONS, 5, r"node 4 has no edge"),
    "disconnected": (np.vstack([EDGES, [[4, 5]]]), np.vstack([DIRECTIONS, [[1.0, 0, 0]]]), None,
                     "disconnected"),
}


@pytest.mark.parametrize("method", ["sdr", "ls"])
@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_raises_a_named_value_error(case, method):
    edges, directions, num_nodes, match = BAD_INPUTS[case]
    with pytest.raises(ValueError, match=match):
        estimate_locations(edges, directions, num_nodes, LocationOptions(method=method))


def test_valid_base_of_the_bad_inputs_solves():
    """The base instance is fine, so each failure above is the one defect it introduces."""
    result = estimate_locations(EDGES, DIRECTIONS)
    assert result.status is Status.SOLVED


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [(dict(method="sdp"), "method='sdp'"), (dict(solver="scs"), "solver='scs'")],
)
def test_bad_options_raise(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LocationOptions(**kwargs)


@pytest.mark.parametrize(
    "options",
    [
        lambda: AdmmOptions(max_iterations=0),
        lambda: AdmmOptions(tolerance=-1.0),
        lambda: LowRankOptions(max_outer_iterations=0),
        lambda: LowRankOptions(initial_rank=0),
    ],
    ids=["admm_iterations", "admm_tolerance", "lowrank_iterations", "lowrank_rank"],
)
def test_bad_solver_options_raise(options):
    with pytest.raises(ValueError, match="expected a positive number"):
        options()
