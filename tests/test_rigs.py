"""Multi-camera rigs: frames as the unknowns of the rotations and the locations (issue 28).

Numerical pieces against exact truth (noise-free rigs), the frame relaxation's optimum against
Clarabel, and the mapper on pycolmap's synthetic rig databases: metric without alignment, the
calibration kept, unknown sensor poses estimated.
"""

from __future__ import annotations

import dataclasses

import clarabel
import numpy as np
import pycolmap
import pytest
import scipy.sparse as sp

from colmap_sdr.core.conic import solve_linear_conic
from colmap_sdr.core.rigs import RigLayout
from colmap_sdr.core.so3 import project_to_so3, rotation_angles_deg
from colmap_sdr.core.status import Status
from colmap_sdr.evaluation.evaluate import evaluate_reconstruction
from colmap_sdr.evaluation.poses import CameraPoses
from colmap_sdr.locations.distributed import DistributedOptions
from colmap_sdr.locations.rig_frames import RigLocationOptions, _system, locate_frames
from colmap_sdr.motion.rig_rotations import (
    estimate_sensor_rotations,
    frame_edges,
    image_rotations,
)
from colmap_sdr.pipeline.mapper import run_mapper

from helpers import delete_pairs, mapper_options


def _random_rotations(rng: np.random.Generator, k: int) -> np.ndarray:
    return project_to_so3(rng.normal(size=(k, 3, 3)))


def _rig_scene(rng: np.random.Generator, num_frames: int, num_sensors: int,
               offset_scale: float = 0.3):
    """A noise-free rig: layout, frame rotations and centres, image rotations and centres."""
    sensor_rotations = np.concatenate([np.eye(3)[None], _random_rotations(rng, num_sensors - 1)])
    sensor_centres = np.concatenate([np.zeros((1, 3)),
                                     offset_scale * rng.normal(size=(num_sensors - 1, 3))])
    frames = np.repeat(np.arange(num_frames), num_sensors)
    sensors = np.tile(np.arange(num_sensors), num_frames)
    layout = RigLayout(frames=frames, sensor_rotations=sensor_rotations[sensors],
                       sensor_centres=sensor_centres[sensors],
                       known=np.ones(frames.size, dtype=bool), sensor_ids=sensors + 1)
    frame_rotations = _random_rotations(rng, num_frames)
    frame_centres = 3.0 * rng.normal(size=(num_frames, 3))
    rotations = image_rotations(layout, frame_rotations)
    centres = frame_centres[frames] + layout.offsets(rotations)
    return layout, frame_rotations, frame_centres, rotations, centres


def _all_pairs(n: int) -> np.ndarray:
    return np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.int64)


def test_image_centres_are_the_frame_centre_plus_the_rotated_offset():
    rng = np.random.default_rng(0)
    layout, frame_rotations, frame_centres, rotations, centres = _rig_scene(rng, 4, 3)
    # The camera's own pose: cam_from_world = sensor_from_rig * rig_from_world.
    for k in range(layout.frames.size):
        rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(frame_rotations[layout.frames[k]]),
                                          -frame_rotations[layout.frames[k]]
                                          @ frame_centres[layout.frames[k]])
        rotation = layout.sensor_rotations[k]
        sensor_from_rig = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation),
                                           -rotation @ layout.sensor_centres[k])
        cam_from_world = sensor_from_rig * rig_from_world
        np.testing.assert_allclose(cam_from_world.rotation.matrix(), rotations[k], atol=1e-12)
        np.testing.assert_allclose(-cam_from_world.rotation.matrix().T
                                   @ cam_from_world.translation, centres[k], atol=1e-12)


def test_frame_edges_read_the_frames_relative_rotation_from_every_pair():
    rng = np.random.default_rng(1)
    layout, frame_rotations, _, rotations, _ = _rig_scene(rng, 5, 2)
    edges = _all_pairs(layout.frames.size)
    relative = np.einsum("mab,mcb->mac", rotations[edges[:, 1]], rotations[edges[:, 0]])
    # One reading of the first frame pair is wrong by 40 degrees: the robust mean leaves it.
    wrong = np.flatnonzero((layout.frames[edges[:, 0]] == 0) & (layout.frames[edges[:, 1]] == 1))
    turn = project_to_so3(np.eye(3) + np.radians(40) * np.array([[0, -1, 0], [1, 0, 0],
                                                                 [0, 0, 0.0]]))
    relative[wrong[0]] = turn @ relative[wrong[0]]
    result = frame_edges(layout, edges, relative, np.full(edges.shape[0], 100))
    assert result.edges.shape == (10, 2)
    truth = np.einsum("mab,mcb->mac", frame_rotations[result.edges[:, 1]],
                      frame_rotations[result.edges[:, 0]])
    assert rotation_angles_deg(result.relative_rotations, truth).max() < 1e-6
    within = layout.frames[edges[:, 0]] == layout.frames[edges[:, 1]]
    assert np.all(result.edge_of[within] == -1) and np.all(result.edge_of[~within] >= 0)


def test_unknown_sensor_rotations_are_read_from_the_images():
    rng = np.random.default_rng(2)
    layout, _, _, rotations, _ = _rig_scene(rng, 6, 3)
    unknown = dataclasses.replace(layout, known=layout.sensor_ids == 1,
                                  sensor_rotations=np.where((layout.sensor_ids == 1)[:, None, None],
                                                            layout.sensor_rotations, np.eye(3)))
    # The images' rotations in another gauge (a global rotation G on the right).
    gauge = _random_rotations(rng, 1)[0]
    estimated = estimate_sensor_rotations(unknown, rotations @ gauge)
    assert rotation_angles_deg(estimated, layout.sensor_rotations).max() < 1e-6


def _lines(layout, rotations, centres, edges):
    frames = layout.frames[edges]
    edges = edges[frames[:, 0] != frames[:, 1]]
    directions = centres[edges[:, 0]] - centres[edges[:, 1]]
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    offsets = layout.offsets(rotations)
    deltas = offsets[edges[:, 0]] - offsets[edges[:, 1]]
    return layout.frames[edges], directions, deltas


@pytest.mark.parametrize("num_sensors", [2, 6])
def test_frame_centres_are_recovered_exactly_and_metric(num_sensors):
    # Exact lines: the relaxation's minimiser is the truth (zero cost), scale included: no
    # similarity is needed.
    rng = np.random.default_rng(3)
    layout, _, frame_centres, rotations, centres = _rig_scene(rng, 8, num_sensors)
    pairs, directions, deltas = _lines(layout, rotations, centres,
                                       _all_pairs(layout.frames.size))
    signs = rng.choice([-1.0, 1.0], size=(directions.shape[0], 1))  # lines have no sign
    result = locate_frames(8, pairs, signs * directions, deltas, RigLocationOptions(),
                           start=frame_centres)
    assert result.status is Status.SOLVED
    np.testing.assert_allclose(result.centres, frame_centres, atol=1e-8)


def test_co_located_sensors_leave_the_scale_free():
    rng = np.random.default_rng(4)
    layout, _, _, rotations, centres = _rig_scene(rng, 6, 3, offset_scale=0.0)
    pairs, directions, deltas = _lines(layout, rotations, centres,
                                       _all_pairs(layout.frames.size))
    result = locate_frames(6, pairs, directions, deltas, RigLocationOptions())
    assert result.status is Status.NUMERICAL_ERROR
    assert "undetermined" in result.message and np.isnan(result.centres).all()


def test_one_solve_is_the_optimum_of_the_lifted_relaxation_clarabel():
    # The SDP of the module docstring, solved by Clarabel's interior point on a small noisy
    # stereo rig, against one weighted least-squares solve (unit weights): its optimum has
    # rank one and is that solution.
    rng = np.random.default_rng(5)
    layout, _, _, rotations, centres = _rig_scene(rng, 4, 2)
    pairs, directions, deltas = _lines(layout, rotations, centres,
                                       _all_pairs(layout.frames.size))
    directions = directions + 0.02 * rng.normal(size=directions.shape)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    options = RigLocationOptions(max_iterations=1, robust=False, line_stddev_deg=1.0)
    ours = locate_frames(4, pairs, directions, deltas, options)
    anchor = int(np.argmax(np.bincount(pairs.ravel(), minlength=4)))
    weights = np.full(pairs.shape[0], 1.0 / np.radians(1.0) ** 2)
    matrix, rhs = _system(4, pairs, directions, deltas, weights)
    q = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    constant = float(np.einsum("m,ma,mab,mb->", weights, deltas, q, deltas))
    size = 13
    cost = np.zeros((size, size))
    cost[:12, :12] = matrix.toarray()
    cost[:12, 12] = cost[12, :12] = -rhs
    cost[12, 12] = constant
    lower_rows, lower_cols = np.tril_indices(size)
    rows, cols = lower_cols, lower_rows  # Clarabel's upper triangle, column-major
    scale = np.where(rows == cols, 1.0, np.sqrt(2.0))
    index = {(r, c): k for k, (r, c) in enumerate(zip(rows, cols))}
    nvar = rows.size
    # X_{13,13} = 1 and the anchor held at the origin: its diagonal of X zero (with X PSD,
    # its rows and columns too).
    equalities = [(index[(12, 12)], 1.0, 1.0)] + [
        (index[(3 * anchor + k, 3 * anchor + k)], 1.0, 0.0) for k in range(3)]
    a_eq = sp.csc_matrix(([e[1] for e in equalities], (range(4), [e[0] for e in equalities])),
                         shape=(4, nvar))
    solution = solve_linear_conic(
        cost[rows, cols] * scale,
        sp.vstack([a_eq, -sp.identity(nvar, format="csc")], format="csc"),
        np.concatenate([[e[2] for e in equalities], np.zeros(nvar)]),
        [clarabel.ZeroConeT(4), clarabel.PSDTriangleConeT(size)], 1e-10)
    x = np.asarray(solution.x) / scale
    lifted = np.zeros((size, size))
    lifted[rows, cols] = x
    lifted[cols, rows] = x
    eigenvalues = np.linalg.eigvalsh(lifted)
    assert eigenvalues[-2] < 1e-6 * eigenvalues[-1]  # rank one: the relaxation is tight
    np.testing.assert_allclose(lifted[:12, 12].reshape(4, 3), ours.centres, atol=1e-5)
    ours_cost = np.concatenate([ours.centres.ravel(), [1.0]])
    assert float(solution.obj_val) == pytest.approx(ours_cost @ cost @ ours_cost, rel=1e-6)


# ------------------------------------------------------------------------------------------
# the mapper on pycolmap's synthetic rig databases


def _rig_database(path, cameras_per_rig: int, num_frames: int, *, known: bool = True,
                  offset_stddev: float = 0.3, point2d_stddev_px: float = 0.5,
                  prior_stddev_m: float | None = None):
    """pycolmap's synthetic database of one rig (300 points, focal priors, relative poses),
    its keypoints noisy by ``point2d_stddev_px`` (0: exact), position priors of
    ``prior_stddev_m`` noise when given, every non-reference sensor pose left unknown unless
    ``known``; returns the truth."""
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig = 1, cameras_per_rig
    options.num_frames_per_rig = num_frames
    options.num_points3D = 300
    options.camera_has_prior_focal_length = True
    options.two_view_geometry_has_relative_pose = True
    options.sensor_from_rig_translation_stddev = offset_stddev
    options.prior_position = prior_stddev_m is not None
    with pycolmap.Database.open(path) as database:
        truth = pycolmap.synthesize_dataset(options, database)
        if point2d_stddev_px or prior_stddev_m is not None:
            noise = pycolmap.SyntheticNoiseOptions()
            noise.point2D_stddev = point2d_stddev_px
            if prior_stddev_m is not None:
                noise.prior_position_stddev = prior_stddev_m
            pycolmap.synthesize_noise(noise, truth, database)
        if not known:
            rig = database.read_all_rigs()[0]
            for sensor in list(rig.non_ref_sensors):
                rig.reset_sensor_from_rig(sensor)
            database.update_rig(rig)
    return truth


def _sensor_centres(reconstruction) -> dict[int, np.ndarray]:
    out = {}
    for rig in reconstruction.rigs.values():
        for sensor, pose in rig.non_ref_sensors.items():
            out[sensor.id] = -pose.rotation.matrix().T @ pose.translation
    return out


def _assert_calibration_recovered(model, truth) -> None:
    """Every sensor's pose in the rig within 0.5 deg of the truth's, its centre within 3 % of
    its baseline after the similarity's scale (an estimated calibration is not metric)."""
    errors = evaluate_reconstruction(model, CameraPoses.from_reconstruction(truth))
    output, expected = _sensor_centres(model), _sensor_centres(truth)
    for rig in truth.rigs.values():
        for sensor, pose in rig.non_ref_sensors.items():
            found = model.rigs[rig.rig_id].sensor_from_rig(sensor)
            assert rotation_angles_deg(found.rotation.matrix()[None],
                                       pose.rotation.matrix()[None])[0] < 0.5
            moved = np.linalg.norm(errors.similarity.scale * output[sensor.id]
                                   - expected[sensor.id])
            assert moved < 0.03 * np.linalg.norm(expected[sensor.id])


@pytest.mark.parametrize("cameras_per_rig", [2, 3])
def test_a_rig_database_gives_a_metric_model_with_its_calibration_held(tmp_path,
                                                                        cameras_per_rig):
    database = tmp_path / "database.db"
    truth = _rig_database(database, cameras_per_rig, 24 // cameras_per_rig)
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 24 and result.report.num_models == 1
    errors = evaluate_reconstruction(model, CameraPoses.from_reconstruction(truth))
    assert errors.similarity.scale == pytest.approx(1.0, abs=0.01)  # metric (measured 1e-4)
    assert np.median(errors.centre_errors_m) < 0.01
    output, expected = _sensor_centres(model), _sensor_centres(truth)
    assert output.keys() == expected.keys()
    for sensor, centre in expected.items():
        np.testing.assert_allclose(output[sensor], centre, atol=1e-9)  # held as calibrated
    rigs = result.report.models[0].rigs
    assert rigs["calibration"] == "database, held" and rigs["metric"]
    assert rigs["num_sensors"] == cameras_per_rig and rigs["num_frames"] == 24 // cameras_per_rig
    assert not [w for w in result.report.warnings if "metric" in w or "rig" in w]


def test_unknown_sensor_poses_are_estimated_and_refined(tmp_path):
    database = tmp_path / "database.db"
    truth = _rig_database(database, 3, 10, known=False)
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 30
    _assert_calibration_recovered(model, truth)
    rigs = result.report.models[0].rigs
    assert rigs["calibration"] == "estimated, refined" and not rigs["metric"]
    assert [w for w in result.report.warnings if "not metric" in w]


def test_the_rig_path_leaves_a_database_without_rigs_as_it_was(tmp_path):
    # One sensor per frame: use_rigs on (the default) or off gives the same cameras, bit for
    # bit (one thread: Ceres sums in order).
    database = tmp_path / "database.db"
    truth = _rig_database(database, 1, 10)
    models = [run_mapper(database, tmp_path, mapper_options(
        extract_colors=False, num_threads=1, rigs=RigLocationOptions(use_rigs=use)))
        .reconstructions[0] for use in (True, False)]
    assert models[0].num_reg_images() == truth.num_reg_images()
    for image_id, image in models[0].images.items():
        other = models[1].image(image_id)
        assert image.has_pose == other.has_pose
        if image.has_pose:
            assert np.array_equal(image.cam_from_world().matrix(), other.cam_from_world().matrix())


@pytest.mark.parametrize("known", [True, False])
def test_a_frame_without_pairs_is_left_out_and_the_rest_solved(tmp_path, known):
    # The model then holds fewer images than the view graph: the frames' offsets and the
    # estimated calibration are read for its own images only.
    database = tmp_path / "database.db"
    truth = _rig_database(database, 2, 12, known=known)
    first = [image.image_id for image in truth.images.values() if image.frame_id == 1]
    others = [image.image_id for image in truth.images.values() if image.frame_id != 1]
    delete_pairs(database, [(a, b) for a in first for b in others + first if a != b])
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False,
                                                           register_left_out=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 22
    assert not any(model.image(i).has_pose for i in first if model.exists_image(i))
    errors = evaluate_reconstruction(model, CameraPoses.from_reconstruction(truth))
    assert np.median(errors.centre_errors_m) < 0.01
    if known:
        assert errors.similarity.scale == pytest.approx(1.0, abs=0.01)
    (rig,) = truth.rigs.values()
    for sensor, pose in rig.non_ref_sensors.items():
        found = model.rigs[rig.rig_id].sensor_from_rig(sensor)
        assert rotation_angles_deg(found.rotation.matrix()[None],
                                   pose.rotation.matrix()[None])[0] < 0.5


def test_a_frame_the_global_stages_leave_out_is_resected_whole(tmp_path):
    # The last frame keeps one verified pair (its left image with the first frame's): a frame
    # of degree one is in no parallel rigid component, so resection registers it, both its
    # images with the rig's calibration (pycolmap's generalized absolute pose).
    database = tmp_path / "database.db"
    truth = _rig_database(database, 2, 10)
    frames = {}
    for image in truth.images.values():
        frames.setdefault(image.frame_id, []).append(image)
    last = [image.image_id for image in sorted(frames[max(frames)], key=lambda i: i.camera_id)]
    first = min(image.image_id for image in frames[min(frames)] if image.camera_id == 1)
    others = [i for i in truth.images if i not in last]
    delete_pairs(database, [(a, b) for a in last for b in others + last
                            if a != b and (a, b) != (last[0], first)])
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 20 and result.report.left_out_images == []
    posed = {e["image_name"]: e["posed_by"] for e in result.report.posed_images}
    assert [posed[truth.image(i).name] for i in last] == ["resection", "resection"]
    errors = evaluate_reconstruction(model, CameraPoses.from_reconstruction(truth))
    assert errors.similarity.scale == pytest.approx(1.0, abs=0.01)
    assert np.max(errors.centre_errors_m) < 0.05


def test_a_rig_with_position_priors_is_metric_in_the_priors_frame(tmp_path):
    # The priors (5 cm noise) and the rig's offsets both fix the scale: the model stays in the
    # priors' frame, and the calibration moves only by the priors' alignment.
    database = tmp_path / "database.db"
    truth = _rig_database(database, 2, 15, prior_stddev_m=0.05)
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 30 and result.report.models[0].priors["used"]
    # In the priors' frame without any alignment (measured 0.018 m).
    unaligned = [np.linalg.norm(model.image(i).projection_center()
                                - truth.image(i).projection_center())
                 for i in model.reg_image_ids()]
    assert np.median(unaligned) < 0.05
    output, expected = _sensor_centres(model), _sensor_centres(truth)
    for sensor, centre in expected.items():
        assert np.linalg.norm(output[sensor]) == pytest.approx(np.linalg.norm(centre), rel=0.01)


def test_co_located_sensors_give_a_model_that_is_said_not_metric(tmp_path):
    # A ring of cameras sharing one centre (a 360 rig): the offsets fix no scale, so the frames
    # are located as images are without rigs; the sensors' known rotations are held.
    database = tmp_path / "database.db"
    truth = _rig_database(database, 3, 8, offset_stddev=0.0, point2d_stddev_px=0.0)
    result = run_mapper(database, tmp_path, mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 24
    rigs = result.report.models[0].rigs
    assert rigs["calibration"] == "database, held" and not rigs["metric"]
    assert [w for w in result.report.warnings if "fix no scale" in w]
    (rig,) = truth.rigs.values()
    for sensor, pose in rig.non_ref_sensors.items():
        found = model.rigs[rig.rig_id].sensor_from_rig(sensor)
        assert rotation_angles_deg(found.rotation.matrix()[None],
                                   pose.rotation.matrix()[None])[0] < 1e-9
    errors = evaluate_reconstruction(model, CameraPoses.from_reconstruction(truth))
    assert np.median(errors.centre_errors_m) < 0.01


def test_a_sensor_pose_of_nan_in_the_database_is_taken_as_unknown(tmp_path):
    # COLMAP marks a pose to estimate by a NaN translation: the layout reads it unknown.
    from colmap_sdr.colmap.database import read_view_graph

    database = tmp_path / "database.db"
    _rig_database(database, 2, 6)
    with pycolmap.Database.open(database) as opened:
        rig = opened.read_all_rigs()[0]
        (sensor,) = list(rig.non_ref_sensors)
        pose = rig.sensor_from_rig(sensor)
        rig.set_sensor_from_rig(sensor, pycolmap.Rigid3d(pose.rotation,
                                                         np.array([np.nan, 0.0, 0.0])))
        opened.update_rig(rig)
    layout = read_view_graph(database).rig
    assert layout.has_rigs and layout.num_frames == 6
    assert not layout.known[layout.sensor_ids == sensor.id].any()
    assert layout.known[layout.sensor_ids != sensor.id].all()


def test_priors_belong_to_frames_in_the_location_solve(tmp_path):
    # The prior stage's centres of a rig model, solved again per frame with the priors: each
    # image stands at its frame's centre plus its sensor's offset, in the priors' frame.
    from colmap_sdr.colmap.pose_priors import read_position_priors
    from colmap_sdr.pipeline.mapper import line_stage, view_graph_stage
    from colmap_sdr.pipeline.options import MapperOptions
    from colmap_sdr.pipeline.prior_stage import prior_stage
    from colmap_sdr.pipeline.rig_stages import (rig_location_stage, rig_prior_stage,
                                                rig_rigidity_stage, rig_rotation_stage)

    database = tmp_path / "database.db"
    truth = _rig_database(database, 3, 10, prior_stddev_m=0.05)
    mapper = MapperOptions()
    graph = view_graph_stage(database, mapper)
    rotations = rig_rotation_stage(graph, mapper)
    lines = line_stage(graph, rotations, mapper)
    rigidity = rig_rigidity_stage(lines, graph, rotations, mapper)
    located = rig_location_stage(graph, lines, rigidity, rotations, mapper)
    priors = read_position_priors(database)
    images = prior_stage(located, lines, graph, priors, mapper)
    framed = rig_prior_stage(images, lines, rotations, mapper)
    (model,), (before,) = framed.models, images.models
    layout = rotations.rig
    offsets = layout.offsets(rotations.rotations)[model.nodes] @ model.frame_rotation.T
    frame_centres = model.centres - offsets
    for frame in np.unique(layout.frames[model.nodes]):
        members = layout.frames[model.nodes] == frame
        assert np.ptp(frame_centres[members], axis=0).max() < 1e-9  # one centre per frame
    spread = [np.ptp((before.centres - offsets)[layout.frames[model.nodes] == f], axis=0).max()
              for f in np.unique(layout.frames[model.nodes])]
    assert max(spread) > 1e-6  # the image-by-image solve was not one rig
    # In the priors' frame: the truth's centres (the priors are of them, 5 cm noise).
    true = np.array([truth.image(int(graph.image_ids[n])).projection_center()
                     for n in model.nodes])
    assert np.median(np.linalg.norm(model.centres - true, axis=1)) < 0.05
    assert np.nanmedian(model.priors.residuals_m) < 0.15


def test_an_unknown_calibration_of_a_large_model_is_read_from_a_patch_of_frames(tmp_path,
                                                                                caplog):
    # Above max_patch_size the calibration is read from whole frames of one SDR, and every
    # frame is then solved together: no distributed SDR splits a frame's images.
    database = tmp_path / "database.db"
    truth = _rig_database(database, 3, 12, known=False)
    with caplog.at_level("INFO", logger="colmap_sdr.pipeline.stages"):
        result = run_mapper(database, tmp_path, mapper_options(
            extract_colors=False, distributed=DistributedOptions(max_patch_size=15)))
    assert not [r for r in caplog.records if "distributed SDR" in r.getMessage()]
    model = result.reconstructions[0]
    assert model.num_reg_images() == 36
    report = result.report.models[0]
    assert report.location_method == "rig" and report.num_patches == 0
    _assert_calibration_recovered(model, truth)
