"""Same input, same output (issue 11): with the default random_seed two runs on the same images
write the same two-view geometries and the same cameras; -1 is pycolmap's unseeded RANSAC."""

from __future__ import annotations

import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_sdr.colmap.provenance import record_path
from colmap_sdr.colmap.features import build_database, number_in_name_order
from colmap_sdr.pipeline.mapper import run_mapper
from colmap_sdr.pipeline.options import MapperOptions
from colmap_sdr.pipeline.reconstruct import reconstruct

from helpers import mapper_options

NUM_IMAGES = 6

# The tables extraction writes, in a comparable form (rows sorted).
EXTRACTION_TABLES = ("cameras", "rigs", "rig_sensors", "frames", "frame_data", "images",
                     "keypoints", "descriptors", "pose_priors")


@pytest.fixture
def images(scene_images) -> Path:
    """The shared six rendered images (read only)."""
    assert len(list(scene_images.iterdir())) == NUM_IMAGES
    return scene_images


@pytest.fixture(scope="module")
def two_runs(api_run, scene_images, tmp_path_factory) -> tuple[Path, Path, dict, dict]:
    """Two reconstruct runs with the default options into two output folders: the shared
    ``api_run`` and one more here."""
    first, first_models = api_run
    second = tmp_path_factory.mktemp("runs") / "b"
    return first, second, first_models, reconstruct(scene_images, second)


def two_view_geometries(database_path: Path) -> dict[tuple[str, str], pycolmap.TwoViewGeometry]:
    """Every stored pair by its image names (in the database's id order)."""
    with pycolmap.Database.open(database_path) as database:
        names = {image.image_id: image.name for image in database.read_all_images()}
        pair_ids, geometries = database.read_two_view_geometries()
    return {
        tuple(names[i] for i in pycolmap.pair_id_to_image_pair(pair_id)): geometry
        for pair_id, geometry in zip(pair_ids, geometries)
    }


def differing_pairs(first: Path, second: Path) -> list[tuple[str, str]]:
    """The pairs whose configuration, inlier matches or relative pose differ in any bit."""
    a, b = two_view_geometries(first), two_view_geometries(second)
    return sorted(
        pair for pair in set(a) | set(b)
        if pair not in a or pair not in b
        or a[pair].config != b[pair].config
        or not np.array_equal(a[pair].inlier_matches, b[pair].inlier_matches)
        or not np.array_equal(a[pair].cam2_from_cam1.matrix(), b[pair].cam2_from_cam1.matrix())
    )


def poses(reconstruction: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {image.name: image.cam_from_world().matrix()
            for image in reconstruction.images.values() if image.has_pose}


def table_rows(database_path: Path) -> dict[str, list[tuple]]:
    with sqlite3.connect(database_path) as connection:
        rows = {t: sorted(connection.execute(f"SELECT * FROM {t}").fetchall())
                for t in EXTRACTION_TABLES}
    connection.close()
    return rows


def matching_only_copy(database_path: Path, target: Path) -> Path:
    """A copy of a database with its features but no matches, so that a build_database run on
    it only matches and verifies (its record of how it was built goes with it)."""
    shutil.copyfile(database_path, target)
    shutil.copyfile(record_path(database_path), record_path(target))
    with sqlite3.connect(target) as connection:
        connection.execute("DELETE FROM matches")
        connection.execute("DELETE FROM two_view_geometries")
    connection.close()
    return target


def test_reconstruct_twice_writes_the_same_two_view_geometries(two_runs):
    first, second, _, _ = two_runs
    assert len(two_view_geometries(first / "database.db")) == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    assert differing_pairs(first / "database.db", second / "database.db") == []
    # Features and ids too: the multi-threaded extraction's ids are renumbered in name order.
    assert table_rows(first / "database.db") == table_rows(second / "database.db")


def test_reconstruct_twice_gives_the_same_cameras(two_runs):
    _, _, first, second = two_runs
    assert list(first) == list(second) == [0]
    a, b = poses(first[0]), poses(second[0])
    assert len(a) == NUM_IMAGES and a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert first[0].num_points3D() == second[0].num_points3D()


def test_run_mapper_twice_on_one_database_gives_the_same_cameras(two_runs):
    first, _, _, _ = two_runs
    # One thread: Ceres then adds up the costs in one order, and the models agree bit for bit
    # (with more, to round-off: the CLI test).
    results = [run_mapper(first / "database.db", first,
                          mapper_options(extract_colors=False, num_threads=1))
               for _ in range(2)]
    a, b = (poses(result.reconstructions[0]) for result in results)
    assert len(a) == NUM_IMAGES and a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_verification_is_seeded_and_unseeded_verification_differs(two_runs, images, tmp_path):
    """The comparison above can fail: re-verifying the same features unseeded (-1) changes
    pairs (each RANSAC draws a fresh seed), seeded (0) changes none."""
    first, _, _, _ = two_runs
    # Three unseeded runs: measured, 9 to 14 of the 15 pairs differ between two of them, but on
    # these clean images two runs now and then agree on every pair.
    copies = {
        (seed, k): matching_only_copy(first / "database.db", tmp_path / f"{seed}_{k}.db")
        for seed, runs in ((0, 2), (-1, 3)) for k in range(runs)
    }
    for (seed, _), path in copies.items():
        build_database(images, path, random_seed=seed)
    assert differing_pairs(copies[0, 0], copies[0, 1]) == []
    assert differing_pairs(copies[0, 0], first / "database.db") == []
    assert any(differing_pairs(copies[-1, 0], copies[-1, k]) for k in (1, 2))


def test_images_are_numbered_in_name_order(two_runs, tmp_path):
    """Images, frames, features and pose priors numbered in the order extraction threads
    finished are renumbered as a one-thread extraction numbers them."""
    first, _, _, _ = two_runs
    database = matching_only_copy(first / "database.db", tmp_path / "database.db")
    camera = int(pycolmap.SensorType.CAMERA)
    with sqlite3.connect(database) as connection:
        # A pose prior per image (as EXIF GPS gives), its id in image order, tagged by name.
        connection.execute(
            "INSERT INTO pose_priors SELECT image_id, image_id, camera_id, ?, CAST(name AS BLOB), "
            "NULL, NULL, 0 FROM images", (camera,))
    connection.close()
    expected = table_rows(database)
    with sqlite3.connect(database) as connection:
        # Images 1 and 2 (with their frames and pose priors) finished the other way round.
        for table, column in (("images", "image_id"), ("keypoints", "image_id"),
                              ("descriptors", "image_id"), ("frame_data", "data_id"),
                              ("frames", "frame_id"), ("frame_data", "frame_id"),
                              ("pose_priors", "corr_data_id"), ("pose_priors", "pose_prior_id")):
            for old, new in ((1, 10**6), (2, 1), (10**6, 2)):
                connection.execute(f"UPDATE {table} SET {column} = ? WHERE {column} = ?",
                                   (new, old))
    connection.close()
    assert table_rows(database) != expected
    with pycolmap.Database.open(database) as db:
        names = sorted(image.name for image in db.read_all_images())
    number_in_name_order(database, names)
    assert table_rows(database) == expected


@pytest.mark.parametrize("seed", [-2, 2**31, 1.5, True])
def test_bad_seeds_are_refused(seed, images, tmp_path):
    with pytest.raises(ValueError, match="random_seed"):
        MapperOptions(random_seed=seed)
    with pytest.raises(ValueError, match="random_seed"):
        build_database(images, tmp_path / "database.db", random_seed=seed)
