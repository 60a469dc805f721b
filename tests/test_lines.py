"""Pairwise lines by S-REAPER (seed section 4.2): synthetic scenes with known camera centres."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from colmap_sdr.motion.lines import (
    LineOptions,
    estimate_lines,
    pca_planes,
    s_reaper_clarabel,
    s_reaper_irls,
    subspace_samples,
)
from colmap_sdr.core.status import Status
from colmap_sdr.core.view_graph import ViewGraph


def _look_at(centre: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """cam_from_world rotation of a camera at ``centre`` whose optical axis points at ``target``."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def _scene(
    rng: np.random.Generator, num_cameras: int = 8, num_points: int = 60, radius: float = 4.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras on a noisy ring looking at a unit cloud: rotations, centres, points."""
    angles = np.linspace(0, 2 * np.pi, num_cameras, endpoint=False)
    centres = np.c_[radius * np.cos(angles), radius * np.sin(angles), rng.normal(0, 0.5, num_cameras)]
    rotations = np.stack([_look_at(c, rng.normal(0, 0.1, 3), rng) for c in centres])
    points = rng.uniform(-1, 1, size=(num_points, 3))
    return rotations, centres, points


def _project(rotation: np.ndarray, centre: np.ndarray, points: np.ndarray) -> np.ndarray:
    camera = (points - centre) @ rotation.T
    return camera[:, :2] / camera[:, 2:]


def _view_graph(
    rotations: np.ndarray,
    centres: np.ndarray,
    points: np.ndarray,
    rng: np.random.Generator,
    *,
    noise: float = 0.0,
    outlier_fraction: float = 0.0,
    edges: np.ndarray | None = None,
    num_points_per_edge: np.ndarray | None = None,
) -> ViewGraph:
    """A ViewGraph of exact (or noisy, or partly mismatched) normalised correspondences."""
    n = rotations.shape[0]
    if edges is None:
        edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.int64)
    p1, p2, counts, rel_r, rel_t = [], [], [], [], []
    for e, (i, j) in enumerate(edges):
        count = points.shape[0] if num_points_per_edge is None else int(num_points_per_edge[e])
        chosen = points[rng.permutation(points.shape[0])[:count]]
        q1 = _project(rotations[i], centres[i], chosen) + rng.normal(0, noise, (count, 2))
        q2 = _project(rotations[j], centres[j], chosen) + rng.normal(0, noise, (count, 2))
        bad = rng.random(count) < outlier_fraction
        q2[bad] = rng.uniform(-0.4, 0.4, size=(int(bad.sum()), 2))  # mismatched features
        p1.append(q1)
        p2.append(q2)
        counts.append(count)
        r = rotations[j] @ rotations[i].T
        t = -rotations[j] @ centres[j] - r @ (-rotations[i] @ centres[i])
        rel_r.append(r)
        rel_t.append(t / max(np.linalg.norm(t), 1e-300))
    return ViewGraph(
        image_ids=np.arange(1, n + 1, dtype=np.int64),
        image_names=tuple(f"{k:04d}.png" for k in range(n)),
        camera_ids=np.ones(n, dtype=np.int64),
        calibrations=np.repeat(np.eye(3)[None], n, axis=0),
        edges=np.asarray(edges, dtype=np.int64),
        relative_rotations=np.stack(rel_r),
        relative_translations=np.stack(rel_t),
        num_inliers=np.array(counts, dtype=np.int64),
        points_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        points1=np.concatenate(p1),
        points2=np.concatenate(p2),
    )


def _signed_angle_errors_deg(result, centres: np.ndarray) -> np.ndarray:
    """Angles between estimated directions and the true unit c_i - c_j (sign counts)."""
    truth = centres[result.edges[:, 0]] - centres[result.edges[:, 1]]
    sine = np.linalg.norm(np.cross(result.directions, truth), axis=1)
    return np.degrees(np.arctan2(sine, np.sum(result.directions * truth, axis=1)))


def _plane_samples(
    rng: np.random.Generator, counts: list[int], outlier_fraction: float, noise: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit samples near random planes through the origin, with uniform outliers."""
    chunks, normals = [], []
    for count in counts:
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        x = rng.normal(size=(count, 3))
        x -= np.outer(x @ normal, normal)
        x += noise * rng.normal(size=(count, 3))
        bad = rng.random(count) < outlier_fraction
        x[bad] = rng.normal(size=(int(bad.sum()), 3))
        chunks.append(x / np.linalg.norm(x, axis=1, keepdims=True))
        normals.append(normal)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return np.concatenate(chunks), offsets, np.stack(normals)


def _unsigned_angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # arctan2 of |a x b| and |a . b| stays accurate for tiny angles, unlike arccos.
    sine = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(sine, np.abs(np.sum(a * b, axis=1))))


@pytest.mark.parametrize("solver", ["irls", "clarabel", "pca"])
def test_exact_correspondences_give_exact_oriented_lines(rng, solver):
    rotations, centres, points = _scene(rng, num_cameras=6, num_points=25)
    graph = _view_graph(rotations, centres, points, rng)
    result = estimate_lines(graph, rotations, LineOptions(solver=solver))
    assert result.status is Status.SOLVED
    assert result.solver == solver
    errors = _signed_angle_errors_deg(result, centres)
    assert errors.max() < 1e-3
    assert not result.degenerate.any()
    assert np.allclose(result.residuals, 0.0, atol=1e-6)
    assert np.allclose(result.inlier_fraction, 1.0)
    assert np.allclose(np.linalg.norm(result.directions, axis=1), 1.0)
    column = result.directions[:, :, None]
    assert np.allclose(result.line_projectors @ column, column)


def test_samples_are_normals_of_epipolar_planes_orthogonal_to_the_baseline(rng):
    # (4.3a): every nu_ij^k is orthogonal to t_i - t_j, and the rays meet at the 3D point.
    rotations, centres, points = _scene(rng, num_cameras=4, num_points=20)
    graph = _view_graph(rotations, centres, points, rng)
    samples = subspace_samples(graph, rotations)
    seg = np.repeat(np.arange(graph.num_edges), np.diff(samples.offsets))
    baseline = centres[graph.edges[seg, 0]] - centres[graph.edges[seg, 1]]
    assert np.allclose(np.einsum("ki,ki->k", samples.samples, baseline), 0.0, atol=1e-10)
    assert np.allclose(np.linalg.norm(samples.samples, axis=1), 1.0)
    assert np.all(samples.parallax_deg > 0)


def test_noisy_correspondences_give_lines_within_a_small_angle(rng):
    rotations, centres, points = _scene(rng, num_cameras=8, num_points=80)
    graph = _view_graph(rotations, centres, points, rng, noise=1e-3)
    result = estimate_lines(graph, rotations)
    errors = _signed_angle_errors_deg(result, centres)
    assert result.status is Status.SOLVED
    assert np.median(errors) < 0.5
    assert errors.max() < 2.0
    assert not result.degenerate.any()


def test_s_reaper_lines_beat_pca_with_mismatched_features(rng):
    rotations, centres, points = _scene(rng, num_cameras=8, num_points=80)
    graph = _view_graph(rotations, centres, points, rng, noise=5e-4, outlier_fraction=0.3)
    result = estimate_lines(graph, rotations)
    robust = _signed_angle_errors_deg(result, centres)
    simple = _signed_angle_errors_deg(
        estimate_lines(graph, rotations, LineOptions(solver="pca")), centres
    )
    assert np.median(robust) < 0.5
    # Mismatches on a narrow-baseline pair can outweigh its thin fan of true epipolar planes;
    # the few edges where S-REAPER then fails are the ones it flags (too few plane inliers).
    assert result.degenerate.sum() <= 3
    assert robust[~result.degenerate].max() < 3.0
    assert np.median(robust) < 0.25 * np.median(simple)
    assert np.mean(robust) < np.mean(simple)


@pytest.mark.parametrize("outlier_fraction", [0.0, 0.2, 0.45])
def test_irls_matches_clarabel_optimum_of_4_4(rng, outlier_fraction):
    counts = rng.integers(6, 70, size=12).tolist()
    samples, offsets, _ = _plane_samples(rng, counts, outlier_fraction, noise=0.02)
    reference = s_reaper_clarabel(samples, offsets, tolerance=1e-10)
    assert reference.converged.all()
    # Clarabel's Q* is feasible for (4.4b).
    eigenvalues = np.linalg.eigvalsh(reference.projectors)
    assert np.all(eigenvalues > -1e-7) and np.all(eigenvalues < 1 + 1e-7)
    assert np.allclose(np.trace(reference.projectors, axis1=1, axis2=2), 2.0, atol=1e-7)
    fast = s_reaper_irls(samples, offsets)
    assert fast.converged.all()
    # Every IRLS iterate is feasible, so its objective cannot undercut the optimum.
    assert np.all(fast.objectives >= reference.objectives * (1 - 1e-7))
    assert np.allclose(fast.objectives, reference.objectives, rtol=1e-6)
    assert np.all(_unsigned_angles_deg(fast.normals, reference.normals) < 0.05)
    eigenvalues = np.linalg.eigvalsh(fast.projectors)
    assert np.all(eigenvalues > -1e-9) and np.all(eigenvalues < 1 + 1e-9)


def test_s_reaper_beats_pca_on_samples_with_outliers(rng):
    samples, offsets, truth = _plane_samples(rng, [200] * 40, outlier_fraction=0.35, noise=0.01)
    robust = _unsigned_angles_deg(s_reaper_irls(samples, offsets).normals, truth)
    simple = _unsigned_angles_deg(pca_planes(samples, offsets).normals, truth)
    assert np.median(robust) < 1.0
    assert np.median(robust) < 0.2 * np.median(simple)


def test_irls_batches_do_not_change_the_result(rng):
    counts = rng.integers(2, 120, size=30).tolist()
    samples, offsets, _ = _plane_samples(rng, counts, 0.25, noise=0.01)
    whole = s_reaper_irls(samples, offsets)
    split = s_reaper_irls(samples, offsets, batch_samples=50)
    assert np.allclose(whole.projectors, split.projectors, atol=1e-12)
    assert np.array_equal(whole.iterations, split.iterations)


def test_chunks_of_the_stage_do_not_change_the_result(rng):
    rotations, centres, points = _scene(rng, num_cameras=6, num_points=40)
    graph = _view_graph(rotations, centres, points, rng, noise=1e-3, outlier_fraction=0.2)
    whole = estimate_lines(graph, rotations)
    split = estimate_lines(graph, rotations, LineOptions(chunk_samples=100))
    for name in ("directions", "residuals", "objectives", "inlier_fraction", "plane_spread_deg",
                 "median_parallax_deg", "degenerate", "iterations"):
        np.testing.assert_allclose(getattr(split, name), getattr(whole, name), atol=1e-12)


def test_a_sample_cap_takes_evenly_spaced_correspondences(rng):
    rotations, centres, points = _scene(rng, num_cameras=5, num_points=120)
    graph = _view_graph(rotations, centres, points, rng, noise=1e-3)
    whole = subspace_samples(graph, rotations)
    capped = subspace_samples(graph, rotations, max_per_edge=30)
    counts = np.diff(graph.points_offsets)
    np.testing.assert_array_equal(np.diff(capped.offsets), np.minimum(counts, 30))
    # Edge e's k-th kept sample is its correspondence floor(k n / 30).
    for e in range(graph.num_edges):
        kept = capped.samples[capped.offsets[e]:capped.offsets[e + 1]]
        picks = np.arange(min(counts[e], 30)) * counts[e] // min(counts[e], 30)
        np.testing.assert_array_equal(kept, whole.samples[whole.offsets[e] + picks])
    # The capped lines stay within the noise of the full ones.
    full = estimate_lines(graph, rotations, LineOptions(max_samples=0))
    cut = estimate_lines(graph, rotations, LineOptions(max_samples=30))
    assert _unsigned_angles_deg(full.directions, cut.directions).max() < 0.2
    assert np.median(_signed_angle_errors_deg(cut, centres)) < 0.5
    with pytest.raises(ValueError, match="max_samples"):
        LineOptions(max_samples=3)


def test_pca_is_the_least_squares_plane(rng):
    samples, offsets, _ = _plane_samples(rng, [40, 15], 0.3, noise=0.05)
    fit = pca_planes(samples, offsets)
    for e in range(2):
        nu = samples[offsets[e] : offsets[e + 1]]
        _, _, vt = np.linalg.svd(nu)
        assert _unsigned_angles_deg(fit.normals[e : e + 1], vt[2:3])[0] < 1e-6
        # No other unit normal has a smaller sum of squared distances.
        trial = rng.normal(size=(500, 3))
        trial /= np.linalg.norm(trial, axis=1, keepdims=True)
        assert np.sum((nu @ fit.normals[e]) ** 2) <= np.min(np.sum((nu @ trial.T) ** 2, axis=0))


def test_degenerate_edges_are_flagged(rng):
    rotations, centres, points = _scene(rng, num_cameras=5, num_points=40)
    # Camera 4 sits where camera 3 is: edge (3, 4) is a pure rotation.
    centres[4] = centres[3]
    rotations[4] = _look_at(centres[4], np.array([0.5, 0.5, 0.0]), rng)
    edges = np.array([(0, 1), (0, 2), (1, 2), (3, 4), (0, 3)], dtype=np.int64)
    graph = _view_graph(
        rotations, centres, points, rng, noise=1e-3, edges=edges,
        num_points_per_edge=np.array([40, 5, 40, 40, 40]),
    )
    result = estimate_lines(graph, rotations)
    assert result.degenerate.tolist() == [False, True, False, True, False]
    assert result.num_samples[1] == 5
    assert result.median_parallax_deg[3] < 0.1


def test_coplanar_points_with_the_baseline_leave_the_line_undetermined(rng):
    # Every 3D point on one plane through both centres: all epipolar planes coincide.
    centres = np.array([[-1.0, 0.0, -4.0], [1.0, 0.0, -4.0]])
    rotations = np.stack([_look_at(c, np.zeros(3), rng) for c in centres])
    points = np.c_[rng.uniform(-1, 1, 30), np.zeros(30), rng.uniform(-1, 1, 30)]
    graph = _view_graph(rotations, centres, points, rng, noise=1e-4)
    result = estimate_lines(graph, rotations)
    assert result.plane_spread_deg[0] < 1.0
    assert result.degenerate[0]


def test_edge_subset_reads_only_its_nodes_rotations(rng):
    rotations, centres, points = _scene(rng, num_cameras=6, num_points=30)
    graph = _view_graph(rotations, centres, points, rng)
    subset = np.array([7, 0, 3])
    untouched = np.setdiff1d(np.arange(6), graph.edges[subset].ravel())
    partial = rotations.copy()
    partial[untouched] = np.nan  # nodes the rotation stage dropped
    result = estimate_lines(graph, partial, edge_indices=subset)
    assert np.array_equal(result.edge_indices, subset)
    assert np.array_equal(result.edges, graph.edges[subset])
    assert _signed_angle_errors_deg(result, centres).max() < 1e-3


def test_edges_with_fewer_than_two_samples_get_no_direction(rng):
    rotations, centres, points = _scene(rng, num_cameras=3, num_points=30)
    graph = _view_graph(
        rotations, centres, points, rng, num_points_per_edge=np.array([30, 1, 0])
    )
    result = estimate_lines(graph, rotations)
    assert np.all(np.isfinite(result.directions[0]))
    assert np.all(np.isnan(result.directions[1:]))
    assert result.degenerate.tolist() == [False, True, True]


def test_bad_input_raises_value_error(rng):
    rotations, centres, points = _scene(rng, num_cameras=3, num_points=10)
    graph = _view_graph(rotations, centres, points, rng)
    with pytest.raises(ValueError, match="solver"):
        LineOptions(solver="ransac")
    with pytest.raises(ValueError, match="min_samples"):
        LineOptions(min_samples=1)
    with pytest.raises(ValueError, match="rotations.shape"):
        estimate_lines(graph, rotations[:2])
    skewed = rotations.copy()
    skewed[1] *= 1.1
    with pytest.raises(ValueError, match=r"rotations\[1\] is not a rotation"):
        estimate_lines(graph, skewed)
    with pytest.raises(ValueError, match="edge_indices"):
        estimate_lines(graph, rotations, edge_indices=np.array([0, 5]))
    with pytest.raises(ValueError, match="at least 2"):
        s_reaper_irls(np.eye(3), np.array([0, 1, 3]))
    with pytest.raises(ValueError, match="offsets run"):
        pca_planes(np.eye(3), np.array([0, 2]))


def _synthetic_database(path, *, relative_pose: bool):
    """A pycolmap synthetic scene in a database: 0.5 px noise, 20 % outlier matches."""
    pycolmap = pytest.importorskip("pycolmap")
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = 8
    options.num_points3D = 150
    options.inlier_match_ratio = 0.8
    options.two_view_geometry_has_relative_pose = relative_pose
    with pycolmap.Database.open(path) as database:
        reconstruction = pycolmap.synthesize_dataset(options, database)
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = 0.5
        pycolmap.synthesize_noise(noise, reconstruction, database)
    return reconstruction


def test_lines_from_a_synthetic_database_match_the_true_centres(tmp_path):
    from colmap_sdr import estimate_rotations, read_view_graph
    from colmap_sdr.colmap.database import ViewGraphOptions
    from colmap_sdr.motion.rotations import project_to_so3

    directions = {}
    for relative_pose in (True, False):
        path = tmp_path / f"scene_{relative_pose}.db"
        reconstruction = _synthetic_database(path, relative_pose=relative_pose)
        graph = read_view_graph(path, ViewGraphOptions(min_num_inliers=15))
        rotations = estimate_rotations(graph.num_nodes, graph.edges, graph.relative_rotations)
        result = estimate_lines(graph, rotations.rotations, edge_indices=rotations.inlier_edges)
        poses = [reconstruction.image(int(k)).cam_from_world() for k in graph.image_ids]
        truth_r = np.stack([p.rotation.matrix() for p in poses])
        centres = np.stack([-p.rotation.matrix().T @ p.translation for p in poses])
        # The rotations live in the first kept camera's world frame: X_est = W X_true.
        # R_true = R_est W, so W is the rotation nearest to sum_n R_est^T R_true.
        w = project_to_so3(np.einsum("nji,njk->ik", rotations.rotations, truth_r)[None])[0]
        # Rows W^T d: the directions in the true world frame.
        aligned = dataclasses.replace(result, directions=result.directions @ w)
        errors = _signed_angle_errors_deg(aligned, centres)
        assert result.status is Status.SOLVED
        assert not result.degenerate.any()
        assert np.median(errors) < 0.5
        assert errors.max() < 2.0
        directions[relative_pose] = result.directions
    np.testing.assert_allclose(directions[True], directions[False], atol=1e-3)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["fountain-P11", "Herz-Jesus-P25"])
def test_strecha_lines_match_the_ground_truth(scene):
    from pathlib import Path

    from colmap_sdr import estimate_rotations, read_view_graph
    from colmap_sdr.evaluation.datasets import load_strecha_ground_truth
    from colmap_sdr.motion.rotations import project_to_so3

    root = Path(__file__).resolve().parent.parent
    database = root / "data" / scene / "database.db"
    if not database.exists():
        pytest.skip(f"{database} missing: run scripts/build_strecha_database.py")
    graph = read_view_graph(database)
    truth = load_strecha_ground_truth(root.parent / "shared" / "datasets" / "strecha" / scene)
    truth_r = np.stack([truth[name][0] for name in graph.image_names])
    centres = np.stack([-truth[name][0].T @ truth[name][1] for name in graph.image_names])
    rotations = estimate_rotations(graph.num_nodes, graph.edges, graph.relative_rotations)
    result = estimate_lines(graph, rotations.rotations, edge_indices=rotations.inlier_edges)
    nodes = np.unique(result.edges)
    w = project_to_so3(np.einsum("nji,njk->ik", rotations.rotations[nodes], truth_r[nodes])[None])[0]
    aligned = dataclasses.replace(result, directions=result.directions @ w)
    errors = _signed_angle_errors_deg(aligned, centres)
    assert not result.degenerate.any()
    assert np.median(errors) < 0.2
    assert errors.max() < 1.5  # oriented: the cheirality sign is right on every edge


def test_iteration_cap_is_reported_in_the_status(rng, caplog):
    rotations, centres, points = _scene(rng, num_cameras=4, num_points=40)
    graph = _view_graph(rotations, centres, points, rng, noise=1e-3, outlier_fraction=0.2)
    result = estimate_lines(graph, rotations, LineOptions(irls_max_iterations=2))
    assert result.status is Status.MAX_ITERATIONS
    assert np.all(result.iterations == 2)
    assert "max_iterations" in caplog.text


def test_docstring_examples_run():
    import doctest

    import colmap_sdr.motion.lines

    outcome = doctest.testmod(colmap_sdr.motion.lines, extraglobs={"np": np})
    assert outcome.attempted >= 2 and outcome.failed == 0
