"""Cameras the global stages leave out are registered by resection after bundle adjustment, and
a smaller model whose cameras the larger one registers is merged into it (issue 12)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pycolmap
import pytest

from colmap_sdr.pipeline.mapper import run_mapper

from helpers import delete_pairs, errors, mapper_options, synthesize_database

NUM_FRAMES = 10


@pytest.fixture
def weakly_attached(tmp_path):
    """A synthetic scene whose last camera keeps one verified pair: no parallel rigid component
    holds a camera of degree one, so the global stages cannot locate it, yet its one pair gives
    it hundreds of matches to the model's points."""
    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=NUM_FRAMES,
                                point2d_stddev_px=0.5)
    with pycolmap.Database.open(path) as database:
        ids = sorted(image.image_id for image in database.read_all_images())
    victim = ids[-1]
    delete_pairs(path, [(other, victim) for other in ids[1:-1]])
    (tmp_path / "images").mkdir()
    return path, tmp_path / "images", truth, victim


def posed_by(result, name: str) -> str | None:
    return next((e["posed_by"] for e in result.report.posed_images if e["image_name"] == name),
                None)


def test_a_camera_only_resection_can_register(weakly_attached):
    database, images, truth, victim = weakly_attached
    name = truth.image(victim).name
    alone = run_mapper(database, images, mapper_options(extract_colors=False,
                                                       register_left_out=False))
    assert alone.reconstructions[0].num_reg_images() == NUM_FRAMES - 1
    assert [e["image_name"] for e in alone.report.left_out_images] == [name]
    assert "rigid component" in alone.report.left_out_images[0]["reason"]

    result = run_mapper(database, images, mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert len(result.reconstructions) == 1 and model.num_reg_images() == NUM_FRAMES
    assert result.report.left_out_images == []
    assert posed_by(result, name) == "resection"
    assert result.report.models[0].num_resected == 1
    assert sum(e["posed_by"] == "sdr" for e in result.report.posed_images) == NUM_FRAMES - 1
    rotation, centre = errors(model, truth)
    assert np.max(rotation) < 0.5
    # Centre errors in scene units (the synthetic scene is a few units across).
    assert np.max(centre) < 0.05


def test_a_smaller_model_is_merged_by_resection(tmp_path):
    """Two rigid halves joined only by pairs that no rigid component spans: the line graph
    splits them into two models, and the larger one registers the other's cameras."""
    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=NUM_FRAMES,
                                point2d_stddev_px=0.5)
    ids = sorted(truth.reg_image_ids())
    first, second = ids[:6], ids[6:]
    # Between the halves only a path of single pairs (each camera of the second half keeps one
    # pair into the first), which is not parallel rigid: a hinge per camera.
    cut = [(a, b) for a in first for b in second if not (a == first[-1] and b == second[0])]
    delete_pairs(path, cut)
    (tmp_path / "images").mkdir()
    apart = run_mapper(path, tmp_path / "images", mapper_options(extract_colors=False,
                                                                register_left_out=False))
    assert len(apart.reconstructions) == 2
    merged = run_mapper(path, tmp_path / "images", mapper_options(extract_colors=False))
    assert len(merged.reconstructions) == 1
    assert merged.reconstructions[0].num_reg_images() == NUM_FRAMES
    rotation, centre = errors(merged.reconstructions[0], truth)
    assert np.max(rotation) < 0.5 and np.max(centre) < 0.05


def test_resection_options_are_checked():
    with pytest.raises(ValueError, match="max_resection_rounds"):
        mapper_options(max_resection_rounds=0)
    with pytest.raises((TypeError, ValueError), match="register_left_out"):
        mapper_options(register_left_out="yes")


def test_collinear_centres_are_detected():
    from colmap_sdr.core.status import Status
    from colmap_sdr.pipeline.conditioning import assess_location, collinearity
    from colmap_sdr.pipeline.results import LocatedModel

    rng = np.random.default_rng(0)
    road = np.c_[np.linspace(0, 50, 20), 0.2 * rng.standard_normal(20), np.zeros(20)]
    cloud = rng.standard_normal((20, 3))
    assert collinearity(road) < 0.02 and collinearity(cloud) > 0.3

    class Solved:  # the fields assess_location reads of a location result
        status, certified = Status.SOLVED, True

    model = LocatedModel(nodes=np.arange(20), centres=road, unlocated=np.zeros(0, int),
                         result=Solved())
    problems = assess_location(model, collinear_ratio_max=0.05).problems
    assert len(problems) == 1 and problems[0].startswith("nearly collinear")
    model = LocatedModel(nodes=np.arange(20), centres=cloud, unlocated=np.zeros(0, int),
                         result=Solved())
    assert not assess_location(model, collinear_ratio_max=0.05).ill_posed

    class Unfinished:
        status, certified = Status.MAX_ITERATIONS, False

    # An unfinished solve on centres in general position: solved again, from those centres.
    model = LocatedModel(nodes=np.arange(20), centres=cloud, unlocated=np.zeros(0, int),
                         result=Unfinished())
    conditioning = assess_location(model, collinear_ratio_max=0.05)
    assert conditioning.ill_posed and conditioning.general_position
    model = LocatedModel(nodes=np.arange(20), centres=road, unlocated=np.zeros(0, int),
                         result=Unfinished())
    conditioning = assess_location(model, collinear_ratio_max=0.05)
    assert conditioning.ill_posed and not conditioning.general_position


def test_the_stage_that_locates_a_model_decides_its_repositioning():
    """conditioned(): an ill-posed model is repositioned with location_fallback "points" only,
    and never once position priors made its centres metric."""
    from colmap_sdr.core.status import Status
    from colmap_sdr.pipeline.conditioning import conditioned
    from colmap_sdr.pipeline.results import LocatedModel, ModelPriors

    road = np.c_[np.linspace(0, 50, 20), 0.2 * np.random.default_rng(0).standard_normal(20),
                 np.zeros(20)]

    class Solved:
        status, certified = Status.SOLVED, True

    model = LocatedModel(nodes=np.arange(20), centres=road, unlocated=np.zeros(0, int),
                         result=Solved())
    assert model.conditioning is None and not model.reposition
    decided = conditioned(model, mapper_options())
    assert decided.reposition and decided.conditioning.ill_posed
    assert not conditioned(model, mapper_options(location_fallback="none")).reposition

    def priors(status):
        return ModelPriors(nodes=np.arange(3), positions_m=road[:3],
                           covariances_m2=np.full((3, 3, 3), np.nan),
                           rejected=np.zeros(3, bool), residuals_m=np.zeros(3), status=status)

    metric = dataclasses.replace(model, priors=priors(Status.SOLVED))
    decided = conditioned(metric, mapper_options())
    assert decided.conditioning.ill_posed and not decided.reposition
    unused = dataclasses.replace(model, priors=priors(None))  # too few priors to try
    assert conditioned(unused, mapper_options()).reposition


def test_centres_that_fit_their_lines_poorly_are_repositioned():
    """A certified optimum whose centres leave a tenth of the lines several degrees off (noisy
    lines) counts as roughly located; exact lines do not; the residuals are the true angles."""
    from colmap_sdr.core.status import Status
    from colmap_sdr.pipeline.conditioning import assess_location
    from colmap_sdr.pipeline.results import LocatedModel
    from colmap_sdr.locations.line_fit import line_residuals_deg

    rng = np.random.default_rng(1)
    centres = rng.standard_normal((30, 3))
    edges = np.array([(i, j) for i in range(30) for j in range(i + 1, 30)])
    exact = centres[edges[:, 0]] - centres[edges[:, 1]]
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    assert np.max(line_residuals_deg(centres, edges, exact)) < 1e-6
    # Each line turned by a known angle about an axis perpendicular to it.
    turn_deg = rng.uniform(0, 8, len(edges))
    axis = np.cross(exact, rng.standard_normal(exact.shape))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    turn = np.radians(turn_deg)[:, None]
    noisy = np.cos(turn) * exact + np.sin(turn) * np.cross(axis, exact)
    residuals = line_residuals_deg(centres, edges, noisy)
    np.testing.assert_allclose(residuals, turn_deg, atol=1e-9)
    flipped = line_residuals_deg(centres, edges, -exact)
    np.testing.assert_allclose(flipped, 180.0, atol=1e-6)

    class Solved:  # a certified optimum
        status, certified = Status.SOLVED, True

    def model(directions):
        return LocatedModel(nodes=np.arange(30), centres=centres, unlocated=np.zeros(0, int),
                            result=Solved(), line_residual_p90_deg=float(
                                np.percentile(line_residuals_deg(centres, edges, directions), 90)))

    clean = assess_location(model(exact), 0.05, line_residual_p90_max_deg=1.0)
    assert not clean.ill_posed
    rough = assess_location(model(noisy), 0.05, line_residual_p90_max_deg=1.0)
    assert rough.ill_posed and rough.general_position
    assert rough.problems[0].startswith("the centres fit their lines poorly")
    # Off by default: the threshold is infinite.
    assert not assess_location(model(noisy), 0.05).ill_posed


def test_an_unfinished_location_solve_is_repositioned_from_its_centres(weakly_attached):
    """One multiplier update leaves the SDR at its iteration cap: the centres are solved again
    from the tracks, starting from the SDR's, and the model is as accurate."""
    from colmap_sdr import LocationOptions, LowRankOptions

    database, images, truth, _ = weakly_attached
    capped = LocationOptions(lowrank=LowRankOptions(max_outer_iterations=1))
    result = run_mapper(database, images, mapper_options(extract_colors=False, locations=capped))
    report = result.report.models[0]
    assert report.repositioned and report.verdict == "good"
    assert any(p.startswith("the location solve ended MAX_ITERATIONS") for p in report.location_problems)
    rotation, centre = errors(result.reconstructions[0], truth)
    assert np.max(rotation) < 0.5 and np.max(centre) < 0.05


def test_the_fallback_positions_cameras_from_the_points(weakly_attached):
    """Every model counted as ill-posed (collinear_ratio_max = 1): the centres are solved again
    from the tracks before bundle adjustment, and the model is as accurate; with the fallback
    off the doubt stays on the verdict."""
    database, images, truth, _ = weakly_attached
    result = run_mapper(database, images, mapper_options(extract_colors=False,
                                                        collinear_ratio_max=1.0))
    report = result.report.models[0]
    assert report.repositioned and report.verdict == "good"
    assert report.location_problems and report.location_problems[0].startswith("nearly collinear")
    rotation, centre = errors(result.reconstructions[0], truth)
    assert np.max(rotation) < 0.5 and np.max(centre) < 0.05
    kept = run_mapper(database, images, mapper_options(extract_colors=False, collinear_ratio_max=1.0,
                                                      location_fallback="none"))
    assert not kept.report.models[0].repositioned
    assert kept.report.models[0].verdict == "suspect"


def test_parallel_lines_skip_the_sdr():
    from colmap_sdr.locations.line_fit import line_alignment

    rng = np.random.default_rng(1)
    road = np.c_[np.ones(30), 0.01 * rng.standard_normal((30, 2))] * rng.choice([-1, 1], (30, 1))
    road /= np.linalg.norm(road, axis=1, keepdims=True)
    ring = rng.standard_normal((30, 3))
    ring /= np.linalg.norm(ring, axis=1, keepdims=True)
    assert line_alignment(road) > 0.999 and line_alignment(ring) < 0.6
    assert np.isnan(line_alignment(np.zeros((0, 3))))


def _refined_with_one_camera_misplaced(tmp_path, min_image_observations: int,
                                       min_image_observed_fraction: float):
    """The true poses of a synthetic scene, but one camera moved across the scene and turned by
    40 deg, triangulated and bundle-adjusted; returns the model, the truth and that camera."""
    from colmap_sdr.colmap.model_refinement import load_database_cache, posed_reconstruction, \
        triangulate_and_refine

    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=NUM_FRAMES,
                                point2d_stddev_px=0.5)
    ids = np.array(sorted(truth.reg_image_ids()))
    rotations = np.stack([truth.image(int(i)).cam_from_world().rotation.matrix() for i in ids])
    centres = np.stack([truth.image(int(i)).projection_center() for i in ids])
    victim = int(ids[3])
    turn = pycolmap.Rotation3d(np.deg2rad(40.0) * np.array([0.0, 1.0, 0.0])).matrix()
    rotations[3] = turn @ rotations[3]
    centres[3] = -2.0 * centres[3]
    pairs = np.array([(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]])
    cache = load_database_cache(path, pairs, {truth.image(int(i)).name for i in ids})
    model = posed_reconstruction(cache, ids, rotations, centres)
    settings = mapper_options(
        extract_colors=False, min_image_observations=min_image_observations,
        min_image_observed_fraction=min_image_observed_fraction).refine_settings()
    resected = triangulate_and_refine(cache, model, settings)
    return model, truth, victim, resected


@pytest.mark.parametrize(("min_observations", "min_fraction"), [(30, 0.0), (0, 0.25)])
def test_a_misplaced_camera_is_taken_out_and_registered_again_by_resection(
        tmp_path, min_observations, min_fraction):
    """A camera whose pose disagrees with its tracks keeps almost none of its observations
    after bundle adjustment (either rule catches it); it leaves the model and resection places
    it from the points."""
    model, truth, victim, resected = _refined_with_one_camera_misplaced(
        tmp_path, min_observations, min_fraction)
    assert resected == {victim}
    assert model.num_reg_images() == NUM_FRAMES
    assert model.image(victim).num_points3D >= 30
    rotation, centre = errors(model, truth)
    assert np.max(rotation) < 0.5
    assert np.max(centre) < 0.05


def test_without_the_rule_the_misplaced_camera_stays_wrong(tmp_path):
    model, truth, victim, resected = _refined_with_one_camera_misplaced(tmp_path, 0, 0.0)
    assert resected == set()
    assert model.exists_image(victim) and model.image(victim).has_pose
    assert model.image(victim).num_points3D < 30
    rotation, centre = errors(model, truth)
    assert np.max(rotation) > 5.0


def _perturbed_posed_model(tmp_path):
    """A noisy synthetic scene's cache and its model with every pose turned by about 1 deg
    and moved by 0.05 (the scene is a few units across), no points yet."""
    from colmap_sdr.colmap.model_refinement import load_database_cache, posed_reconstruction

    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=NUM_FRAMES,
                                point2d_stddev_px=0.5)
    ids = np.array(sorted(truth.reg_image_ids()))
    rng = np.random.default_rng(3)
    rotations, centres = [], []
    for i in ids:
        pose = truth.image(int(i)).cam_from_world()
        turn = pycolmap.Rotation3d(np.deg2rad(1.0) * rng.standard_normal(3))
        rotations.append((turn * pose.rotation).matrix())
        centres.append(truth.image(int(i)).projection_center() + 0.05 * rng.standard_normal(3))
    pairs = np.array([(a, b) for k, a in enumerate(ids) for b in ids[k + 1:]])
    cache = load_database_cache(path, pairs, {truth.image(int(i)).name for i in ids})
    return cache, posed_reconstruction(cache, ids, np.stack(rotations), np.stack(centres)), truth


def test_the_capped_rounds_move_the_poses_on_the_subset_alone(tmp_path):
    """Rounds on 20 of each image's tracks take perturbed poses back near the truth; the
    model's own points are left where they were (the caller triangulates them again)."""
    from colmap_sdr.colmap.positioning import capped_adjustment, positioning_subset
    from colmap_sdr.colmap.adjustment import (
        GlobalAdjustment,
        bundle_adjustment_options,
        incremental_mapper_options,
    )

    cache, model, truth = _perturbed_posed_model(tmp_path)
    settings = mapper_options(extract_colors=False).refine_settings()
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(model)
    loose = settings.triangulator_options(create_max_angle_error=4.0,
                                          continue_max_angle_error=4.0)
    for image_id in model.reg_image_ids():
        mapper.triangulate_image(loose, image_id)
    before_rotation, before_centre = errors(model, truth)
    subset = positioning_subset(model, 20)
    assert 0 < subset.num_points3D() < model.num_points3D()
    points = {i: model.point3D(i).xyz.copy() for i in model.point3D_ids()}
    adjust = GlobalAdjustment(incremental_mapper_options(settings),
                              bundle_adjustment_options(settings))
    rounds = capped_adjustment(model, subset, cache, rounds=5, max_change=0.0005,
                               mapper_options=incremental_mapper_options(settings), adjust=adjust)
    mapper.end_reconstruction(False)
    assert 1 <= rounds <= 5
    rotation, centre = errors(model, truth)
    assert np.median(rotation) < 0.1 * np.median(before_rotation)
    assert np.median(centre) < 0.1 * np.median(before_centre)
    assert set(model.point3D_ids()) == set(points)
    for point_id, xyz in points.items():
        np.testing.assert_array_equal(model.point3D(point_id).xyz, xyz)


def test_the_capped_rounds_then_the_full_ones_refine_as_the_full_rounds_alone(tmp_path, caplog):
    """triangulate_and_refine with ba_tracks_per_image: the capped rounds run, every track is
    triangulated again, and the refined model is as close to the truth as without them."""
    from colmap_sdr.colmap.model_refinement import triangulate_and_refine

    results = {}
    # Every point of this scene is seen by every frame: the rule that skips rounds on most of
    # the observations is off (share 1), except in the last run, where it skips them.
    for per_image, share in ((0, 1.0), (20, 1.0), (20, 0.0)):
        folder = tmp_path / f"{per_image}-{share}"
        folder.mkdir()
        cache, model, truth = _perturbed_posed_model(folder)
        settings = mapper_options(extract_colors=False, ba_tracks_per_image=per_image,
                                 ba_tracks_max_share=share).refine_settings()
        caplog.clear()
        with caplog.at_level("INFO", logger="colmap_sdr"):
            triangulate_and_refine(cache, model, settings)
        capped = [r for r in caplog.records if "capped bundle adjustment round" in r.message]
        skipped = [r for r in caplog.records if "capped rounds skipped" in r.message]
        assert bool(capped) == bool(per_image and share)
        assert bool(skipped) == bool(per_image and not share)
        if skipped:
            continue
        assert model.num_reg_images() == NUM_FRAMES
        results[per_image] = (errors(model, truth), model.compute_num_observations())
    (rotation, centre), observations = results[20]
    (rotation_full, centre_full), observations_full = results[0]
    assert np.max(rotation) < 0.05 and np.max(centre) < 0.01
    assert np.median(centre) < 1.5 * np.median(centre_full) + 1e-4
    # Every track, not the subset: about as many observations as the full rounds keep.
    assert observations > 0.95 * observations_full
