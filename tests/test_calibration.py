"""Focal lengths of cameras without a prior, calibrated from the view graph before the mapper
reads it (issue 12, deliverable 4; colmap_sdr/colmap/calibration.py)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from colmap_sdr.colmap import calibration as calibration_module
from colmap_sdr.colmap.calibration import calibrated_database, cameras_without_focal_prior
from colmap_sdr.evaluation.alignment import align_similarity
from colmap_sdr.pipeline.mapper import run_mapper
from colmap_sdr.pipeline.options import MapperOptions

from helpers import cut_keypoints, digest, errors, mapper_options

WIDTH, HEIGHT = 1024, 768
GUESS_PX = 1.2 * max(WIDTH, HEIGHT)  # COLMAP's focal length without a prior: 1228.8 px
TRUE_FOCAL_PX = 1.3 * GUESS_PX  # the truth differs from the guess by 30 %
NUM_FRAMES = 10


def synthesize_unknown_focal(path: Path, *, prior: bool = False, tilt_deg: float = 8.0,
                             noise_px: float = 0.5, seed: int = 0,
                             guess_px: float = GUESS_PX) -> pycolmap.Reconstruction:
    """A scene seen by one SIMPLE_RADIAL camera of focal TRUE_FOCAL_PX whose database holds
    COLMAP's guess ``guess_px`` instead (without a prior unless ``prior``), and two-view geometries
    verified with that guess, as an extraction without EXIF leaves them.

    pycolmap's synthetic cameras all look at the scene's centre, where their optical axes
    meet: the focal length is then invisible in F. Each camera is turned about its centre by
    a random ``tilt_deg`` and the keypoints are projected again, so that it is not.
    """
    pycolmap.set_random_seed(seed)
    rng = np.random.default_rng(seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = NUM_FRAMES
    options.num_points3D = 150
    options.inlier_match_ratio = 0.8
    options.camera_width, options.camera_height = WIDTH, HEIGHT
    options.camera_params = [TRUE_FOCAL_PX, WIDTH / 2, HEIGHT / 2, 0.0]
    options.camera_has_prior_focal_length = prior
    with pycolmap.Database.open(path) as database:
        truth = pycolmap.synthesize_dataset(options, database)
        camera = next(iter(truth.cameras.values()))
        for frame in truth.frames.values():
            turn = Rotation.from_rotvec(
                rng.normal(size=3) * np.deg2rad(tilt_deg) / np.sqrt(3)).as_matrix()
            pose = frame.rig_from_world
            frame.rig_from_world = pycolmap.Rigid3d(
                pycolmap.Rotation3d(turn) * pose.rotation, turn @ pose.translation)
        for image in truth.images.values():
            keypoints = np.array(database.read_keypoints(image.image_id), dtype=np.float64)
            cam_from_world = image.cam_from_world()
            for k, point2D in enumerate(image.points2D):
                if point2D.has_point3D():
                    xyz = truth.points3D[point2D.point3D_id].xyz
                    xy = camera.img_from_cam(cam_from_world * xyz) + rng.normal(scale=noise_px,
                                                                                size=2)
                    point2D.xy = xy
                    keypoints[k, :2] = xy
            database.update_keypoints(image.image_id, keypoints.astype(np.float32))
        guess = database.read_camera(camera.camera_id)
        guess.focal_length = guess_px
        database.update_camera(guess)
        verification = pycolmap.TwoViewGeometryOptions()
        verification.compute_relative_pose = True
        verification.ransac.random_seed = seed
        points = {image.image_id: np.asarray(database.read_keypoints(image.image_id),
                                             dtype=np.float64)[:, :2]
                  for image in database.read_all_images()}
        for pair_id, matches in zip(*database.read_all_matches()):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            geometry = pycolmap.estimate_two_view_geometry(
                guess, points[a], guess, points[b], matches, verification)
            database.update_two_view_geometry(a, b, geometry)
    return truth


@pytest.fixture(scope="module")
def unknown_focal(tmp_path_factory) -> tuple[Path, pycolmap.Reconstruction]:
    path = tmp_path_factory.mktemp("unknown_focal") / "database.db"
    return path, synthesize_unknown_focal(path)


@pytest.fixture(scope="module")
def runs(unknown_focal, tmp_path_factory):
    """The mapper with and without calibration, and the database's hash around both."""
    path, _ = unknown_focal
    images = tmp_path_factory.mktemp("images")
    before = digest(path)
    calibrated = run_mapper(path, images, mapper_options(extract_colors=False))
    guessed = run_mapper(path, images, mapper_options(extract_colors=False,
                                                     calibrate_unknown_focal=False))
    return calibrated, guessed, before, digest(path)


def test_the_synthetic_database_has_no_focal_prior_and_the_guess(unknown_focal):
    path, truth = unknown_focal
    assert cameras_without_focal_prior(path) == [1]
    with pycolmap.Database.open(path) as database:
        (camera,) = database.read_all_cameras()
        _, geometries = database.read_two_view_geometries()
    assert camera.focal_length == pytest.approx(GUESS_PX)
    assert {g.config for g in geometries} == {pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED}
    assert truth.cameras[1].focal_length == pytest.approx(TRUE_FOCAL_PX)


def test_calibration_estimates_the_focal_on_a_copy(unknown_focal, caplog):
    path, _ = unknown_focal
    before = digest(path)
    with caplog.at_level(logging.INFO, logger="colmap_sdr.colmap.calibration"):
        with calibrated_database(path) as calibration:
            copy = calibration.database_path
            assert copy != path and copy.is_file()
            with pycolmap.Database.open(copy) as database:
                (camera,) = database.read_all_cameras()
                _, geometries = database.read_two_view_geometries()
    assert not copy.exists()
    assert digest(path) == before
    assert calibration.outcome == "calibrated"
    (entry,) = calibration.cameras
    assert entry["focal_before_px"] == pytest.approx(GUESS_PX)
    assert entry["focal_after_px"] == pytest.approx(TRUE_FOCAL_PX, rel=0.03)
    assert camera.focal_length == pytest.approx(entry["focal_after_px"])
    assert calibration.num_pairs == len(geometries) == NUM_FRAMES * (NUM_FRAMES - 1) // 2
    assert calibration.num_pairs_upgraded >= 0.9 * calibration.num_pairs
    assert "camera 1 focal 1228.8 ->" in caplog.text


def sdr_centre_error(result, truth: pycolmap.Reconstruction) -> float:
    """Median distance of the location stage's centres to the true ones, after a similarity."""
    names = sorted(result.sdr_locations)
    source = np.array([result.sdr_locations[name] for name in names])
    target = np.array([truth.find_image_with_name(name).projection_center() for name in names])
    aligned = align_similarity(source, target).apply(source)
    return float(np.median(np.linalg.norm(aligned - target, axis=1)))


def test_the_mapper_maps_from_the_calibrated_copy(unknown_focal, runs):
    _, truth = unknown_focal
    calibrated, guessed, before, after = runs
    assert after == before, "the mapper wrote the input database"
    rotation, centre = errors(calibrated.reconstructions[0], truth)
    rotation_guessed, _ = errors(guessed.reconstructions[0], truth)
    report = calibrated.report.focal_calibration
    assert report["outcome"] == "calibrated" and report["status"] == "SOLVED"
    assert report["cameras"][0]["focal_after_px"] == pytest.approx(TRUE_FOCAL_PX, rel=0.03)
    assert "focal_calibration" in calibrated.report.timings_s
    assert guessed.report.focal_calibration["outcome"] == "disabled"
    # The calibrated run's rays are right before any bundle adjustment: its SDR centres are
    # much closer to the truth than the guess's (bundle adjustment, refining the focal length,
    # brings the guessed run to the truth as well). Measured: 0.006 against 0.10.
    assert sdr_centre_error(calibrated, truth) < 0.5 * sdr_centre_error(guessed, truth)
    assert np.median(rotation) < 1.2 * np.median(rotation_guessed)
    assert np.max(rotation) < 0.5, rotation
    # Bundle adjustment ends at the true focal length from the calibrated start.
    focal = calibrated.reconstructions[0].cameras[1].focal_length
    assert focal == pytest.approx(TRUE_FOCAL_PX, rel=0.01)


def test_a_database_with_focal_priors_is_not_calibrated(tmp_path):
    path = tmp_path / "database.db"
    synthesize_unknown_focal(path, prior=True)
    assert cameras_without_focal_prior(path) == []
    with calibrated_database(path) as calibration:
        assert calibration.database_path == path
    assert calibration.outcome == "not needed" and calibration.cameras == []
    result = run_mapper(path, tmp_path, mapper_options(extract_colors=False, ba_refinements=1))
    assert result.report.focal_calibration["outcome"] == "not needed"
    assert "focal_calibration" not in result.report.timings_s


def test_a_guess_the_pairs_confirm_is_mapped_without_reverifying(tmp_path, monkeypatch):
    # The database's focal length (no prior) is the true one: the estimate agrees within 2 %,
    # and the pairs are not verified again (pycolmap's re-verification is one RANSAC per pair).
    path = tmp_path / "database.db"
    synthesize_unknown_focal(path, guess_px=TRUE_FOCAL_PX)
    before = digest(path)
    passes = []
    real = calibration_module._run_calibration
    monkeypatch.setattr(calibration_module, "_run_calibration",
                        lambda *a, **k: passes.append(k["reestimate"]) or real(*a, **k))
    with calibrated_database(path) as calibration:
        assert calibration.database_path == path
    assert calibration.outcome == "confirmed" and passes == [False]
    (entry,) = calibration.cameras
    assert entry["focal_after_px"] == pytest.approx(TRUE_FOCAL_PX, rel=0.02)
    assert digest(path) == before
    # A guess 30 % off is re-verified: two passes.
    passes.clear()
    other = tmp_path / "guessed.db"
    synthesize_unknown_focal(other)
    with calibrated_database(other) as calibration:
        pass
    assert calibration.outcome == "calibrated" and passes == [False, True]


def test_a_focal_length_the_pairs_do_not_see_is_not_used(tmp_path, caplog):
    # Untilted, every optical axis passes through the scene's centre: F is the same for any
    # focal length, and pycolmap's estimate is whatever its optimiser stopped at.
    path = tmp_path / "database.db"
    synthesize_unknown_focal(path, tilt_deg=0.0)
    before = digest(path)
    with caplog.at_level(logging.WARNING, logger="colmap_sdr.colmap.calibration"):
        with calibrated_database(path) as calibration:
            assert calibration.database_path == path
    assert calibration.outcome == "unobservable"
    assert calibration.observability < 1.5
    assert "barely see the focal length" in caplog.text
    assert digest(path) == before


def test_observability_separates_the_tilted_scene(unknown_focal):
    path, _ = unknown_focal
    with calibrated_database(path) as calibration:
        pass
    assert calibration.observability > 10


def test_a_failed_calibration_maps_from_the_input(unknown_focal, monkeypatch, caplog):
    path, _ = unknown_focal

    def fail(*args, **kwargs):
        raise RuntimeError("Check failed: camera")

    # pycolmap's calibration runs in a child process (colmap_sdr.colmap.child.run_in_child).
    monkeypatch.setattr(calibration_module, "run_in_child", fail)
    with caplog.at_level(logging.WARNING, logger="colmap_sdr.colmap.calibration"):
        with calibrated_database(path) as calibration:
            assert calibration.database_path == path
    assert calibration.outcome == "failed" and "Check failed" in calibration.message
    assert "focal calibration failed" in caplog.text
    monkeypatch.setattr(calibration_module, "run_in_child", lambda *a, **k: False)
    with calibrated_database(path) as calibration:
        assert calibration.database_path == path and calibration.outcome == "failed"


def test_a_crash_in_the_child_is_a_failed_calibration(unknown_focal, monkeypatch):
    path, _ = unknown_focal
    # The child process imports _crash from this file.
    here = str(Path(__file__).resolve().parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [here, os.environ.get(
        "PYTHONPATH")])))
    monkeypatch.setattr(calibration_module, "_calibrate_view_graph", _crash)
    with calibrated_database(path) as calibration:
        assert calibration.database_path == path
    assert calibration.outcome == "failed" and "SIGSEGV" in calibration.message


def test_a_signal_during_calibration_is_not_a_failure(unknown_focal, monkeypatch):
    path, _ = unknown_focal

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(calibration_module, "run_in_child", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with calibrated_database(path):
            pass


def _crash(database_path: str, random_seed: int, reestimate: bool = True) -> bool:
    import signal

    os.kill(os.getpid(), signal.SIGSEGV)
    return True


def test_matches_past_the_keypoints_are_left_to_the_view_graph(unknown_focal, tmp_path):
    # pycolmap's calibration would read past the keypoints (a segmentation fault).
    import shutil

    path = tmp_path / "database.db"
    shutil.copyfile(unknown_focal[0], path)
    cut_keypoints(path, 2, keep=5)
    with calibrated_database(path) as calibration:
        assert calibration.database_path == path
    assert calibration.outcome == "skipped" and "past the keypoints" in calibration.message


def test_the_option_is_checked():
    with pytest.raises((TypeError, ValueError), match="calibrate_unknown_focal"):
        MapperOptions(calibrate_unknown_focal="yes")


def test_report_text_names_the_focal_calibration():
    from colmap_sdr.pipeline.report import report_text

    mapper = {"num_images": 3, "num_verified_pairs": 3, "num_rotation_nodes": 3,
              "rotation_outlier_edges": 0, "num_lines": 3, "num_degenerate_lines": 0,
              "rigid_component_sizes": [3], "models": [], "left_out_images": []}
    report = {"database": {}, "skipped_files": [], "timings_s": {}, "mapper": mapper}
    mapper["focal_calibration"] = {"outcome": "calibrated", "cameras": [
        {"camera_id": 1, "focal_before_px": 1228.8, "focal_after_px": 1597.2}]}
    assert "focal calibration (1 cameras without a prior): calibrated; 1229 -> 1597 px" in \
        report_text(report)
    mapper["focal_calibration"] = {"outcome": "not needed", "cameras": []}
    assert "focal calibration" not in report_text(report)
