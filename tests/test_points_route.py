"""Models whose centres come from the points alone (issue 25): tracks from the correspondence
graph, the pre-solve test of the lines, and a view graph whose lines are rigid only in part."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from colmap_sdr import MapperOptions, run_mapper
from colmap_sdr.colmap.tracks import longest_tracks, tracks_from_matches
from colmap_sdr.locations.synthetic import erdos_renyi_edges, noisy_directions
from colmap_sdr.motion.lines.triangles import triangle_residuals_deg
from colmap_sdr.pipeline.results import LineStage
from colmap_sdr.pipeline.stages import rigidity_stage
from helpers import delete_pairs, errors, mapper_options, synthesize


def as_sets(tracks):
    return {frozenset(zip(tracks.image_ids[lo:hi].tolist(), tracks.point2D_idx[lo:hi].tolist()))
            for lo, hi in zip(tracks.offsets[:-1], tracks.offsets[1:])}


def test_tracks_join_matches_transitively():
    # Images 10, 20, 30: keypoint 0 of each matched round the triangle, keypoint 1 of the
    # first two only.
    tracks = tracks_from_matches(
        np.array([10, 20, 30]), np.array([2, 2, 2]), np.array([[0, 1], [1, 2], [0, 2]]),
        [np.array([[0, 0], [1, 1]]), np.array([[0, 0]]), np.array([[0, 0]])])
    assert as_sets(tracks) == {frozenset({(10, 0), (20, 0), (30, 0)}),
                               frozenset({(10, 1), (20, 1)})}
    np.testing.assert_array_equal(np.sort(tracks.lengths), [2, 3])


def test_a_wrong_match_does_not_put_an_image_twice_in_a_track():
    # Two scene points, each seen in images 0, 1, 2 (keypoints 0 and 1); one wrong match of
    # the weak pair (1, 2) joins keypoint 0 of image 1 to keypoint 1 of image 2, so the
    # transitive closure would hold image 2 (and 0, 1) twice.
    good = np.array([[0, 0], [1, 1]])
    tracks = tracks_from_matches(
        np.array([0, 1, 2]), np.array([2, 2, 2]), np.array([[0, 1], [0, 2], [1, 2]]),
        [good, good, np.array([[0, 1]])])
    assert as_sets(tracks) == {frozenset({(0, 0), (1, 0), (2, 0)}),
                               frozenset({(0, 1), (1, 1), (2, 1)})}
    for lo, hi in zip(tracks.offsets[:-1], tracks.offsets[1:]):
        assert np.unique(tracks.image_ids[lo:hi]).size == hi - lo


def test_correspondence_tracks_of_the_named_pairs_only(tmp_path):
    # The positioning from random centres takes the tracks of the rotation-inlier pairs only:
    # with one pair named, every track is a match of that pair.
    import pycolmap

    from colmap_sdr.colmap.tracks import correspondence_tracks

    database = tmp_path / "database.db"
    synthesize(database, num_frames=5)
    with pycolmap.Database.open(database) as opened:
        cache = pycolmap.DatabaseCache.create(opened, pycolmap.DatabaseCacheOptions())
        matches = opened.read_two_view_geometry(2, 4).inlier_matches
    every = correspondence_tracks(cache)
    one = correspondence_tracks(cache, {int(pycolmap.image_pair_to_pair_id(2, 4))})
    assert set(np.unique(every.image_ids).tolist()) == {1, 2, 3, 4, 5}
    assert as_sets(one) == {frozenset({(2, int(a)), (4, int(b))}) for a, b in matches}


def test_longest_tracks_per_image():
    tracks = tracks_from_matches(
        np.array([0, 1, 2]), np.array([3, 3, 3]), np.array([[0, 1], [1, 2]]),
        [np.array([[0, 0], [1, 1], [2, 2]]), np.array([[0, 0]])])
    lengths = tracks.lengths
    chosen = longest_tracks(tracks, np.array([0, 1, 2]), 1)
    # Every image keeps its longest track: the one of length 3 through all three.
    assert chosen.size == 1 and lengths[chosen[0]] == 3
    assert longest_tracks(tracks, np.array([0, 1, 2]), 0).size == tracks.num_tracks


def test_triangle_residuals_measure_line_noise(rng):
    centres = rng.normal(size=(60, 3))
    edges = erdos_renyi_edges(60, 12, rng)
    exact = centres[edges[:, 0]] - centres[edges[:, 1]]
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    assert triangle_residuals_deg(60, edges, exact).max() < 1e-8
    sigma = 0.02  # about 1.15 deg per line
    noisy = noisy_directions(centres, edges, sigma, 0.0, rng)
    residuals = triangle_residuals_deg(60, edges, noisy)
    assert residuals.size > 100
    assert 0.5 * np.degrees(sigma) < np.median(residuals) < 2.0 * np.degrees(sigma)
    # No triangle, no residual.
    assert triangle_residuals_deg(4, np.array([[0, 1], [1, 2], [2, 3]]), exact[:3]).size == 0


def test_rigidity_stage_takes_the_whole_part_when_its_rigid_pieces_are_small():
    # Lines: a rigid triangle on 0, 1, 2 and a chain 2-3-4-5-6-7 (single edges are rigid
    # pieces of two); the pairs connect all eight cameras.
    edges = np.array([[0, 1], [1, 2], [0, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7]])
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(edges.shape[0], 3))
    lines = LineStage(edges=edges, directions=directions / np.linalg.norm(directions, axis=1,
                                                                          keepdims=True),
                      num_lines=edges.shape[0], num_degenerate=0)
    plain = rigidity_stage(lines, 8, MapperOptions())
    assert plain.models[0].tolist() == [0, 1, 2] and plain.why_not_by_lines(0) == ""
    whole = rigidity_stage(lines, 8, MapperOptions(), pairs=edges)
    assert whole.models[0].tolist() == list(range(8))
    assert "rigid components of at most 3" in whole.why_not_by_lines(0)
    # A rigid share of 3/8 is kept as lines with a lower bar, and with the fallback off.
    assert rigidity_stage(lines, 8, MapperOptions(min_rigid_share=0.3),
                          pairs=edges).models[0].tolist() == [0, 1, 2]
    assert rigidity_stage(lines, 8, MapperOptions(location_fallback="none"),
                          pairs=edges).models[0].tolist() == [0, 1, 2]


def test_a_chain_rigid_only_at_one_end_is_one_model_from_the_points(tmp_path):
    # Twelve images; pairs between neighbours only, and between second neighbours among the
    # first five: their lines are rigid on 5 cameras, the rest a chain of single lines. The
    # tracks run along the chain, so the points fix every centre.
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    ids = sorted(truth.images)
    keep = {(a, b) for a, b in zip(ids, ids[1:])} | {(a, b) for a, b in zip(ids[:5], ids[2:5])}
    delete_pairs(database, [p for p in itertools.combinations(ids, 2) if p not in keep])
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False))
    assert list(result.reconstructions) == [0]
    model = result.reconstructions[0]
    assert sorted(model.reg_image_ids()) == ids
    rotation, centre = errors(model, truth)
    assert rotation.max() < 0.5 and np.median(centre) < 0.05
    report = result.report.models[0]
    assert report.repositioned and report.verdict == "good"
    assert any("rigid components" in p for p in report.location_problems)


@pytest.mark.parametrize("fallback", ["points", "none"])
def test_noisy_lines_skip_the_sdr_only_with_the_points_fallback(tmp_path, fallback, monkeypatch):
    # A tiny triangle bar makes the synthetic scene's lines count as noisy.
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    from colmap_sdr.pipeline import stages

    solved = []
    real = stages.locate_model
    monkeypatch.setattr(stages, "locate_model",
                        lambda *a, **k: solved.append(1) or real(*a, **k))
    options = mapper_options(extract_colors=False, line_triangle_p90_max_deg=1e-9,
                            location_fallback=fallback)
    result = run_mapper(database, tmp_path, options)
    model = result.reconstructions[0]
    assert model.num_reg_images() == 12
    rotation, centre = errors(model, truth)
    assert rotation.max() < 0.2 and np.median(centre) < 0.02
    if fallback == "points":
        assert not solved and result.report.models[0].repositioned
        assert "noisy" in result.report.models[0].location_problems[0]
    else:
        assert solved and not result.report.models[0].repositioned


def test_a_model_from_the_points_agrees_between_two_runs_to_round_off(tmp_path):
    # Global positioning runs on every core whatever num_threads says (pycolmap does not
    # expose its thread count), so such a model is not bit-identical between runs, but on a
    # clean small set its centres agree far below any error (docs/reliability.md).
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    ids = sorted(truth.images)
    keep = {(a, b) for a, b in zip(ids, ids[1:])} | {(a, b) for a, b in zip(ids[:5], ids[2:5])}
    delete_pairs(database, [p for p in itertools.combinations(ids, 2) if p not in keep])
    runs = [run_mapper(database, tmp_path, mapper_options(extract_colors=False, num_threads=1))
            for _ in range(2)]
    assert runs[0].report.models[0].repositioned
    centres = [np.array([model.image(i).projection_center() for i in ids])
               for model in (run.reconstructions[0] for run in runs)]
    extent = np.linalg.norm(centres[0] - centres[0].mean(axis=0), axis=1).max()
    assert np.abs(centres[0] - centres[1]).max() < 1e-9 * extent
