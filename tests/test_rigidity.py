"""Parallel rigidity: the seed's Figure 4, count-based families, and the combinatorial pebble
game cross-checked against the numerical rank of the parallel rigidity matrix (A.2)."""

from itertools import combinations

import numpy as np
import pytest

from colmap_sdr import is_parallel_rigid, maximal_rigid_components
from colmap_sdr.motion import rigidity
from colmap_sdr.motion.rigidity import (
    RIGID_EIGENVALUE_MIN,
    braced_core,
    run_pebble_game,
    rigidity_eigenvalue,
    parallel_rigidity_matrix,
)

# Figure 4 with the seed's nodes 1..5 as 0..4: (a) two triangles sharing node 3; (c) adds (1, 4).
FIG4A = np.array([[0, 1], [0, 2], [1, 2], [2, 3], [2, 4], [3, 4]])
FIG4C = np.vstack([FIG4A, [[0, 3]]])
# (d) four locations rigid in R^3 only: D = 2E is the certificate, so |E| = 4 on 4 nodes and no
# triangle, which leaves the 4-cycle.
FIG4D = np.array([[0, 1], [1, 2], [2, 3], [3, 0]])


def as_sets(components: list[np.ndarray]) -> set[frozenset[int]]:
    return {frozenset(c.tolist()) for c in components}


def numerical_rank(num_nodes: int, edges: np.ndarray, dim: int, rng: np.random.Generator) -> int:
    """Rank of R at a Gaussian point set: the generic rank with probability 1 (Appendix A)."""
    points = rng.standard_normal((num_nodes, dim))
    return int(np.linalg.matrix_rank(parallel_rigidity_matrix(points, edges).toarray()))


def numerically_rigid(nodes, edges: np.ndarray, dim: int, rng: np.random.Generator) -> bool:
    """Whether the subgraph induced on ``nodes`` has rank d|V| - (d+1)."""
    nodes = np.asarray(sorted(nodes))
    relabel = -np.ones(int(edges.max()) + 1, dtype=np.int64)
    relabel[nodes] = np.arange(nodes.size)
    inside = np.all(np.isin(edges, nodes), axis=1)
    if not inside.any():
        return False
    sub = relabel[edges[inside]]
    return numerical_rank(nodes.size, sub, dim, rng) == dim * nodes.size - (dim + 1)


def random_graph(num_nodes: int, num_edges: int, rng: np.random.Generator) -> np.ndarray:
    pairs = np.array(list(combinations(range(num_nodes), 2)))
    return pairs[rng.choice(len(pairs), size=min(num_edges, len(pairs)), replace=False)]


def henneberg_graph(num_nodes: int, rng: np.random.Generator) -> np.ndarray:
    """Each new node joins two random earlier ones: minimally rigid in R^2 (Laman)."""
    edges = [(0, 1)]
    for v in range(2, num_nodes):
        edges += [(int(u), v) for u in rng.choice(v, size=2, replace=False)]
    return np.array(edges)


def check_component_invariants(num_nodes: int, edges: np.ndarray, comps: list[np.ndarray]) -> None:
    """Sorted, largest first, every edge in exactly one component, two share at most one node."""
    sizes = [c.size for c in comps]
    assert sizes == sorted(sizes, reverse=True)
    assert all(np.all(np.diff(c) > 0) and c.size >= 2 for c in comps)
    member = [set(c.tolist()) for c in comps]
    for a, b in edges.tolist():
        assert sum(a in s and b in s for s in member) == 1
    for s, t in combinations(member, 2):
        assert len(s & t) <= 1


@pytest.mark.parametrize("dim", [2, 3])
def test_figure4_a_is_flexible_with_the_components_of_b(dim):
    assert not is_parallel_rigid(5, FIG4A, dim=dim)
    assert as_sets(maximal_rigid_components(5, FIG4A, dim=dim)) == {
        frozenset({0, 1, 2}),
        frozenset({2, 3, 4}),
    }


@pytest.mark.parametrize("dim", [2, 3])
def test_figure4_c_is_rigid_after_adding_edge_1_4(dim):
    assert is_parallel_rigid(5, FIG4C, dim=dim)
    comps = maximal_rigid_components(5, FIG4C, dim=dim)
    assert len(comps) == 1 and comps[0].tolist() == [0, 1, 2, 3, 4]


def test_figure4_d_is_rigid_in_r3_but_not_in_r2():
    assert is_parallel_rigid(4, FIG4D, dim=3)
    assert [c.tolist() for c in maximal_rigid_components(4, FIG4D, dim=3)] == [[0, 1, 2, 3]]
    assert not is_parallel_rigid(4, FIG4D, dim=2)
    # In R^2 no two edges of the square form a rigid triangle: each edge is its own component.
    edges_as_sets = {frozenset(e) for e in FIG4D.tolist()}
    assert as_sets(maximal_rigid_components(4, FIG4D, dim=2)) == edges_as_sets


def test_figure4_a_flex_rescales_one_component(rng):
    """The nontrivial parallel formation of Figure 4(a): scale one triangle about node 3."""
    points = rng.standard_normal((5, 3))
    flexed = points.copy()
    flexed[3:] = points[2] + 2.5 * (points[3:] - points[2])
    r_a = parallel_rigidity_matrix(points, FIG4A)
    r_c = parallel_rigidity_matrix(points, FIG4C)
    assert np.allclose(r_a @ flexed.ravel(), 0)
    # Edge (1, 4) of (c) rules it out.
    assert not np.allclose(r_c @ flexed.ravel(), 0)


@pytest.mark.parametrize("dim", [2, 3, 4])
def test_rigidity_matrix_null_space_holds_the_trivial_motions(dim, rng):
    points = rng.standard_normal((6, dim))
    edges = random_graph(6, 10, rng)
    matrix = parallel_rigidity_matrix(points, edges)
    assert matrix.shape == (10 * dim, 6 * dim)
    motions = [np.tile(np.eye(dim)[a], 6) for a in range(dim)] + [points.ravel()]
    for q in motions:
        assert np.allclose(matrix @ q, 0)


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n", [2, 3, 4, 6, 9])
def test_complete_graphs_are_rigid(dim, n):
    edges = np.array(list(combinations(range(n), 2)))
    assert is_parallel_rigid(n, edges, dim=dim)
    assert [c.tolist() for c in maximal_rigid_components(n, edges, dim=dim)] == [list(range(n))]


@pytest.mark.parametrize("dim", [2, 3])
@pytest.mark.parametrize("n", [3, 5, 12])
def test_trees_are_flexible_with_one_component_per_edge(dim, n, rng):
    # (d-1)(n-1) copies fall short of dn - (d+1) once n >= 3, and no subtree is tight.
    parents = [int(rng.integers(0, v)) for v in range(1, n)]
    edges = np.array([[p, v] for v, p in zip(range(1, n), parents)])
    assert not is_parallel_rigid(n, edges, dim=dim)
    edges_as_sets = {frozenset(e) for e in edges.tolist()}
    assert as_sets(maximal_rigid_components(n, edges, dim=dim)) == edges_as_sets


@pytest.mark.parametrize("n", [3, 4, 5, 8, 40])
@pytest.mark.parametrize("dim", [2, 3])
def test_cycles_follow_the_counts(dim, n):
    # n (d-1) copies against dn - (d+1) in (2.1): rigid iff n <= d + 1.
    edges = np.array([[i, (i + 1) % n] for i in range(n)])
    rigid = (dim - 1) * n >= dim * n - (dim + 1)
    assert rigid == (n <= dim + 1)
    assert is_parallel_rigid(n, edges, dim=dim) == rigid
    comps = maximal_rigid_components(n, edges, dim=dim)
    if rigid:
        assert [c.tolist() for c in comps] == [list(range(n))]
    else:
        assert as_sets(comps) == {frozenset(e) for e in edges.tolist()}


@pytest.mark.parametrize("dim", [2, 3])
def test_two_rigid_blocks_sharing_one_node(dim, rng):
    block = np.array(list(combinations(range(6), 2)))
    # Second block: a denser random graph on nodes 5..24, rigid on its own.
    second = random_graph(20, 120, rng) + 5
    edges = np.vstack([block, second])
    assert is_parallel_rigid(20, second - 5, dim=dim)
    assert not is_parallel_rigid(25, edges, dim=dim)
    comps = maximal_rigid_components(25, edges, dim=dim)
    assert [c.tolist() for c in comps] == [list(range(5, 25)), list(range(6))]
    # One more edge across the shared node locks the two relative scales (cf. Figure 4c).
    assert is_parallel_rigid(25, np.vstack([edges, [[0, 24]]]), dim=dim)


def test_isolated_node_is_not_rigid_and_in_no_component():
    edges = np.array(list(combinations(range(4), 2)))
    assert not is_parallel_rigid(5, edges, dim=3)
    assert [c.tolist() for c in maximal_rigid_components(5, edges, dim=3)] == [[0, 1, 2, 3]]


@pytest.mark.parametrize("dim", [2, 3, 4])
def test_pebble_game_rank_equals_numerical_rank(dim, rng):
    """The count matroid of Theorem 2.1 has the generic rank of R (Appendix A)."""
    for trial in range(40):
        n = int(rng.integers(4, 16))
        m = int(rng.integers(n - 1, min(3 * n, n * (n - 1) // 2) + 1))
        edges = random_graph(n, m, rng)
        game = run_pebble_game(n, edges, dim)
        assert game.independent == numerical_rank(n, edges, dim, rng), (trial, edges.tolist())


@pytest.mark.parametrize("dim", [2, 3])
def test_components_match_brute_force_over_all_node_subsets(dim, rng):
    """Maximal node sets whose induced subgraph has full numerical rank, enumerated."""
    for trial in range(12):
        n = int(rng.integers(5, 9))
        edges = random_graph(n, int(rng.integers(n, 2 * n + 1)), rng)
        rigid_sets = [
            frozenset(s)
            for size in range(2, n + 1)
            for s in combinations(range(n), size)
            if numerically_rigid(s, edges, dim, rng)
        ]
        maximal = {s for s in rigid_sets if not any(s < t for t in rigid_sets)}
        comps = maximal_rigid_components(n, edges, dim=dim)
        assert as_sets(comps) == maximal, (trial, edges.tolist())
        check_component_invariants(n, edges, comps)


@pytest.mark.parametrize("dim", [2, 3])
def test_components_are_rigid_and_closed_on_random_graphs(dim, rng):
    """Each component has full numerical rank; a new edge (a, b) adds no rank exactly when
    a and b already share a component (the closure of the rigidity matroid)."""
    for _ in range(3):
        n = 30
        edges = random_graph(n, int(rng.integers(int(1.1 * n), 2 * n)), rng)
        comps = maximal_rigid_components(n, edges, dim=dim)
        check_component_invariants(n, edges, comps)
        for c in comps:
            assert numerically_rigid(c, edges, dim, rng)
        base = numerical_rank(n, edges, dim, rng)
        present = {tuple(sorted(e)) for e in edges.tolist()}
        absent = [p for p in combinations(range(n), 2) if p not in present]
        for k in rng.choice(len(absent), size=25, replace=False):
            a, b = absent[k]
            grown = numerical_rank(n, np.vstack([edges, [[a, b]]]), dim, rng)
            shared = any(a in s and b in s for s in as_sets(comps))
            assert (grown == base) == shared


def threshold_cases(dim: int, rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    """Random graphs with 0.9 to 2.5 times the edges of a minimally rigid one, small enough
    for the dense eigensolver and large enough for Lanczos."""
    cases = []
    for n in (12, 40, 250):
        for factor in (0.9, 1.0, 1.2, 1.6, 2.5):
            m = int(factor * (dim * n - (dim + 1)) / (dim - 1))
            cases.append((n, random_graph(n, m, rng)))
    return cases


@pytest.mark.parametrize("dim", [2, 3])
def test_eigenvalue_is_zero_exactly_on_flexible_graphs(dim, rng):
    """Numerical (Appendix A) against combinatorial (Theorem 2.1): the smallest eigenvalue of
    W vanishes to round-off on every graph the pebble game finds flexible, and proves
    rigidity on the well-braced rigid ones."""
    verdicts = set()
    for n, edges in threshold_cases(dim, rng):
        if np.any(np.bincount(edges.ravel(), minlength=n) == 0):
            continue
        comps = maximal_rigid_components(n, edges, dim=dim)
        rigid = len(comps) == 1 and comps[0].size == n
        value = rigidity_eigenvalue(n, edges, dim, 5)
        assert value is not None
        if not rigid:
            assert value < 1e-12
        elif (dim - 1) * len(edges) >= 2 * (dim * n - dim - 1):
            assert value > 1e-7
        verdicts.add(rigid)
    assert verdicts == {True, False}


@pytest.mark.parametrize("dim", [2, 3])
def test_randomized_test_agrees_with_the_pebble_game(dim, rng):
    for n, edges in threshold_cases(dim, rng):
        comps = maximal_rigid_components(n, edges, dim=dim)
        combinatorial = len(comps) == 1 and comps[0].size == n
        assert is_parallel_rigid(n, edges, dim=dim, random_seed=3) == combinatorial


def test_well_braced_graph_is_decided_by_the_eigenvalue_alone(rng, monkeypatch):
    edges = random_graph(400, 4000, rng)
    assert rigidity_eigenvalue(400, edges, 3, 0) > RIGID_EIGENVALUE_MIN

    def no_pebble_game(*args, **kwargs):
        raise AssertionError("the pebble game ran")

    monkeypatch.setattr(rigidity, "maximal_rigid_components", no_pebble_game)
    assert is_parallel_rigid(400, edges, dim=3)


@pytest.mark.parametrize("dim", [2, 3])
def test_bodies_hinged_at_one_node_are_flexible(dim, rng):
    """Two dense bodies sharing one node: a zero of W below d tiny eigenvalues (the nearly
    free relative translations), the cluster in which Lanczos can miss the zero."""
    first = random_graph(120, 1200, rng)
    second = random_graph(120, 1200, rng) + 119
    edges = np.vstack([first, second])
    assert not is_parallel_rigid(239, edges, dim=dim)
    assert [c.size for c in maximal_rigid_components(239, edges, dim=dim)] == [120, 120]


def test_nearly_flexible_minimally_rigid_chain_is_decided_exactly(rng):
    # Laman graphs grown by 2-valent nodes at random points are badly conditioned: the
    # eigenvalue falls to 1e-13 and below, so only the exact pebble game can tell.
    edges = henneberg_graph(300, rng)
    assert is_parallel_rigid(300, edges, dim=2)
    assert not is_parallel_rigid(300, np.delete(edges, 150, axis=0), dim=2)


def test_components_do_not_depend_on_labels_or_edge_order(rng):
    edges = random_graph(40, 75, rng)
    comps = as_sets(maximal_rigid_components(40, edges, dim=3))
    perm = rng.permutation(40)
    shuffled = perm[edges[rng.permutation(len(edges))]][:, ::-1]
    relabelled = {frozenset(int(perm[i]) for i in c) for c in comps}
    assert as_sets(maximal_rigid_components(40, shuffled, dim=3)) == relabelled


@pytest.mark.parametrize(
    "num_nodes, edges, dim, message",
    [
        (4, [[0, 1], [1, 2]], 1, "dim"),
        (4, [[0, 1], [1, 2]], 2.5, "dim"),
        (4, [[0, 1], [1, 2]], True, "dim"),
        (4, [0, 1, 2], 3, "shape"),
        (4, np.zeros((0, 2), dtype=int), 3, "empty"),
        (4, [[0, -1]], 3, "negative"),
        (4, [[0, 0]], 3, "self-loop"),
        (4, [[0, 1], [1, 0]], 3, "more than once"),
        (2, [[0, 1], [1, 2]], 3, "num_nodes"),
        (0, [[0, 1]], 3, "num_nodes"),
        (None, [[0, 1]], 3, "num_nodes"),
        (4, [[0.5, 1]], 3, "integer"),
    ],
)
def test_bad_input_raises_value_error(num_nodes, edges, dim, message):
    with pytest.raises(ValueError, match=message):
        is_parallel_rigid(num_nodes, edges, dim=dim)
    with pytest.raises(ValueError, match=message):
        maximal_rigid_components(num_nodes, edges, dim=dim)


def test_rigidity_matrix_rejects_coincident_points():
    with pytest.raises(ValueError, match="coincident"):
        parallel_rigidity_matrix(np.zeros((3, 2)), [[0, 1], [1, 2]])
    with pytest.raises(ValueError, match="shape"):
        parallel_rigidity_matrix(np.zeros(3), [[0, 1]])


@pytest.mark.parametrize("dim", [2, 3])
def test_two_valent_nodes_on_a_rigid_block_are_peeled(dim, rng, monkeypatch):
    """Nodes hanging on two block nodes each are peeled; the block alone is tested."""
    block = np.array(list(combinations(range(10), 2)))
    hangers = [[int(a), 10 + i] for i in range(30) for a in rng.choice(10, size=2, replace=False)]
    edges = np.vstack([block, hangers])
    core_nodes, core_edges = braced_core(40, edges, peel_below=3 * dim)
    assert core_nodes == 10 and len(core_edges) == len(block)

    def no_pebble_game(*args, **kwargs):
        raise AssertionError("the pebble game ran")

    monkeypatch.setattr(rigidity, "maximal_rigid_components", no_pebble_game)
    assert is_parallel_rigid(40, edges, dim=dim)


@pytest.mark.parametrize("dim", [2, 3])
def test_rigid_core_implies_rigid_graph(dim, rng):
    """The Henneberg argument behind the peeling, checked by the pebble game."""
    seen_rigid_core = False
    for _ in range(30):
        n = int(rng.integers(8, 30))
        edges = random_graph(n, int(rng.integers(n, 5 * n)), rng)
        core_nodes, core_edges = braced_core(n, edges, peel_below=3 * dim)
        if core_nodes < 2 or len(core_edges) == 0:
            continue
        core = maximal_rigid_components(core_nodes, core_edges, dim=dim)
        if len(core) == 1 and core[0].size == core_nodes:
            seen_rigid_core = True
            whole = maximal_rigid_components(n, edges, dim=dim)
            assert len(whole) == 1 and whole[0].size == n
    assert seen_rigid_core
