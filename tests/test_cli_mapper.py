"""The CLI: `colmap-sdr reconstruct` on rendered images, `colmap-sdr mapper` on a synthetic
database, and every bad input as one sentence on stderr with exit code 2, nothing lost."""

from __future__ import annotations

import contextlib
import json
import re
import sys
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_sdr.cli import main
from colmap_sdr.colmap.demo_scene import synthesize_scene
from helpers import digest, errors, synthesize_database

NUM_IMAGES = 6


def folder_state(folder: Path) -> dict[str, str]:
    """Every file and folder below ``folder`` with its hash: what "nothing lost" (and nothing
    made) compares."""
    return {str(p.relative_to(folder)): digest(p) if p.is_file() else "folder"
            for p in sorted(folder.rglob("*"))}


def one_sentence_error(capsys, *patterns: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("colmap-sdr: error:"), err
    assert len(err.splitlines()) == 1, err
    for pattern in patterns:
        assert re.search(pattern, err), err
    return err


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, pycolmap.Reconstruction]:
    folder = tmp_path_factory.mktemp("cli_scene") / "images"
    return folder, synthesize_scene(folder, num_images=NUM_IMAGES, random_seed=5)


# --- reconstruct -------------------------------------------------------------------------------


def test_reconstruct_cli_with_known_intrinsics(scene, tmp_path, capsys):
    images, truth = scene
    output = tmp_path / "out"
    camera = truth.cameras[min(truth.cameras)]
    params = ",".join(f"{v:g}" for v in camera.params)
    code = main(["--log_level", "WARNING", "reconstruct", str(images), "--output_path", str(output),
                 "--single_camera", "--camera_model", camera.model.name, "--camera_params", params,
                 "--preset", "small"])
    assert code == 0
    out = capsys.readouterr().out
    assert f"model 0: {NUM_IMAGES} images" in out and "1 model(s)" in out
    model = pycolmap.Reconstruction(output / "sparse" / "0")
    assert model.num_reg_images() == NUM_IMAGES
    # --camera_params and --single_camera reached the database: one camera, the given values.
    with pycolmap.Database.open(output / "database.db") as database:
        cameras = database.read_all_cameras()
    assert len(cameras) == 1
    np.testing.assert_allclose(cameras[0].params, camera.params)
    rotation, centre = errors(model, truth)
    assert rotation.size == NUM_IMAGES
    assert rotation.max() < 0.5 and np.median(centre) < 0.02
    report = json.loads((output / "report.json").read_text())
    mapper_options = report["inputs"]["options"]["mapper"]
    assert mapper_options["refinement"]["ba_refinements"] == 8  # the small preset
    assert not mapper_options["refinement"]["ba_refine_focal_length"]  # known intrinsics fixed
    np.testing.assert_allclose(model.cameras[min(model.cameras)].params, camera.params)


def test_reconstruct_demo_prints_errors_against_the_truth(tmp_path, capsys):
    output = tmp_path / "demo"
    assert main(["--log_level", "WARNING", "reconstruct", "--demo", "--demo_num_images", "6",
                 "--output_path", str(output)]) == 0
    out = capsys.readouterr().out
    assert "Against the synthetic truth" in out
    assert "registered: 6 / 6 reference images" in out
    nrmse = float(re.search(r"NRMSE \(5\.2\): (\S+)", out).group(1))
    assert nrmse < 0.01
    assert (output / "sparse" / "0" / "points.ply").is_file()
    assert (output / "cameras_vs_truth.png").read_bytes().startswith(b"\x89PNG")


@pytest.mark.parametrize(
    ("args", "patterns"),
    [
        (["reconstruct", "{tmp}/missing", "--output_path", "{tmp}/o"], ["no image folder"]),
        (["reconstruct", "{tmp}/empty", "--output_path", "{tmp}/o"], ["holds no files"]),
        (["reconstruct", "{tmp}/junk", "--output_path", "{tmp}/o"],
         ["none of them a readable image"]),
        (["reconstruct", "{tmp}/empty"], ["needs IMAGE_DIR and --output_path"]),
        (["reconstruct", "{tmp}/empty", "--output_path", "{tmp}/o", "--matcher", "vocabtree"],
         ["vocabulary file", "none is downloaded"]),
        (["reconstruct", "{tmp}/empty", "--output_path", "{tmp}/o", "--camera_model", "PINHOLE",
          "--camera_params", "100,100"], ["PINHOLE takes 4"]),
        (["reconstruct", "{tmp}/empty", "--output_path", "{tmp}/o", "--config", "{tmp}/bad.toml"],
         ["unknown option mapper.ba_refinments"]),
        (["reconstruct", "{tmp}/empty", "--output_path", "{tmp}/full"],
         ["not empty; pass --overwrite"]),
    ],
)
def test_reconstruct_bad_input(tmp_path, capsys, args, patterns):
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("x")
    (tmp_path / "bad.toml").write_text("[mapper]\nba_refinments = 2\n")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    before = folder_state(tmp_path)
    assert main([a.format(tmp=tmp_path) for a in args]) == 2
    one_sentence_error(capsys, *patterns)
    assert folder_state(tmp_path) == before


# --- mapper ------------------------------------------------------------------------------------


@pytest.fixture
def noisy_database(tmp_path) -> tuple[Path, pycolmap.Reconstruction]:
    """A COLMAP database with 0.5 px keypoint noise and 20 % outlier matches, and its truth."""
    path = tmp_path / "project" / "database.db"
    path.parent.mkdir()
    truth = synthesize_database(path, relative_pose=True, num_frames=10, point2d_stddev_px=0.5,
                                inlier_match_ratio=0.8)
    (tmp_path / "images").mkdir()
    return path, truth


def mapper_args(database: Path, output: Path, *extra: str) -> list[str]:
    images = database.parent.parent / "images"
    return ["--log_level", "WARNING", "mapper", "--database_path", str(database),
            "--image_path", str(images), "--output_path", str(output), *extra]


def test_mapper_cli_is_a_drop_in_global_mapper(noisy_database, tmp_path, capsys):
    database, truth = noisy_database
    before = folder_state(database.parent)
    output = tmp_path / "sparse"
    assert main(mapper_args(database, output)) == 0
    printed = capsys.readouterr().out
    assert "1 model(s)" in printed
    # What it printed is the report it wrote.
    assert (output / "report.txt").read_text().rstrip() in printed
    # COLMAP's layout: OUTPUT_PATH/0/ readable by pycolmap, plus the report and the log.
    model = pycolmap.Reconstruction(output / "0")
    rotation, centre = errors(model, truth)
    assert rotation.size == truth.num_images()
    assert rotation.max() < 0.5 and np.median(centre) < 0.02
    assert (output / "0" / "points.ply").is_file()
    report = json.loads((output / "report.json").read_text())
    assert report["mapper"]["num_reg_images"] == truth.num_images()
    assert report["database"] == {} and "mapper" in report["timings_s"]
    assert (output / "pycolmap.log").is_file() and (output / "cameras.png").is_file()
    # The input database and its folder are untouched.
    assert folder_state(database.parent) == before


def test_mapper_overwrite_replaces_models_but_keeps_other_files(noisy_database, tmp_path, capsys):
    database, _ = noisy_database
    output = tmp_path / "sparse"
    output.mkdir()
    (output / "notes.txt").write_text("mine")
    (output / "7").mkdir()  # a stale model folder from an earlier run
    before = folder_state(output)
    assert main(mapper_args(database, output)) == 2
    one_sentence_error(capsys, "not empty; pass --overwrite")
    assert folder_state(output) == before and (output / "7").is_dir()
    assert main(mapper_args(database, output, "--overwrite")) == 0
    assert (output / "notes.txt").read_text() == "mine"
    assert not (output / "7").exists() and (output / "0" / "images.bin").is_file()


def break_newer_version(path: Path) -> None:
    with contextlib.closing(sqlite3.connect(path)) as connection:
        connection.execute("PRAGMA user_version = 9000000")
        connection.commit()


def break_not_a_database(path: Path) -> None:
    path.write_bytes(b"this is not an SQLite file" * 10)


def break_to_a_chain(path: Path) -> None:
    """Keep only the pairs (k, k+1): the lines form a path, whose rigid parts are single edges."""
    with pycolmap.Database.open(path) as database:
        ids = sorted(image.image_id for image in database.read_all_images())
        for a in ids:
            for b in ids:
                if a < b and b - a > 1:
                    database.delete_two_view_geometry(a, b)


def break_no_pairs(path: Path) -> None:
    with pycolmap.Database.open(path) as database:
        database.clear_two_view_geometries()


@pytest.mark.parametrize(
    ("damage", "patterns"),
    [
        (break_newer_version, [r"written by COLMAP 9\.0\.0, newer than"]),
        (break_not_a_database, ["not an SQLite database"]),
        (break_to_a_chain, ["largest parallel rigid component", "has 2 cameras"]),
        (break_no_pairs, ["no verified image pair"]),
    ],
)
def test_mapper_bad_database(noisy_database, tmp_path, capsys, damage, patterns):
    database, _ = noisy_database
    damage(database)
    capsys.readouterr()
    before = folder_state(database.parent)
    assert main(mapper_args(database, tmp_path / "out")) == 2
    one_sentence_error(capsys, *patterns)
    assert folder_state(database.parent) == before


def test_mapper_locked_database(noisy_database, tmp_path, capsys):
    database, _ = noisy_database
    writer = sqlite3.connect(database, isolation_level=None)
    try:
        writer.execute("PRAGMA locking_mode = EXCLUSIVE")
        writer.execute("BEGIN EXCLUSIVE")
        assert main(mapper_args(database, tmp_path / "out")) == 2
        one_sentence_error(capsys, "is locked by another process")
    finally:
        writer.close()
    assert not (tmp_path / "out").exists()


def test_mapper_missing_inputs(noisy_database, tmp_path, capsys):
    database, _ = noisy_database
    assert main(mapper_args(tmp_path / "project" / "none.db", tmp_path / "out")) == 2
    one_sentence_error(capsys, "no COLMAP database at")
    (tmp_path / "images").rmdir()
    assert main(mapper_args(database, tmp_path / "out")) == 2
    one_sentence_error(capsys, "no image folder at")
    assert not (tmp_path / "out").exists()


def test_mapper_scheduler_without_dask_is_refused_before_any_work(noisy_database, tmp_path, capsys,
                                                                  monkeypatch):
    # A user who asks for a cluster without the dask extra hears so at once, even though this
    # small model would never reach the distributed SDR; nothing is written.
    database, _ = noisy_database
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # the import raises ImportError
    args = mapper_args(database, tmp_path / "out", "--scheduler", "tcp://127.0.0.1:1")
    assert main(args) == 2
    one_sentence_error(capsys, re.escape('pip install "colmap-sdr[dask]"'))
    assert not (tmp_path / "out").exists()


def test_mapper_reads_an_older_colmap_database(noisy_database, tmp_path, capsys):
    """A database without the rigs and frames of COLMAP 3.12+ (user_version of 3.11) is migrated
    on a private copy and mapped; the input stays as it was."""
    database, truth = noisy_database
    with contextlib.closing(sqlite3.connect(database)) as connection:
        for table in ("rigs", "rig_sensors", "frames", "frame_data"):
            connection.execute(f"DROP TABLE {table}")
        connection.execute("PRAGMA user_version = 3110000")
        connection.commit()
    before = folder_state(database.parent)
    assert main(mapper_args(database, tmp_path / "out")) == 0
    assert pycolmap.Reconstruction(tmp_path / "out" / "0").num_reg_images() == truth.num_images()
    assert folder_state(database.parent) == before
