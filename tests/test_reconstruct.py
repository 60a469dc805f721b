"""reconstruct(): images to models end to end on pycolmap's synthetic images, reuse, bad input."""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import sqlite3
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from colmap_sdr import ReconstructionError
from colmap_sdr.evaluation.evaluate import evaluate_reconstruction
from colmap_sdr.pipeline.presets import PRESETS, build_options, load_config, merge_options
from colmap_sdr.colmap.database import check_database
from colmap_sdr.colmap.features import ExtractionOptions, MatchingOptions, build_database, list_images
from colmap_sdr.colmap.output import pycolmap_log_to
from colmap_sdr.colmap.demo_scene import synthesize_scene
from colmap_sdr.colmap.provenance import record_path
from colmap_sdr.pipeline.options import ReconstructOptions
from colmap_sdr.pipeline.reconstruct import reconstruct
from helpers import STRECHA, digest

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
NUM_IMAGES = 6


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, pycolmap.Reconstruction]:
    """Six rendered synthetic images and their true reconstruction."""
    folder = tmp_path_factory.mktemp("scene") / "images"
    return folder, synthesize_scene(folder, num_images=NUM_IMAGES, random_seed=3)


@pytest.fixture(scope="module")
def first_run(scene, tmp_path_factory):
    """One reconstruct run on the synthetic images, shared by the tests that inspect it."""
    images, truth = scene
    output = tmp_path_factory.mktemp("run") / "out"
    options = ReconstructOptions(extraction=ExtractionOptions(single_camera=True))
    models = reconstruct(images, output, options)
    return output, models, truth


def test_reconstruct_recovers_the_synthetic_cameras(first_run):
    output, models, truth = first_run
    assert list(models) == [0]
    result = evaluate_reconstruction(models[0], truth)
    assert result.num_registered == NUM_IMAGES
    # Rendered blobs are found to a fraction of a pixel: the poses are near exact.
    assert result.nrmse < 0.01
    assert result.max_rotation_error_deg < 0.5
    assert models[0].compute_mean_reprojection_error() < 1.0
    # The written model is the returned one, readable by pycolmap; the PLY holds its points.
    written = pycolmap.Reconstruction(output / "sparse" / "0")
    assert written.num_reg_images() == NUM_IMAGES
    assert written.num_points3D() == models[0].num_points3D()
    ply = (output / "sparse" / "0" / "points.ply").read_bytes()
    assert f"element vertex {written.num_points3D()}".encode() in ply


def test_report_and_log_are_written(first_run):
    output, models, _ = first_run
    report = json.loads((output / "report.json").read_text())
    assert report["database"]["num_images"] == NUM_IMAGES
    assert report["database"]["num_extracted"] == NUM_IMAGES
    assert report["database"]["num_verified_pairs"] == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    mapper = report["mapper"]
    assert mapper["num_reg_images"] == NUM_IMAGES and mapper["left_out_images"] == []
    assert mapper["rigid_component_sizes"][0] == NUM_IMAGES
    assert mapper["models"][0]["spectral_gap"] > 0.99  # tight relaxation on clean lines
    assert report["models"][0]["num_points3D"] == models[0].num_points3D()
    assert set(report["timings_s"]) == {"extraction", "matching", "mapper", "export", "total"}
    text = (output / "report.txt").read_text()
    assert f"model 0: {NUM_IMAGES} images" in text and "spectral gap" in text
    assert (output / "cameras.png").read_bytes().startswith(b"\x89PNG")
    # pycolmap's own log went to the file, not the terminal, and glog's pieces were merged.
    log = (output / "pycolmap.log").read_text()
    assert "feature_extraction" in log or "sift" in log.lower()
    assert not list(output.glob(".pycolmap.log.*"))


def test_rerun_reuses_features_and_matches(first_run, scene):
    output, _, truth = first_run
    images, _ = scene
    database = output / "database.db"
    with pycolmap.Database.open(database) as db:
        keypoints = {im.name: np.asarray(db.read_keypoints(im.image_id))
                     for im in db.read_all_images()}
        pairs = db.num_verified_image_pairs()
    # Without --overwrite the finished folder is refused, and nothing in it changes.
    before = digest(output / "report.json")
    with pytest.raises(ValueError, match="not empty; pass --overwrite"):
        reconstruct(images, output)
    assert digest(output / "report.json") == before
    # The same settings as the first run (its fixture): nothing is extracted or matched again.
    options = ReconstructOptions(extraction=ExtractionOptions(single_camera=True))
    models = reconstruct(images, output, options, overwrite=True)
    with pycolmap.Database.open(database) as db:
        assert db.num_images() == NUM_IMAGES and db.num_verified_image_pairs() == pairs
        for image in db.read_all_images():
            np.testing.assert_array_equal(db.read_keypoints(image.image_id), keypoints[image.name])
    report = json.loads((output / "report.json").read_text())
    assert report["database"]["num_reused"] == NUM_IMAGES
    assert report["database"]["num_extracted"] == 0
    assert evaluate_reconstruction(models[0], truth).num_registered == NUM_IMAGES


def test_overwrite_keeps_the_users_files(first_run, scene):
    output, _, _ = first_run
    images, _ = scene
    keep = output / "notes.md"
    keep.write_text("mine")
    # The first run's settings: its features are reused, the models and report written anew.
    options = ReconstructOptions(extraction=ExtractionOptions(single_camera=True))
    reconstruct(images, output, options, overwrite=True)
    assert keep.read_text() == "mine"
    assert (output / "sparse" / "0" / "images.bin").is_file()


# --- bad input -------------------------------------------------------------------------------


def test_missing_and_empty_image_folders(tmp_path):
    with pytest.raises(FileNotFoundError, match="no image folder"):
        reconstruct(tmp_path / "missing", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReconstructionError, match="holds no files"):
        reconstruct(tmp_path / "empty", tmp_path / "out")


def test_non_image_and_corrupt_files_are_skipped_with_a_warning(tmp_path, scene, caplog):
    images, _ = scene
    folder = tmp_path / "mixed"
    shutil.copytree(images, folder)
    (folder / "notes.txt").write_text("not an image")
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with caplog.at_level(logging.WARNING, logger="colmap_sdr.pipeline.reconstruct"):
        listing = list_images(folder)
    assert len(listing.names) == NUM_IMAGES
    assert dict(listing.skipped) == {
        "broken.png": "cannot be decoded (corrupt or unsupported)",
        "notes.txt": "not an image format pycolmap reads",
    }
    assert "skipping broken.png" in caplog.text and "skipping notes.txt" in caplog.text


def test_nothing_usable_is_a_clear_error(tmp_path):
    folder = tmp_path / "junk"
    folder.mkdir()
    (folder / "a.txt").write_text("x")
    (folder / "b.jpg").write_bytes(b"garbage")
    with pytest.raises(ReconstructionError, match="2 files, none of them a readable image"):
        reconstruct(folder, tmp_path / "out")


def test_fewer_than_three_images(tmp_path, scene):
    images, _ = scene
    folder = tmp_path / "two"
    folder.mkdir()
    for path in sorted(images.iterdir())[:2]:
        shutil.copy(path, folder)
    with pytest.raises(ReconstructionError, match=r"2 readable images but at least 3 are needed$"):
        reconstruct(folder, tmp_path / "out")
    # More than the folder holds because the user asked: the option is named, not the matcher.
    with pytest.raises(ReconstructionError,
                       match=r"at least 5 are needed \(mapper.min_num_images = 5\)"):
        reconstruct(folder, tmp_path / "out", {"mapper": {"min_num_images": 5}})


def test_no_verified_pairs(tmp_path):
    """Independent noise images: features, but no pair survives verification."""
    folder = tmp_path / "noise"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        cv2.imwrite(str(folder / f"{k}.png"), rng.integers(0, 256, (160, 160), dtype=np.uint8))
    with pytest.raises(ReconstructionError, match="no pair of the 3 images passed geometric"):
        build_database(folder, tmp_path / "db.db")


def test_output_path_that_is_a_file(tmp_path, scene):
    images, _ = scene
    target = tmp_path / "file"
    target.write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        reconstruct(images, target)


def test_database_of_other_images_is_refused(tmp_path, scene):
    images, _ = scene
    output = tmp_path / "out"
    output.mkdir()
    with pycolmap.Database.open(output / "database.db") as db:
        camera = pycolmap.Camera.create_from_model_name(1, "PINHOLE", 100.0, 200, 200)
        camera_id = db.write_camera(camera)
        image = pycolmap.Image(name="elsewhere.png", camera_id=camera_id)
        image_id = db.write_image(image)
        db.write_keypoints(image_id, np.zeros((1, 2), dtype=np.float32))
    with pytest.raises(ReconstructionError, match="1 images not in .* elsewhere.png"):
        reconstruct(images, output, overwrite=True)


# --- options, presets and configuration files --------------------------------------------------


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_config_files_match_the_presets(name):
    """configs/<name>.toml says the same as the preset in code (and default.toml the defaults)."""
    assert build_options(name) == build_options("default", CONFIGS / f"{name}.toml")
    if name == "default":
        assert build_options("default", CONFIGS / "default.toml") == ReconstructOptions()


@pytest.mark.parametrize("name", sorted(PRESETS))
def test_the_mapper_options_are_the_mapper_table_of_the_same_configuration(name, tmp_path):
    from colmap_sdr.pipeline.presets import build_mapper_options

    config = tmp_path / "c.toml"
    config.write_text('[extraction]\nmax_num_features = 100\n[mapper.refinement]\n'
                      'ba_refinements = 2\n')
    overrides = {"random_seed": 7}
    assert build_mapper_options(name, config, overrides) == build_options(
        name, config, {"mapper": overrides}).mapper
    typo = tmp_path / "typo.toml"
    typo.write_text("[mappper]\nrandom_seed = 1\n")
    with pytest.raises(ValueError, match="unknown option mappper"):
        build_mapper_options(name, typo)
    bad = tmp_path / "bad.toml"
    bad.write_text("[mapper]\nrandom_seed = \"x\"\n")
    with pytest.raises(ValueError, match="mapper.random_seed='x'"):
        build_mapper_options(name, bad)


def test_presets_differ_where_they_say():
    large, small = build_options("large"), build_options("small")
    assert large.extraction.max_num_features < small.extraction.max_num_features
    assert large.mapper.refinement.ba_refinements < small.mapper.refinement.ba_refinements
    assert large.mapper.view_graph.min_num_inliers > small.mapper.view_graph.min_num_inliers


def test_config_overrides_preset_and_flags_override_config(tmp_path):
    config = tmp_path / "c.toml"
    config.write_text('[matching]\nmatcher = "sequential"\n[mapper.refinement]\nba_refinements = 1\n'
                      '[mapper.locations]\nmethod = "ls"\n')
    options = build_options("large", config, {"matching": {"sequential_overlap": 3}})
    assert options.matching.matcher == "sequential" and options.matching.sequential_overlap == 3
    assert options.mapper.refinement.ba_refinements == 1 and options.mapper.locations.method == "ls"
    assert options.extraction.max_num_features == 4096  # from the preset
    assert merge_options({"a": {"b": 1, "c": 2}}, {"a": {"c": 3}}) == {"a": {"b": 1, "c": 3}}


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[extraction]\ncamera_modle = 'PINHOLE'\n", "unknown option extraction.camera_modle"),
        ("[matcher]\nmatcher = 'exhaustive'\n", "unknown option matcher"),
        ("[mapper.refinement]\nba_refinements = -1\n", "ba_refinements=-1"),
        ("[mapper]\nba_refinements = 5\n", "option mapper.ba_refinements is now mapper.refinement"),
        ("[matching]\nmatcher = 'nearest'\n", "matcher='nearest'"),
        ("[extraction]\nsingle_camera = 'yes'\n", "single_camera='yes'"),
        ("[extraction\n", "not valid TOML"),
    ],
)
def test_bad_configuration_files_name_the_problem(tmp_path, text, message):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(ValueError, match=message):
        build_options("default", config)


def test_bad_option_values():
    with pytest.raises(ValueError, match="not a COLMAP camera model"):
        ExtractionOptions(camera_model="PINHOL")
    with pytest.raises(ValueError, match="PINHOLE takes 4 comma-separated numbers"):
        ExtractionOptions(camera_model="PINHOLE", camera_params="1000,500,400")
    assert ExtractionOptions(camera_model="PINHOLE", camera_params="1000,1000,500,400")
    with pytest.raises(ValueError, match="needs a vocabulary file .* none is downloaded"):
        MatchingOptions(matcher="vocabtree")
    with pytest.raises(FileNotFoundError, match="no vocabulary tree file"):
        MatchingOptions(matcher="vocabtree", vocab_tree_path="/nonexistent/tree.bin")
    with pytest.raises(ValueError, match="unknown preset|preset='huge'"):
        build_options("huge")
    with pytest.raises(FileNotFoundError, match="no configuration file"):
        load_config("/nonexistent.toml")


# --- the database check and the log capture ----------------------------------------------------


@pytest.fixture
def small_database(tmp_path) -> Path:
    path = tmp_path / "input" / "database.db"
    path.parent.mkdir()
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 1, 3
    options.num_points3D = 20
    with pycolmap.Database.open(path) as database:
        pycolmap.synthesize_dataset(options, database)
    return path


def sidecars(path: Path) -> list[str]:
    return sorted(p.name for p in path.parent.iterdir() if p.name != path.name)


def test_check_database_accepts_a_colmap_database_without_touching_it(small_database):
    before = digest(small_database)
    check_database(small_database)
    assert digest(small_database) == before and sidecars(small_database) == []


def test_check_database_refuses_a_newer_colmap(small_database):
    with contextlib.closing(sqlite3.connect(small_database)) as connection:
        connection.execute("PRAGMA user_version = 5010000")
        connection.commit()
    with pytest.raises(ValueError, match=r"written by COLMAP 5\.1\.0, newer than the COLMAP 4\.2"):
        check_database(small_database)


def test_check_database_refuses_a_locked_database(small_database):
    writer = sqlite3.connect(small_database, isolation_level=None)
    try:
        writer.execute("PRAGMA locking_mode = EXCLUSIVE")
        writer.execute("BEGIN EXCLUSIVE")
        with pytest.raises(ReconstructionError, match="is locked by another process"):
            check_database(small_database)
    finally:
        writer.close()


def test_check_database_refuses_other_files(tmp_path, small_database):
    text = tmp_path / "text.db"
    text.write_text("hello")
    with pytest.raises(ValueError, match="not an SQLite database"):
        check_database(text)
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as connection:
        connection.execute("CREATE TABLE images (x)")
    with pytest.raises(ValueError, match="lacks the table.*cameras"):
        check_database(other)
    with pytest.raises(FileNotFoundError):
        check_database(tmp_path / "missing.db")


def test_pycolmap_log_goes_to_the_file(tmp_path, capfd):
    log = tmp_path / "pycolmap.log"
    with pycolmap_log_to(log):
        pycolmap.logging.info("inside the block")
    pycolmap.logging.info("after the block")
    assert "inside the block" in log.read_text()
    assert "after the block" not in log.read_text()
    assert "inside the block" not in capfd.readouterr().err


@pytest.mark.slow
def test_fountain_p11_from_images(tmp_path):
    """Real photographs end to end: Strecha's fountain-P11 with its known K, all 11 registered.

    Measured at full resolution: median centre error 2.8 mm (the seed's Table 4: 0.2 mm); the
    test extracts at 1536 px for time and bounds the error at 1 cm.
    """
    scene = STRECHA / "fountain-P11"
    if not scene.is_dir():
        pytest.skip(f"{scene} is not available")
    fx, _, cx, _, fy, cy = np.loadtxt(scene / "images" / "K.txt").ravel()[:6]
    options = build_options(overrides={"extraction": {
        "camera_model": "PINHOLE", "single_camera": True, "max_image_size_px": 1536,
        "camera_params": f"{fx},{fy},{cx},{cy}",
    }})
    models = reconstruct(scene / "images", tmp_path / "out", options)
    result = evaluate_reconstruction(models[0], STRECHA / "fountain-P11")
    assert result.num_registered == 11
    assert result.median_centre_error_m < 0.01
    assert result.max_rotation_error_deg < 0.5


def test_sequential_matching_pairs_only_neighbours(first_run, scene, tmp_path):
    """The features of the first run, matched again sequentially with overlap 2: the changed
    matching settings drop the old pairs, only images at most two apart in name order are
    paired, and nothing is extracted again."""
    output, _, _ = first_run
    images, _ = scene
    database = tmp_path / "database.db"
    shutil.copy(output / "database.db", database)
    shutil.copy(record_path(output / "database.db"), record_path(database))
    # The extraction settings the database holds now (earlier tests rerun the shared folder).
    held = json.loads(record_path(database).read_text())["extraction"]
    options = build_options(overrides={
        "extraction": {"single_camera": held["single_camera"]},
        "matching": {"matcher": "sequential", "sequential_overlap": 2},
    })
    summary = build_database(images, database, options.extraction, options.matching)
    with pycolmap.Database.open(database) as db:
        by_name = sorted(db.read_all_images(), key=lambda im: im.name)
        order = {im.image_id: k for k, im in enumerate(by_name)}
        pair_ids, _ = db.read_two_view_geometries()
    gaps = [abs(order[a] - order[b]) for a, b in map(pycolmap.pair_id_to_image_pair, pair_ids)]
    assert summary.num_reused == NUM_IMAGES and summary.num_extracted == 0
    assert gaps and max(gaps) <= 2
    assert summary.num_verified_pairs == (NUM_IMAGES - 1) + (NUM_IMAGES - 2)
