"""A rerun into an existing database applies what changed since it was built (issue 11): camera
settings, image content and matching options; a database without a record of how it was built
is refused and kept; a failed first run leaves a folder the same command accepts again."""

from __future__ import annotations

import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_sdr.colmap.features import ExtractionOptions, MatchingOptions, build_database
from colmap_sdr.colmap.manifest import UNFINISHED_NAME
from colmap_sdr.colmap.provenance import record_path
from colmap_sdr.errors import ReconstructionError

from helpers import write_noise_images

NUM_IMAGES = 6
COMMAND = [sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING"]


@pytest.fixture
def images(scene_images) -> Path:
    """The shared six rendered images (read only)."""
    assert len(list(scene_images.iterdir())) == NUM_IMAGES
    return scene_images


@pytest.fixture
def built(api_run) -> Path:
    """A database built once with the default settings (the shared ``api_run``'s, read only);
    tests work on copies of it."""
    return api_run[0] / "database.db"


def copy_of(database: Path, target_folder: Path) -> Path:
    target = target_folder / database.name
    shutil.copyfile(database, target)
    shutil.copyfile(record_path(database), record_path(target))
    return target


def cameras(database: Path) -> dict[str, tuple[str, list[float]]]:
    with pycolmap.Database.open(database) as db:
        by_id = {c.camera_id: c for c in db.read_all_cameras()}
        return {im.name: (by_id[im.camera_id].model.name, list(by_id[im.camera_id].params))
                for im in db.read_all_images()}


def keypoints(database: Path) -> dict[str, np.ndarray]:
    with pycolmap.Database.open(database) as db:
        return {im.name: np.asarray(db.read_keypoints(im.image_id)) for im in db.read_all_images()}


def test_changed_camera_settings_are_applied(built, images, tmp_path):
    database = copy_of(built, tmp_path)
    assert {model for model, _ in cameras(database).values()} == {"SIMPLE_RADIAL"}
    extraction = ExtractionOptions(camera_model="PINHOLE", camera_params="1000,1000,400,300",
                                   single_camera=True)
    summary = build_database(images, database, extraction)
    assert summary.num_extracted == NUM_IMAGES and summary.num_reused == 0
    held = cameras(database)
    assert len(held) == NUM_IMAGES
    assert {(m, tuple(p)) for m, p in held.values()} == {("PINHOLE", (1000.0, 1000.0, 400.0, 300.0))}
    with pycolmap.Database.open(database) as db:
        assert db.num_cameras() == 1 and db.num_verified_image_pairs() > 0


def test_a_replaced_image_is_extracted_and_matched_again(built, images, tmp_path):
    folder = tmp_path / "images"
    shutil.copytree(images, folder)
    database = copy_of(built, tmp_path)
    before = keypoints(database)
    names = sorted(before)
    # The first image is replaced by the content of the second, under its old name.
    shutil.copyfile(folder / names[1], folder / names[0])
    summary = build_database(folder, database)
    assert summary.num_extracted == 1 and summary.num_reused == NUM_IMAGES - 1
    after = keypoints(database)
    np.testing.assert_array_equal(after[names[0]], before[names[1]])
    for name in names[1:]:
        np.testing.assert_array_equal(after[name], before[name])
    with pycolmap.Database.open(database) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        # Its pairs were verified again: the "two" copies of one image match almost exactly.
        geometry = db.read_two_view_geometry(ids[names[0]], ids[names[1]])
        assert len(geometry.inlier_matches) > 0.9 * len(after[names[0]])
        assert db.num_cameras() == NUM_IMAGES  # its old camera went with it


def test_changed_matching_options_verify_every_pair_again(built, images, tmp_path):
    database = copy_of(built, tmp_path)
    with pycolmap.Database.open(database) as db:
        assert db.num_verified_image_pairs() == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    summary = build_database(images, database, matching=MatchingOptions(
        matcher="sequential", sequential_overlap=1))
    assert summary.num_extracted == 0
    with pycolmap.Database.open(database) as db:
        pair_ids, _ = db.read_two_view_geometries()
    assert len(pair_ids) == NUM_IMAGES - 1


def rows(database: Path) -> dict[str, list[tuple]]:
    """Every table's rows (opening a database rewrites its header, so its bytes are no test)."""
    with sqlite3.connect(database) as connection:
        tables = [t for t, in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
        content = {t: sorted(connection.execute(f"SELECT * FROM {t}").fetchall()) for t in tables}
    connection.close()
    return content


def test_an_unchanged_rerun_changes_nothing(built, images, tmp_path):
    database = copy_of(built, tmp_path)
    before = rows(database)
    summary = build_database(images, database)
    assert summary.num_extracted == 0 and rows(database) == before


def test_a_database_without_its_record_is_refused_and_kept(built, images, tmp_path):
    database = copy_of(built, tmp_path)
    record_path(database).unlink()
    before = rows(database)
    with pytest.raises(ReconstructionError, match="no record of the settings that built it"):
        build_database(images, database, ExtractionOptions(camera_model="PINHOLE"))
    assert rows(database) == before


def test_single_camera_with_mixed_image_sizes_is_one_sentence(images, tmp_path):
    # Three of the images (the check follows the extraction of every image) and a cropped one.
    folder = tmp_path / "images"
    folder.mkdir()
    for path in sorted(images.iterdir())[:3]:
        shutil.copy2(path, folder)
    first = sorted(folder.iterdir())[0]
    pixels = np.asarray(pycolmap.Bitmap.read(first, False).to_array())
    pycolmap.Bitmap.from_array(pixels[:500, :700].copy()).write(folder / "zz_cropped.png")
    with pytest.raises(ReconstructionError, match=r"--single_camera needs images of one size, "
                       r"but 1 of the images \(e.g. zz_cropped.png, 700 x 500 px\) differ"):
        build_database(folder, tmp_path / "database.db", ExtractionOptions(single_camera=True))


def test_a_symlinked_models_folder_is_followed_and_kept(built, images, tmp_path):
    """OUT/sparse a symbolic link (models on another disk): the models are written there, a
    rerun with --overwrite replaces them, the link and the user's other files stay."""
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    output = tmp_path / "out"
    output.mkdir()
    (output / "sparse").symlink_to(target)
    # The features and matches of these images are there already (a copy of the shared
    # database): the runs below map and write models, which is what the link is about.
    copy_of(built, output)
    # The folder holds the link, so even the first run needs --overwrite.
    for _ in range(2):
        run = subprocess.run([*COMMAND, "reconstruct", images, "--output_path", output, "--overwrite"],
                             capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr
        assert pycolmap.Reconstruction(target / "0").num_reg_images() == NUM_IMAGES
    assert (output / "sparse").is_symlink() and (target / "keep.txt").read_text() == "mine"


def test_a_failed_first_run_leaves_a_folder_the_same_command_accepts(tmp_path):
    # Three images of noise: extraction works, no pair verifies, the run fails after the
    # database was written.
    images = write_noise_images(tmp_path / "images")
    output = tmp_path / "out"
    runs = [subprocess.run([*COMMAND, "reconstruct", images, "--output_path", output],
                           capture_output=True, text=True, timeout=300) for _ in range(2)]
    for run in runs:
        assert run.returncode == 2, run.stderr
        assert "no pair of the 3 images passed geometric verification" in run.stderr, run.stderr
    assert (output / "database.db").is_file() and (output / UNFINISHED_NAME).is_file()
    # A user's file in the folder makes it a folder with content again.
    (output / "notes.txt").write_text("mine")
    refused = subprocess.run([*COMMAND, "reconstruct", images, "--output_path", output],
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode == 2 and "is not empty" in refused.stderr


def test_an_interrupted_extraction_leaves_a_consistent_database(tmp_path):
    """Ctrl-C during extraction (pycolmap's C++ in a child process) stops within seconds."""
    import signal
    import time

    from helpers import STRECHA

    images = STRECHA / "fountain-P11" / "images"
    if not images.is_dir():
        pytest.skip("the Strecha images are not in ../shared/datasets")
    output = tmp_path / "out"
    process = subprocess.Popen([*COMMAND, "reconstruct", images, "--output_path", output],
                               stderr=subprocess.PIPE, text=True)
    # Eleven 3072 x 2048 images take tens of seconds to extract on two cores.
    deadline = time.monotonic() + 60
    while not list(output.glob(".pycolmap.log.*")) and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)
    process.send_signal(signal.SIGINT)
    start = time.monotonic()
    _, err = process.communicate(timeout=60)
    assert time.monotonic() - start < 10, err
    assert process.returncode == 130, err
    # One sentence after the run's own log lines (the child's stderr went to pycolmap.log).
    lines = err.strip().splitlines()
    assert lines[-1].startswith("colmap-sdr: interrupted"), err
    assert all(" WARNING " in line for line in lines[:-1]), err
    with sqlite3.connect(output / "database.db") as connection:
        assert connection.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        extracted = connection.execute("SELECT COUNT(*) FROM keypoints").fetchone()[0]
    connection.close()
    assert extracted < 11  # it was stopped, not run to the end
    assert record_path(output / "database.db").is_file()
    # The sentence says what is true: the same command, without --overwrite, goes on.
    assert "run the same command again" in lines[-1] and "--overwrite" not in lines[-1], err
    again = subprocess.run([*COMMAND, "reconstruct", images, "--output_path", output],
                           capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert pycolmap.Reconstruction(output / "sparse" / "0").num_reg_images() == 11
