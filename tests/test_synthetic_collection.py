"""Synthetic street-level collections (colmap_sdr.evaluation.synthetic_collection, issue 13): the
database holds what the options say, the two-view geometries are an estimator's, and our mapper
reconstructs a small collection against its truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from threadpoolctl import threadpool_limits

from colmap_sdr.core.so3 import rotation_angles_deg
from colmap_sdr.evaluation.evaluate import evaluate_reconstruction
from colmap_sdr.evaluation.synthetic_city import CityOptions
from colmap_sdr.evaluation.synthetic_collection import (
    SyntheticCollectionOptions,
    write_synthetic_collection,
)
from colmap_sdr.evaluation.synthetic_two_view import refine_relative_poses, sampson_errors_px

_CALIBRATED = pycolmap.TwoViewGeometryConfiguration.CALIBRATED


def small_options(num_frames: int, random_seed: int) -> SyntheticCollectionOptions:
    """A compact city (30 m blocks) and fewer keypoints, so a mapper runs in seconds."""
    return SyntheticCollectionOptions(
        num_frames=num_frames, random_seed=random_seed, num_partners=20,
        max_keypoints_per_image=1000, num_clutter_keypoints=300,
        city=CityOptions(block_pitch_m=30.0, building_height_m=8.0,
                         facade_point_density_per_m2=12.0, frame_spacing_m=1.0))


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    """40 frames of the compact city (seed 3), with an empty image folder beside the database."""
    folder = tmp_path_factory.mktemp("collection")
    (folder / "images").mkdir()
    options = small_options(40, random_seed=3)
    return write_synthetic_collection(folder / "database.db", options), options


def _pairs(database: pycolmap.Database):
    pair_ids, geometries = database.read_two_view_geometries()
    for pair_id, geometry in zip(pair_ids, geometries):
        yield (*pycolmap.pair_id_to_image_pair(pair_id), geometry)


def test_the_database_holds_the_configured_collection(collection):
    result, options = collection
    n = options.num_frames
    with pycolmap.Database.open(result.database_path) as database:
        assert database.num_images() == database.num_frames() == n
        assert database.num_rigs() == database.num_cameras() == 1
        (camera,) = database.read_all_cameras()
        assert camera.model.name == options.camera_model and camera.has_prior_focal_length
        keypoints = [database.num_keypoints_for_image(i) for i in range(1, n + 1)]
        assert keypoints == list(result.keypoints_per_image)
        assert max(keypoints) <= options.max_keypoints_per_image
        assert min(keypoints) > options.num_clutter_keypoints  # every frame detects points
        assert database.num_matched_image_pairs() == result.num_matched_pairs
        matched = np.array([pycolmap.pair_id_to_image_pair(p) for p in database.read_all_matches()[0]])
        partners = np.bincount(matched.ravel(), minlength=n + 1)[1:]
        # Retrieval: every image with its num_partners best, both directions united.
        assert partners.min() >= options.num_partners
        assert np.median(partners) <= 2 * options.num_partners
        # read_two_view_geometries leaves out the pairs that failed verification.
        verified = list(_pairs(database))
        assert all(g.config == _CALIBRATED for *_, g in verified)
        assert len(verified) == len(result.inliers_per_pair) > n
        assert min(len(g.inlier_matches) for *_, g in verified) >= options.min_num_inliers
        ratios = []
        for a, b, geometry in verified:
            matches = {tuple(m) for m in database.read_matches(a, b)}
            inliers = {tuple(m) for m in geometry.inlier_matches}
            assert inliers <= matches  # the inliers are a subset of the pair's matches
            if len(matches) >= 200:
                ratios.append(len(inliers) / len(matches))
    # 25 % of the matches are wrong; a few of them lie near their epipolar line and stay.
    assert 0.72 <= np.median(ratios) <= 0.8
    # Tracks of a few to a few dozen views, never more than the frames.
    assert 2 <= np.median(result.track_lengths) <= 40 and result.track_lengths.max() <= n


def test_relative_poses_are_estimates_near_the_truth(collection):
    result, options = collection
    truth = result.truth
    rotation_errors, direction_errors, sampson = [], [], []
    with pycolmap.Database.open(result.database_path) as database:
        camera = database.read_camera(1)
        for a, b, geometry in _pairs(database):
            if geometry.config != _CALIBRATED:
                continue
            true_pose = truth.images[b].cam_from_world() * truth.images[a].cam_from_world().inverse()
            estimate = geometry.cam2_from_cam1
            rotation_errors.append(rotation_angles_deg(
                estimate.rotation.matrix()[None], true_pose.rotation.matrix()[None])[0])
            t_true = true_pose.translation / np.linalg.norm(true_pose.translation)
            assert np.linalg.norm(estimate.translation) == pytest.approx(1.0)
            direction_errors.append(np.degrees(np.arccos(np.clip(estimate.translation @ t_true, -1, 1))))
            inliers = geometry.inlier_matches
            rays = [np.column_stack([camera.cam_from_img(
                database.read_keypoints(i)[idx, :2].astype(np.float64)), np.ones(len(idx))])
                for i, idx in ((a, inliers[:, 0]), (b, inliers[:, 1]))]
            sampson.append(np.abs(sampson_errors_px(estimate.rotation.matrix(),
                                                    estimate.translation, *rays,
                                                    options.focal_length_px)))
    # Not the truth (estimated from noisy keypoints) but close to it.
    assert 0.0 < np.median(rotation_errors) < 0.5 and np.median(direction_errors) < 2.0
    # Inliers sit within the threshold, at the level of the 0.7 px keypoint noise.
    sampson = np.concatenate(sampson)
    assert sampson.max() <= options.max_epipolar_error_px + 1e-6
    assert 0.2 < np.median(sampson) < 1.2


def test_our_mapper_registers_the_collection_with_small_errors(collection):
    from colmap_sdr.pipeline.mapper import run_mapper
    from colmap_sdr.pipeline.options import MapperOptions

    result, options = collection
    images = result.database_path.parent / "images"
    # One BLAS thread: the SDR's L-BFGS makes tiny BLAS calls, and OpenBLAS's threads made that
    # stage ten times slower on a busy 2-core machine (68 s against 7 s on a 40-frame
    # collection, the same result).
    with threadpool_limits(1, user_api="blas"):
        mapped = run_mapper(result.database_path, images, MapperOptions(random_seed=0))
    largest = mapped.reconstructions[0]
    assert largest.num_reg_images() >= 0.9 * options.num_frames
    errors = evaluate_reconstruction(largest, result.truth)
    # The city is about 60 m across; centres to a few centimetres, rotations to a fraction of
    # a degree.
    assert errors.median_centre_error_m < 0.05
    assert errors.median_rotation_error_deg < 0.3


def test_the_same_seed_writes_the_same_database_and_another_seed_another(tmp_path):
    def write(name: str, seed: int):
        result = write_synthetic_collection(tmp_path / name, small_options(8, seed))
        with pycolmap.Database.open(result.database_path) as database:
            keypoints = [database.read_keypoints(i) for i in range(1, 9)]
            geometries = [(a, b, g.config, g.inlier_matches.tobytes())
                          for a, b, g in _pairs(database)]
        return keypoints, geometries

    first, again, other = write("a.db", 5), write("b.db", 5), write("c.db", 6)
    assert all(np.array_equal(x, y) for x, y in zip(first[0], again[0])) and first[1] == again[1]
    assert not np.array_equal(first[0][0], other[0][0])


def test_an_existing_database_and_bad_options_are_refused(tmp_path):
    path = tmp_path / "database.db"
    path.write_bytes(b"")
    with pytest.raises(FileExistsError, match="exists"):
        write_synthetic_collection(path, small_options(8, 0))
    with pytest.raises(ValueError, match="outlier_match_ratio"):
        SyntheticCollectionOptions(outlier_match_ratio=1.0)
    with pytest.raises(ValueError, match="camera_model"):
        SyntheticCollectionOptions(camera_model="OPENCV")
    with pytest.raises(ValueError, match="max_keypoints_per_image"):
        SyntheticCollectionOptions(max_keypoints_per_image=500, num_clutter_keypoints=800)


def test_refine_relative_poses_recovers_a_pose_from_exact_correspondences():
    rng = np.random.default_rng(0)
    points = rng.uniform([-5, -3, 8], [5, 3, 20], (60, 3))
    rotation = pycolmap.Rotation3d(np.array([0.02, -0.1, 0.03])).matrix()
    translation = np.array([-1.0, 0.1, 0.2])
    second = points @ rotation.T + translation
    rays1, rays2 = points / points[:, 2:], second / second[:, 2:]
    start = pycolmap.Rotation3d(np.array([0.01, 0.0, -0.01])).matrix() @ rotation
    refined, direction = refine_relative_poses(start[None], (translation + 0.05)[None], [rays1],
                                               [rays2], focal_px=1000.0, steps=10)
    assert rotation_angles_deg(refined, rotation[None])[0] < 1e-5
    assert direction[0] == pytest.approx(translation / np.linalg.norm(translation), abs=1e-7)
