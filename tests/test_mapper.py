"""The mapper end to end on pycolmap's synthetic databases, against the synthetic truth."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_sdr import (
    LocationOptions,
    MapperOptions,
    ReconstructionError,
    RotationOptions,
    global_mapping,
    run_mapper,
)
from colmap_sdr.core.status import Status
from colmap_sdr.core.so3 import aligned_rotation_errors_deg
from colmap_sdr.locations.line_fit import orient_by_lines
from colmap_sdr.locations.rig_frames import RigLocationOptions
from colmap_sdr.pipeline import stages
from colmap_sdr.pipeline.mapper import (
    line_stage,
    location_stage,
    refinement_stage,
    rigidity_stage,
    rotation_stage,
    select_rigid_models,
    view_graph_stage,
)
from helpers import REPO_ROOT, STRECHA, delete_pairs, digest, errors, mapper_options, synthesize

FOUNTAIN_DB = REPO_ROOT / "data" / "fountain-P11" / "database.db"


def split_scene(folder: Path, size_a: int, *, hinge: bool):
    """A noisy synthetic scene whose pairs between its first ``size_a`` images and the rest are
    deleted (all but one if ``hinge``); returns the database, the truth and the two groups."""
    database = folder / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    ids = sorted(truth.images)
    group_a, group_b = ids[:size_a], ids[size_a:]
    cross = list(itertools.product(group_a, group_b))
    delete_pairs(database, cross[1:] if hinge else cross)
    return database, truth, group_a, group_b


@pytest.mark.parametrize(
    ("stddev_px", "max_rotation_deg", "max_centre"), [(0.0, 0.01, 1e-3), (1.0, 0.2, 0.02)]
)
def test_global_mapping_recovers_synthetic_scene(tmp_path, stddev_px, max_rotation_deg, max_centre):
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=stddev_px)
    before = digest(database)
    models = global_mapping(database, tmp_path, tmp_path / "sparse")
    assert digest(database) == before
    assert list(models) == [0]
    written = pycolmap.Reconstruction(tmp_path / "sparse" / "0")
    assert written.num_reg_images() == truth.num_reg_images() == 12
    assert written.num_points3D() > 100
    rotation, centre = errors(written, truth)
    # The synthetic scene spans a few units: errors are relative to it.
    extent = np.ptp([im.projection_center() for im in truth.images.values()], axis=0).max()
    assert rotation.max() < max_rotation_deg
    assert centre.max() < max_centre * extent
    assert written.compute_mean_reprojection_error() < max(2 * stddev_px, 1e-3)


def test_camera_rig_frames_are_posed_by_one_image(tmp_path):
    # Two cameras on one rig: each frame gets its pose from its first image, the rig
    # calibration in the database places the other.
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 2, 6
    options.num_points3D = 150
    options.two_view_geometry_has_relative_pose = True
    with pycolmap.Database.open(tmp_path / "database.db") as database:
        truth = pycolmap.synthesize_dataset(options, database)
    reconstruction = run_mapper(tmp_path / "database.db", tmp_path).reconstructions[0]
    assert reconstruction.num_reg_frames() == 6 and reconstruction.num_reg_images() == 12
    rotation, centre = errors(reconstruction, truth)
    assert rotation.max() < 1e-3 and centre.max() < 1e-4


def test_report_and_sdr_locations(tmp_path):
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    result = run_mapper(database, tmp_path)
    report = result.report
    assert report.num_images == report.num_reg_images == 12
    assert report.num_verified_pairs == 66 and report.rigid_component_sizes == [12]
    assert report.certified is True and report.spectral_gap > 0.99
    assert report.left_out_images == []
    for stage in ("view_graph", "rotations", "lines", "rigidity", "locations", "triangulation",
                  "bundle_adjustment", "total"):
        assert report.timings_s[stage] >= 0
    assert report.to_dict()["models"][0]["num_reg_images"] == 12
    # The SDR centres alone (sign by cheirality, no bundle adjustment) are a similarity of the
    # truth: the sign is right, or the aligned error would be of the scene's size.
    names = sorted(result.sdr_locations)
    sdr = np.array([result.sdr_locations[name] for name in names])
    true = np.array([truth.find_image_with_name(name).projection_center() for name in names])
    sdr_c, true_c = sdr - sdr.mean(0), true - true.mean(0)
    u, s, vt = np.linalg.svd(true_c.T @ sdr_c)
    assert np.linalg.det(u @ vt) > 0  # a rotation aligns them: no reflection (sign) left
    scale = s.sum() / (sdr_c**2).sum()
    residual = np.linalg.norm(scale * sdr_c @ (u @ vt).T - true_c, axis=1)
    assert residual.max() < 0.05 * np.linalg.norm(true_c, axis=1).max()


def test_ls_baseline_in_place_of_sdr(tmp_path):
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    result = run_mapper(database, tmp_path, MapperOptions(locations=LocationOptions(method="ls")))
    assert result.report.models[0].location_method == "ls"
    rotation, centre = errors(result.reconstructions[0], truth)
    assert rotation.max() < 0.2 and centre.size == 12


def test_rotation_outlier_pairs_leave_the_averaging_but_their_matches_make_tracks(
        tmp_path, monkeypatch):
    # A pair can hold right matches under a wrong relative pose (dino: two views whose pairs
    # were all 8-40 deg off the truth were solved 12 cm off while only the rotation-inlier
    # pairs made tracks). Its matches make tracks as in COLMAP's mappers; its pose does not
    # enter the averaging or the positioning's pose graph.
    from colmap_sdr.pipeline import refinement_stage

    jobs = []

    def kept_job(*args, **kwargs):
        jobs.append(refinement_stage_job(*args, **kwargs))
        return jobs[-1]

    refinement_stage_job = refinement_stage.refinement_job
    monkeypatch.setattr(refinement_stage, "refinement_job", kept_job)
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    # Corrupt the stored relative rotation of four pairs by 40 degrees.
    corrupted = [(1, 5), (2, 9), (3, 7), (6, 11)]
    twist = pycolmap.Rotation3d(np.array([np.radians(40.0), 0.0, 0.0]))
    with pycolmap.Database.open(database) as db:
        for a, b in corrupted:
            geometry = db.read_two_view_geometry(a, b)
            pose = geometry.cam2_from_cam1
            geometry.cam2_from_cam1 = pycolmap.Rigid3d(twist * pose.rotation, pose.translation)
            db.update_two_view_geometry(a, b, geometry)
    options = MapperOptions(rotations=RotationOptions(
        outlier_rule="threshold", max_consistency_error_deg=5.0
    ))
    result = run_mapper(database, tmp_path, options)
    assert result.report.rotation_outlier_edges >= len(corrupted)
    assert result.report.num_reg_images == 12
    rotation, centre = errors(result.reconstructions[0], truth)
    assert rotation.max() < 0.2
    job = jobs[0]
    track_pairs = {tuple(p) for p in np.sort(job.image_ids[job.track_pairs], axis=1).tolist()}
    pose_pairs = {tuple(p) for p in np.sort(job.image_ids[job.pose_pairs], axis=1).tolist()}
    assert set(corrupted) <= track_pairs
    assert not set(corrupted) & pose_pairs


def test_disconnected_view_graph_gives_separate_models(tmp_path):
    database, truth, group_a, group_b = split_scene(tmp_path, 7, hinge=False)
    models = global_mapping(database, tmp_path, tmp_path / "sparse")
    assert sorted(models) == [0, 1]
    assert sorted(models[0].reg_image_ids()) == group_a
    assert sorted(models[1].reg_image_ids()) == group_b
    for index in (0, 1):
        assert (tmp_path / "sparse" / str(index) / "images.bin").is_file()
        rotation, _ = errors(models[index], truth)
        assert rotation.max() < 0.2


def test_global_mapping_takes_a_dict_of_options_as_map_database_does(tmp_path):
    database, truth, group_a, group_b = split_scene(tmp_path, 7, hinge=False)
    models = global_mapping(database, tmp_path, tmp_path / "sparse",
                            {"max_num_models": 1, "refinement": {"extract_colors": False}})
    assert list(models) == [0] and sorted(models[0].reg_image_ids()) == group_a
    # A bad key is one sentence before any work, and nothing is written.
    with pytest.raises(ValueError, match="unknown option ba_rounds"):
        global_mapping(database, tmp_path, tmp_path / "other", {"ba_rounds": 2})
    assert not (tmp_path / "other").exists()
    with pytest.raises(TypeError, match="expected MapperOptions, a dict"):
        global_mapping(database, tmp_path, tmp_path / "other", ["ba_refinements", 2])


def test_non_rigid_hinge_gives_models_and_reports_left_out_images(tmp_path):
    # One pair joins the groups: the graph is connected, but the two rigid bodies can scale
    # against each other about it (not parallel rigid). Without resection, two models.
    database, truth, group_a, group_b = split_scene(tmp_path, 9, hinge=True)
    alone = mapper_options(register_left_out=False)
    result = run_mapper(database, tmp_path, alone)
    assert result.report.rigid_component_sizes == [9, 3, 2]
    models = [sorted(r.reg_image_ids()) for r in result.reconstructions.values()]
    assert models == [group_a, group_b]

    result = run_mapper(database, tmp_path, mapper_options(min_num_images=4, register_left_out=False))
    assert list(result.reconstructions) == [0]
    names = {truth.image(k).name for k in group_b}
    assert {e["image_name"] for e in result.report.left_out_images} == names
    assert all("parallel rigid component of at least 4" in e["reason"]
               for e in result.report.left_out_images)

    with pytest.raises(ReconstructionError, match="parallel rigid component"):
        run_mapper(database, tmp_path, MapperOptions(min_num_images=10))


def test_a_hinged_group_joins_the_main_model_by_resection(tmp_path):
    # The same scene with resection (the default): the hinge pair's points register the
    # second group's cameras in the main model, and nothing is left out.
    database, truth, group_a, group_b = split_scene(tmp_path, 9, hinge=True)
    for options in (MapperOptions(), MapperOptions(min_num_images=4)):
        result = run_mapper(database, tmp_path, options)
        assert [sorted(r.reg_image_ids()) for r in result.reconstructions.values()] == [
            sorted(group_a + group_b)]
        assert result.report.left_out_images == []
        by = {e["image_name"]: e["posed_by"] for e in result.report.posed_images}
        assert {truth.image(k).name for k in group_b} == {n for n, h in by.items() if h == "resection"}
        rotation, centre = errors(result.reconstructions[0], truth)
        assert rotation.max() < 0.2 and centre.max() < 0.02


def test_too_few_images_or_pairs(tmp_path):
    database = tmp_path / "database.db"
    truth = synthesize(database, num_frames=5)
    ids = sorted(truth.images)
    # More images asked for than the database holds: the option is to blame, not the matcher.
    with pytest.raises(ValueError, match="min_num_images=6 but .*database.db holds 5 images"):
        run_mapper(database, tmp_path, MapperOptions(min_num_images=6))
    delete_pairs(database, [(ids[0], k) for k in ids[1:]])
    with pytest.raises(ReconstructionError, match="only 4 of 5 images have verified pairs"):
        run_mapper(database, tmp_path, MapperOptions(min_num_images=5))
    delete_pairs(database, itertools.combinations(ids[1:], 2))
    before = digest(database)
    with pytest.raises(ReconstructionError, match="no verified image pair"):
        global_mapping(database, tmp_path, tmp_path / "sparse")
    assert digest(database) == before and not (tmp_path / "sparse").exists()


def test_missing_inputs(tmp_path):
    with pytest.raises(FileNotFoundError, match="no COLMAP database"):
        run_mapper(tmp_path / "missing.db", tmp_path)
    synthesize(tmp_path / "database.db", num_frames=3)
    with pytest.raises(FileNotFoundError, match="image folder"):
        run_mapper(tmp_path / "database.db", tmp_path / "no_images")


def test_options_from_dict():
    options = MapperOptions.from_dict({
        "refinement": {"ba_refinements": 2, "triangulation": {"min_angle": 2.0}},
        "rotations": {"outlier_rule": "fraction", "outlier_fraction": 0.2},
        "lines": {"solver": "pca"},
        "locations": {"solver": "admm", "admm": {"max_iterations": 50}},
    })
    assert options.refinement.ba_refinements == 2
    assert options.rotations.outlier_rule == "fraction"
    assert options.lines.solver == "pca"
    assert options.locations.admm.max_iterations == 50
    assert options.refine_settings().triangulator_options().min_angle == 2.0
    assert MapperOptions.from_dict({}) == MapperOptions()
    with pytest.raises(ValueError, match="unknown option ba_rounds"):
        MapperOptions.from_dict({"ba_rounds": 2})
    # The refinement's keys of earlier releases, at the top level: a sentence naming the table.
    with pytest.raises(ValueError, match=r"option ba_refinements is now refinement.ba_refinements "
                                         r"\(key ba_refinements of the table \[refinement\]"):
        MapperOptions.from_dict({"ba_refinements": 2})
    with pytest.raises(ValueError, match=r"option triangulation is now refinement.triangulation"):
        MapperOptions.from_dict({"triangulation": {"min_angle": 2.0}})
    with pytest.raises(ValueError, match="unknown option locations.lowrank.tolerence"):
        MapperOptions.from_dict({"locations": {"lowrank": {"tolerence": 1.0}}})
    with pytest.raises(ValueError, match="outlier_rule"):
        MapperOptions.from_dict({"rotations": {"outlier_rule": "median"}})
    with pytest.raises(ValueError, match="triangulation"):
        mapper_options(triangulation={"min_angel": 2.0})
    with pytest.raises(ValueError, match="min_num_images"):
        MapperOptions(min_num_images=2)
    with pytest.raises(ValueError, match="ba_loss_function"):
        mapper_options(ba_loss_function="tukey")


def test_select_rigid_models_takes_disjoint_components():
    # Two tetrahedra (parallel rigid) sharing node 3, and a triangle hanging on one edge: the
    # shared node goes to the first model only.
    k4 = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    edges = np.array(k4 + [(a + 3, b + 3) for a, b in k4] + [(7, 8), (7, 9), (8, 9), (4, 8)])
    models, sizes = select_rigid_models(10, edges, min_size=3, max_models=5)
    assert [m.tolist() for m in models] == [[0, 1, 2, 3], [4, 5, 6], [7, 8, 9]]
    assert sizes[:2] == [4, 4]
    models, _ = select_rigid_models(10, edges, min_size=4, max_models=5)
    assert [m.tolist() for m in models] == [[0, 1, 2, 3]]


def test_orient_by_lines_fixes_the_sign(rng):
    truth = rng.normal(size=(6, 3))
    edges = np.array(list(itertools.combinations(range(6), 2)))
    directions = truth[edges[:, 0]] - truth[edges[:, 1]]
    np.testing.assert_array_equal(orient_by_lines(-truth, edges, directions), truth)
    np.testing.assert_array_equal(orient_by_lines(truth, edges, directions), truth)


# --- the stages alone ----------------------------------------------------------------------


def numerical_stages(database: Path, options: MapperOptions):
    """The view graph, rotation, line and rigidity stages of ``database``."""
    view_graph = view_graph_stage(database, options)
    rotations = rotation_stage(view_graph, options)
    lines = line_stage(view_graph, rotations, options)
    return view_graph, rotations, lines, rigidity_stage(lines, view_graph.num_nodes, options)


def true_rotations(truth: pycolmap.Reconstruction, image_ids) -> np.ndarray:
    return np.array([truth.image(int(k)).cam_from_world().rotation.matrix() for k in image_ids])


def test_rotation_stage_averages_each_connected_part_in_its_own_gauge(tmp_path):
    database, truth, group_a, group_b = split_scene(tmp_path, 7, hinge=False)
    view_graph = view_graph_stage(database, MapperOptions())
    rotations = rotation_stage(view_graph, MapperOptions())
    assert rotations.status is Status.SOLVED and rotations.in_large_part.all()
    assert rotations.kept_nodes.tolist() == list(range(12))
    assert rotations.inlier_edges.size + rotations.num_outlier_edges == view_graph.num_edges
    for group in (group_a, group_b):
        nodes = np.searchsorted(view_graph.image_ids, group)
        estimated, true = rotations.rotations[nodes], true_rotations(truth, group)
        assert aligned_rotation_errors_deg(estimated, true).max() < 0.2
    # A part smaller than min_num_images gets no rotations.
    rotations = rotation_stage(view_graph, MapperOptions(min_num_images=6))
    small = np.searchsorted(view_graph.image_ids, group_b)
    assert not rotations.in_large_part[small].any() and np.isnan(rotations.rotations[small]).all()
    assert np.intersect1d(rotations.kept_nodes, small).size == 0


def test_line_and_rigidity_stages_split_a_hinge(tmp_path):
    database, _, group_a, group_b = split_scene(tmp_path, 9, hinge=True)
    view_graph, rotations, lines, rigidity = numerical_stages(database, MapperOptions())
    assert lines.num_lines == rotations.inlier_edges.size
    assert lines.edges.shape == (lines.num_lines - lines.num_degenerate, 2)
    np.testing.assert_allclose(np.linalg.norm(lines.directions, axis=1), 1.0)
    assert rigidity.component_sizes == (9, 3, 2)
    assert [view_graph.image_ids[m].tolist() for m in rigidity.models] == [group_a, group_b]
    with pytest.raises(ReconstructionError, match="parallel rigid component"):
        rigidity_stage(lines, view_graph.num_nodes, MapperOptions(min_num_images=10))


def test_location_stage_leaves_out_unlocated_cameras_and_shrunken_models(tmp_path, monkeypatch):
    # Each model loses its first camera, as a failed patch of the distributed SDR would leave
    # it: the 9-camera model keeps 8, the 3-camera one drops below min_num_images and leaves.
    database, *_ = split_scene(tmp_path, 9, hinge=True)
    options = MapperOptions()
    view_graph, _, lines, rigidity = numerical_stages(database, options)
    solve = stages.locate_model

    def lose_first_camera(*args, **kwargs):
        result = solve(*args, **kwargs)
        locations = result.locations.copy()
        locations[0] = np.nan
        return dataclasses.replace(result, locations=locations)

    monkeypatch.setattr(stages, "locate_model", lose_first_camera)
    located = location_stage(view_graph, lines, rigidity, options)
    big, small = rigidity.models
    (model,) = located.models
    np.testing.assert_array_equal(model.nodes, big[1:])
    np.testing.assert_array_equal(model.unlocated, big[:1])
    too_few = "its model kept fewer than 3 cameras in the distributed SDR's patches"
    assert located.left_out == {
        int(big[0]): stages.OUTSIDE_PATCHES, int(small[0]): stages.OUTSIDE_PATCHES,
        int(small[1]): too_few, int(small[2]): too_few,
    }
    names = {view_graph.image_names[k] for k in [*big[1:], *small[1:]]}
    assert set(located.sdr_locations) == names


def test_refinement_stage_alone(tmp_path):
    database = tmp_path / "database.db"
    truth = synthesize(database, point2d_stddev_px=0.5)
    options = mapper_options(ba_refinements=1)
    view_graph, rotations, lines, rigidity = numerical_stages(database, options)
    located = location_stage(view_graph, lines, rigidity, options)
    refined = refinement_stage(database, tmp_path, view_graph, rotations, located, options)
    (model,) = refined.models
    assert model.model_index == 0 and refined.left_out == {}
    assert np.array_equal(model.located_nodes, located.models[0].nodes)
    assert model.reconstruction.num_reg_images() == 12
    rotation, _ = errors(model.reconstruction, truth)
    assert rotation.max() < 0.2


@pytest.mark.slow
def test_fountain_p11_end_to_end(tmp_path):
    from colmap_sdr.evaluation.datasets import load_strecha_ground_truth

    if not FOUNTAIN_DB.is_file():
        pytest.skip("data/fountain-P11/database.db is built by scripts/build_strecha_database.py")
    images = STRECHA / "fountain-P11" / "images"
    options = mapper_options(ba_refine_focal_length=False, ba_refine_extra_params=False)
    result = run_mapper(FOUNTAIN_DB, images, options)
    reconstruction = result.reconstructions[0]
    assert reconstruction.num_reg_images() == 11
    truth = load_strecha_ground_truth(STRECHA / "fountain-P11")
    names = sorted(truth)
    estimated = np.array(
        [reconstruction.find_image_with_name(n).projection_center() for n in names]
    )
    true = np.array([-rotation.T @ t for rotation, t in (truth[n] for n in names)])
    est_c, true_c = estimated - estimated.mean(0), true - true.mean(0)
    u, s, vt = np.linalg.svd(true_c.T @ est_c)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    scale = (s * np.diag(d)).sum() / (est_c**2).sum()
    residual = np.linalg.norm(scale * est_c @ (u @ d @ vt).T - true_c, axis=1)
    assert np.median(residual) < 0.01  # metres (measured 0.002)


@pytest.mark.parametrize("cameras_per_rig", [1, 2])
def test_a_rig_left_unsolved_as_a_rig_is_said(tmp_path, cameras_per_rig):
    # With rigs.use_rigs off each image of a stereo database is posed on its own, and the
    # model is not metric: the report says so, and says nothing for one camera per frame.
    database = tmp_path / "database.db"
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig = 1, cameras_per_rig
    options.num_frames_per_rig = 12 // cameras_per_rig
    options.num_points3D = 200
    options.two_view_geometry_has_relative_pose = True
    with pycolmap.Database.open(database) as opened:
        pycolmap.synthesize_dataset(options, opened)
    result = run_mapper(database, tmp_path, mapper_options(
        extract_colors=False, rigs=RigLocationOptions(use_rigs=False)))
    rig = [w for w in result.report.warnings if "leaves unsolved as a rig" in w]
    assert result.report.num_reg_images == 12
    assert rig == ([] if cameras_per_rig == 1 else
                   [w for w in result.report.warnings if "a rig of 2 cameras" in w])
    assert len(rig) == (cameras_per_rig > 1)
