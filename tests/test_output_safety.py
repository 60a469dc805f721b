"""--overwrite never loses a user's data (issue 11, "Data loss"): colmap-sdr removes only the
files its own earlier run wrote (its manifest), never an input, and only once the new results
are ready. Every case runs the command line in a subprocess, as a user would."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pycolmap
import pytest
from helpers import digest, synthesize_database

from colmap_sdr.colmap.output import MANIFEST_NAME


def colmap_sdr(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING", *map(str, args)],
        capture_output=True, text=True, timeout=300,
    )


def one_sentence(run: subprocess.CompletedProcess, *parts: str) -> None:
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])
    err = run.stderr.strip()
    assert err.startswith("colmap-sdr: error:") and len(err.splitlines()) == 1, err
    for part in parts:
        assert part in err, err


def state(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` with its hash."""
    return {str(p.relative_to(folder)): digest(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def mapper(database: Path, output: Path, *extra: str, images: Path | None = None) -> subprocess.CompletedProcess:
    images = images or database.parent.parent / "images"
    return colmap_sdr("mapper", "--database_path", database, "--image_path", images,
                      "--output_path", output, *extra)


@pytest.fixture
def images(scene_images) -> Path:
    """The shared six rendered images (read only)."""
    return scene_images


@pytest.fixture
def earlier_run(cli_run, tmp_path) -> Path:
    """``tmp_path/out``: a copy of the folder a first ``colmap-sdr reconstruct`` of ``images``
    wrote (the shared ``cli_run``), for a test to run into again."""
    output = tmp_path / "out"
    shutil.copytree(cli_run, output, symlinks=True)
    return output


# --- mapper ------------------------------------------------------------------------------------


def test_mapper_overwrite_keeps_the_users_digit_folders(mapper_project, tmp_path):
    database = mapper_project
    output = tmp_path / "out"
    (output / "2024").mkdir(parents=True)
    (output / "2024" / "photos.txt").write_text("holiday")
    (output / "3").mkdir()
    (output / "3" / "cameras.bin").write_bytes(b"a model of the user's own")
    (output / "3" / "notes.txt").write_text("keep me")
    users = state(output)
    assert mapper(database, output, "--overwrite").returncode == 0
    assert mapper(database, output, "--overwrite").returncode == 0  # the second one has a manifest
    after = state(output)
    assert {k: after[k] for k in users} == users
    assert pycolmap.Reconstruction(output / "0").num_reg_images() == 8
    manifest = json.loads((output / MANIFEST_NAME).read_text())["files"]
    assert "0/images.bin" in manifest and not any(f.startswith(("2024", "3/")) for f in manifest)


def test_mapper_refuses_a_database_inside_a_model_folder(mapper_project, tmp_path):
    database = mapper_project
    output = tmp_path / "out"
    (output / "1").mkdir(parents=True)
    inside = output / "1" / "database.db"
    shutil.copy(database, inside)
    before = state(output)
    run = mapper(inside, output, "--overwrite", images=tmp_path / "images")
    one_sentence(run, "database", "lies inside", "choose another output folder")
    assert state(output) == before


def test_mapper_removes_the_stale_models_of_its_earlier_run(mapper_run, tmp_path):
    # A copy of the folder a first mapper run on the database wrote (the shared run).
    database, earlier, _ = mapper_run
    output = tmp_path / "out"
    shutil.copytree(earlier, output)
    # As if the earlier run had written two models: its manifest lists model 1 too.
    shutil.copytree(output / "0", output / "1")
    manifest = json.loads((output / MANIFEST_NAME).read_text())
    manifest["files"] += [f"1/{p.name}" for p in (output / "1").iterdir()]
    (output / MANIFEST_NAME).write_text(json.dumps(manifest))
    (output / "1" / "mine.txt").write_text("a file the user added")
    assert mapper(database, output, "--overwrite").returncode == 0
    assert sorted(p.name for p in (output / "1").iterdir()) == ["mine.txt"]
    assert (output / "0" / "images.bin").is_file()


# --- reconstruct -------------------------------------------------------------------------------


def test_reconstruct_overwrite_keeps_the_users_files_in_sparse(images, earlier_run):
    output = earlier_run
    backup = output / "sparse" / "my_backup"
    backup.mkdir()
    (backup / "important.txt").write_text("do not lose")
    assert colmap_sdr("reconstruct", images, "--output_path", output, "--overwrite").returncode == 0
    assert (backup / "important.txt").read_text() == "do not lose"
    assert (output / "sparse" / "0" / "images.bin").is_file()


def test_reconstruct_refuses_images_inside_the_models_folder(images, tmp_path):
    output = tmp_path / "out"
    shutil.copytree(images, output / "sparse")
    before = state(output)
    run = colmap_sdr("reconstruct", output / "sparse", "--output_path", output, "--overwrite")
    one_sentence(run, "image folder", "lies inside")
    assert state(output) == before


def test_a_refused_overwrite_keeps_the_old_results(images, earlier_run, tmp_path):
    # The folder of the earlier run's images, as the user keeps it (a copy, changed below).
    folder = tmp_path / "images"
    shutil.copytree(images, folder)
    output = earlier_run
    results = {k: v for k, v in state(output).items() if k.startswith("sparse") or k.startswith("report")}
    # The database now holds an image the folder lacks: the rerun is refused ...
    sorted(folder.iterdir())[0].unlink()
    one_sentence(colmap_sdr("reconstruct", folder, "--output_path", output, "--overwrite"),
                 "holds 1 images not in")
    # ... and the earlier models and report are still there, unchanged.
    after = state(output)
    assert {k: after.get(k) for k in results} == results


def test_copies_left_by_a_killed_run_are_swept_from_the_output_folder(mapper_project, tmp_path):
    database = mapper_project
    # What SIGKILL leaves: the scratch folder with a private database copy. The next run into
    # the folder removes it, and keeps its own copies there (not in the system temp folder)
    # only while it runs.
    output = tmp_path / "out"
    stale = output / ".colmap-sdr-tmp" / "colmap_sdr_db_killed"
    stale.mkdir(parents=True)
    shutil.copy(database, stale / "database.db")
    assert mapper(database, output).returncode == 0  # the leftovers alone do not fill the folder
    assert not (output / ".colmap-sdr-tmp").exists()
    assert (output / "0" / "images.bin").is_file()
