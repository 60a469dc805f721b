"""--overwrite never loses a user's data (issue 11, "Data loss"): colmap-sdr removes only the
files its own earlier run wrote (its manifest), never an input, and only once the new results
are ready; a file of the user's where results go is refused, a database in the output folder is
not touched before its record is checked, a full disk is named. Most cases run the command line
in a subprocess, as a user would; those that simulate a failure run it in this process."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pycolmap
import pytest
from helpers import digest, synthesize_database

from colmap_sdr.colmap.manifest import MANIFEST_NAME


def colmap_sdr(*args: str | Path, log_level: str = "WARNING") -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "colmap_sdr.cli", "--log_level", log_level, *map(str, args)],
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


# --- only what the run owns is replaced ----------------------------------------------------------


def another_model(folder: Path, source: Path) -> None:
    """A COLMAP model of the user's own in ``folder`` (model files and a project.ini)."""
    shutil.copytree(source, folder)
    (folder / "project.ini").write_text("[General]\ndatabase_path=elsewhere.db\n")


def test_mapper_overwrite_refuses_a_users_model_where_it_writes_models(mapper_run, tmp_path):
    database, earlier, _ = mapper_run
    output = tmp_path / "out"
    output.mkdir()
    another_model(output / "0", earlier / "0")
    before = state(output)
    run = mapper(database, output, "--overwrite")
    one_sentence(run, str(output / "0" / "cameras.bin"), "not from an earlier colmap-sdr run")
    assert state(output) == before


def test_reconstruct_overwrite_refuses_a_users_model_in_sparse(images, earlier_run):
    output = earlier_run
    # Another model where a second model of the run would go.
    another_model(output / "sparse" / "1", output / "sparse" / "0")
    before = state(output)
    run = colmap_sdr("reconstruct", images, "--output_path", output, "--overwrite")
    one_sentence(run, str(output / "sparse" / "1" / "cameras.bin"),
                 "not from an earlier colmap-sdr run")
    assert state(output) == before


def test_a_link_in_place_of_an_earlier_model_folder_is_not_written_through(
        images, earlier_run, mapper_run, tmp_path):
    # The manifest lists sparse/0's files by name; a link put there later to another model
    # holds other content, so the run refuses it rather than replacing that model's files.
    output = earlier_run
    users = tmp_path / "users_model"
    another_model(users, mapper_run[1] / "0")
    before = state(users)
    shutil.rmtree(output / "sparse" / "0")
    (output / "sparse" / "0").symlink_to(users, target_is_directory=True)
    run = colmap_sdr("reconstruct", images, "--output_path", output, "--overwrite")
    one_sentence(run, f"{output / 'sparse' / '0'} is not from an earlier colmap-sdr run")
    assert state(users) == before


@pytest.mark.parametrize("target", ["a copy of that model", "an empty folder"])
def test_a_link_in_place_of_an_earlier_model_folder_is_refused_whatever_it_holds(
        mapper_run, tmp_path, target):
    # The link's files match the manifest's digests when they copy the model: still the
    # user's, outside OUT, and never written or deleted through the link.
    database, earlier, _ = mapper_run
    output = tmp_path / "out"
    shutil.copytree(earlier, output)
    users = tmp_path / "users_model"
    if target == "an empty folder":
        users.mkdir()
    else:
        shutil.copytree(output / "0", users)
    before = state(users)
    shutil.rmtree(output / "0")
    (output / "0").symlink_to(users, target_is_directory=True)
    run = mapper(database, output, "--overwrite")
    one_sentence(run, str(output / "0"), "not from an earlier colmap-sdr run")
    assert state(users) == before and sorted(p.name for p in users.iterdir()) == sorted(before)


@pytest.mark.parametrize("name", ["report.txt", "pycolmap.log"])
def test_a_users_file_copied_over_an_earlier_report_is_kept(mapper_run, tmp_path, name):
    # The log grows after the manifest is written: its start is what the run recorded.
    database, earlier, _ = mapper_run
    output = tmp_path / "out"
    shutil.copytree(earlier, output)
    (output / name).write_text("the user's notes, saved under the report's name")
    run = mapper(database, output, "--overwrite")
    one_sentence(run, str(output / name), "not from an earlier colmap-sdr run")
    assert (output / name).read_text().startswith("the user's notes")
    # The earlier run's own files, copied with the folder, are still its own, and so are
    # the new run's: a third run replaces them.
    (output / name).unlink()
    assert mapper(database, output, "--overwrite").returncode == 0
    assert mapper(database, output, "--overwrite").returncode == 0


@pytest.mark.parametrize("name", ["report.txt", "report.json", "cameras.png", "pycolmap.log"])
def test_overwrite_refuses_a_users_file_named_like_a_report(mapper_project, tmp_path, name):
    output = tmp_path / "out"
    output.mkdir()
    (output / name).write_text("the user's own")
    run = mapper(mapper_project, output, "--overwrite")
    one_sentence(run, str(output / name), "not from an earlier colmap-sdr run")
    assert (output / name).read_text() == "the user's own"
    assert sorted(p.name for p in output.iterdir()) == [name]


@pytest.mark.parametrize("schema", ["current", "old"])
def test_a_refused_run_leaves_a_users_database_as_it_was(images, cli_run, tmp_path, schema):
    # The user's own database in OUT, without the record of how it was built: refused, and
    # neither migrated (tables added, user_version changed) nor its header rewritten.
    output = tmp_path / "out"
    output.mkdir()
    database = output / "database.db"
    shutil.copyfile(cli_run / "database.db", database)
    if schema == "old":
        with contextlib.closing(sqlite3.connect(database)) as connection:
            for table in ("rigs", "rig_sensors", "frames", "frame_data", "pose_priors"):
                connection.execute(f"DROP TABLE {table}")
            connection.execute("PRAGMA user_version = 0")
            connection.commit()
    before = digest(database)
    run = colmap_sdr("reconstruct", images, "--output_path", output, "--overwrite")
    one_sentence(run, "no record of the settings that built it")
    assert digest(database) == before
    assert not [p.name for p in output.iterdir() if p.name.startswith("database.db-")]


@pytest.mark.parametrize("where", ["the image folder", "inside it"])
def test_an_output_folder_in_the_image_folder_is_refused(images, tmp_path, where):
    folder = tmp_path / "images"
    shutil.copytree(images, folder)
    output = folder if where == "the image folder" else folder / "out"
    before = state(folder)
    run = colmap_sdr("reconstruct", folder, "--output_path", output, "--overwrite")
    one_sentence(run, str(folder), "choose an output folder outside it")
    assert state(folder) == before and not (folder / "out").exists()


@contextlib.contextmanager
def read_only(folder: Path):
    """``folder`` on a read-only bind mount of itself (needs the rights to mount)."""
    if subprocess.run(["mount", "--bind", folder, folder], capture_output=True).returncode:
        pytest.skip("cannot bind-mount here (not root?)")
    try:
        remount = subprocess.run(["mount", "-o", "remount,bind,ro", folder], capture_output=True)
        if remount.returncode:
            pytest.skip("cannot remount read-only here")
        yield folder
    finally:
        subprocess.run(["umount", folder], capture_output=True)


def results(folder: Path) -> dict[str, str]:
    """The models and report of a run in ``folder`` with their hashes."""
    return {k: v for k, v in state(folder).items()
            if k.startswith(("sparse", "report", "cameras.png", "0/"))}


def test_an_overwrite_that_fails_to_replace_a_model_keeps_every_earlier_result(images, earlier_run):
    output = earlier_run
    before = results(output)
    assert {"report.json", "report.txt", "cameras.png", "sparse/0/images.bin"} <= before.keys()
    with read_only(output / "sparse" / "0"):
        # (ERROR: the focal calibration's warning would come before the sentence.)
        run = colmap_sdr("reconstruct", images, "--output_path", output, "--overwrite",
                         log_level="ERROR")
    one_sentence(run, str(output / "sparse" / "0"), "read-only file system")
    assert results(output) == before


def overwrite_ends_on_a_full_disk(database: Path, output: Path, capsys) -> None:
    """``mapper --overwrite`` into ``output`` ends with exit 2 and one sentence naming the full
    disk at ``output``."""
    from colmap_sdr import cli

    code = cli.main(["--log_level", "WARNING", "mapper", "--database_path", str(database),
                     "--image_path", str(database.parent.parent / "images"),
                     "--output_path", str(output), "--overwrite"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"no space left on {output}" in err, err


def test_an_overwrite_that_fails_writing_its_report_keeps_every_earlier_result(
        mapper_run, tmp_path, monkeypatch, capsys):
    # The plot cannot be written (a full disk, as Python reports it: no file name): the new
    # models and report were already written, the earlier ones must still be there.
    from colmap_sdr.pipeline import report

    database, earlier, _ = mapper_run
    output = tmp_path / "out"
    shutil.copytree(earlier, output)
    before = results(output)

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(report, "plot_top_view", full)
    overwrite_ends_on_a_full_disk(database, output, capsys)
    assert results(output) == before


# --- a full disk ---------------------------------------------------------------------------------


def no_space_below(monkeypatch, folder: Path) -> None:
    """Make ``os.statvfs`` report no free block on the file system of ``folder``."""
    real = os.statvfs
    inside = os.path.realpath(folder)

    def statvfs(path):
        result = real(path)
        if os.path.realpath(path).startswith(inside):
            values = list(result)
            values[3:6] = [0, 0, result.f_favail]  # f_bfree, f_bavail
            return os.statvfs_result(values)
        return result

    monkeypatch.setattr(os, "statvfs", statvfs)


def test_a_child_that_dies_on_a_full_disk_says_so(tmp_path, monkeypatch):
    from colmap_sdr.colmap.child import run_in_child
    from colmap_sdr.errors import ReconstructionError

    no_space_below(monkeypatch, tmp_path)
    with pytest.raises(ReconstructionError, match=f"no space left on {re.escape(str(tmp_path))}"):
        run_in_child(os.abort, what="aborting", log_base=tmp_path / ".pycolmap.log.")


def test_models_written_on_a_full_disk_are_not_taken_for_results(mapper_run, tmp_path,
                                                                  monkeypatch, capsys):
    # pycolmap's model writer does not report a failed write: a model cut short on a full disk
    # would pass for a result.
    database, earlier, _ = mapper_run
    output = tmp_path / "out"
    shutil.copytree(earlier, output)
    before = results(output)
    no_space_below(monkeypatch, output)
    overwrite_ends_on_a_full_disk(database, output, capsys)
    assert results(output) == before


def test_a_full_disk_during_extraction_is_one_sentence(images, tmp_path):
    small = tmp_path / "small"
    small.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", small],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a small file system here (not root?)")
    try:
        run = colmap_sdr("reconstruct", images, "--output_path", small / "out")
    finally:
        subprocess.run(["umount", small], capture_output=True)
    one_sentence(run, f"no space left on {small / 'out'}")


@pytest.mark.parametrize("command", ["mapper", "reconstruct"])
def test_a_dangling_symlink_as_the_output_path_is_named(mapper_project, images, tmp_path, command):
    link = tmp_path / "out"
    link.symlink_to(tmp_path / "nowhere")
    if command == "mapper":
        run = mapper(mapper_project, link)
    else:
        run = colmap_sdr("reconstruct", images, "--output_path", link)
    one_sentence(run, f"{link} is a dangling symbolic link to {tmp_path / 'nowhere'}")
    assert link.is_symlink() and not (tmp_path / "nowhere").exists()


def test_a_dangling_link_as_the_models_folder_is_named_before_any_work(images, tmp_path):
    output = tmp_path / "out"
    output.mkdir()
    (output / "sparse").symlink_to(tmp_path / "nowhere")
    run = colmap_sdr("reconstruct", images, "--output_path", output, "--overwrite")
    one_sentence(run, f"{output / 'sparse'} is a dangling symbolic link")
    # Refused before the features: no database was made.
    assert sorted(p.name for p in output.iterdir()) == ["sparse"]


# --- moving the results in: all or none ----------------------------------------------------------


def earlier_results(folder: Path) -> dict[str, str]:
    """A folder as an earlier run left it: a report, model 0 and model 1, and its manifest."""
    from colmap_sdr.colmap.manifest import write_manifest

    files = {"report.json": "{}", "report.txt": "old", "0/cameras.bin": "old 0",
             "0/images.bin": "old 0", "1/cameras.bin": "old 1"}
    for name, text in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(text)
    (folder / "1" / "mine.txt").write_text("the user's")
    write_manifest(folder, [folder / name for name in files])
    return state(folder)


def stage_new_results(staged) -> None:
    for name in ("report.json", "report.txt", "0/cameras.bin", "0/images.bin", "2/cameras.bin"):
        path = staged.staging / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"new {name}")


def test_a_move_that_fails_puts_every_earlier_result_back(tmp_path, monkeypatch):
    from colmap_sdr.colmap import staging

    folder = tmp_path / "out"
    folder.mkdir()
    before = earlier_results(folder)
    real = staging._move
    calls = []

    def fails_the_third(source, target):
        calls.append(target)
        if len(calls) == 3:
            raise PermissionError(errno.EACCES, "Permission denied", str(target))
        real(source, target)

    monkeypatch.setattr(staging, "_move", fails_the_third)
    with staging.staged_results(folder, model_folders="") as staged:
        stage_new_results(staged)
        with pytest.raises(PermissionError):
            staged.commit()
    assert len(calls) == 3 and state(folder) == before
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        [MANIFEST_NAME, "0", "1", "report.json", "report.txt"])


def test_results_moved_across_file_systems_arrive_whole(tmp_path, monkeypatch):
    from colmap_sdr.colmap import staging

    folder = tmp_path / "out"
    folder.mkdir()
    earlier_results(folder)
    real = os.replace

    def across(source, target):
        if str(source).startswith(str(staging)):
            raise OSError(errno.EXDEV, "Invalid cross-device link", str(source), None, str(target))
        real(source, target)

    monkeypatch.setattr(os, "replace", across)
    with staging.staged_results(folder, model_folders="") as staged:
        staging = staged.staging
        stage_new_results(staged)
        staged.commit()
    after = {k: (folder / k).read_text() for k in state(folder) if k != MANIFEST_NAME}
    assert after == {"report.json": "new report.json", "report.txt": "new report.txt",
                     "0/cameras.bin": "new 0/cameras.bin", "0/images.bin": "new 0/images.bin",
                     "2/cameras.bin": "new 2/cameras.bin", "1/mine.txt": "the user's"}
    assert json.loads((folder / MANIFEST_NAME).read_text())["files"] == [
        "0/cameras.bin", "0/images.bin", "2/cameras.bin", "report.json", "report.txt"]


def test_a_run_killed_while_moving_its_results_in_leaves_nothing_unowned(tmp_path):
    # SIGKILL half-way through the moves: the next commit takes every file either side of them
    # as its own (the manifest lists both), and leaves no hidden file behind.
    from colmap_sdr.colmap import manifest, staging

    folder = tmp_path / "out"
    folder.mkdir()
    earlier_results(folder)
    script = f"""
import os
from pathlib import Path
from colmap_sdr.colmap import staging
real, calls = staging._move, []
def killed(source, target):
    calls.append(target)
    if len(calls) == 3:
        os.kill(os.getpid(), 9)
    real(source, target)
staging._move = killed
with staging.staged_results(Path({str(folder)!r}), model_folders="") as staged:
    for name in ("report.json", "report.txt", "0/cameras.bin", "0/images.bin", "2/cameras.bin"):
        path = staged.staging / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("half")
    staged.commit()
"""
    killed = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert killed.returncode == -9, killed.stderr
    assert manifest.files_in_the_way(folder, model_folders="") == []
    with staging.staged_results(folder, model_folders="") as staged:
        stage_new_results(staged)
        staged.commit()
    after = {k: (folder / k).read_text() for k in state(folder) if k != MANIFEST_NAME}
    assert after == {"report.json": "new report.json", "report.txt": "new report.txt",
                     "0/cameras.bin": "new 0/cameras.bin", "0/images.bin": "new 0/images.bin",
                     "2/cameras.bin": "new 2/cameras.bin", "1/mine.txt": "the user's"}


def test_global_mapping_does_not_write_over_a_model_unless_asked(tmp_path):
    # pycolmap.global_mapping writes over output_path/<k>/; the drop-in refuses a folder that
    # holds a COLMAP model already, before any work, and replaces it with overwrite=True.
    import colmap_sdr

    output = tmp_path / "models"
    (output / "0").mkdir(parents=True)
    (output / "0" / "cameras.bin").write_bytes(b"the user's model")
    with pytest.raises(ValueError, match="already holds a COLMAP model"):
        colmap_sdr.global_mapping(tmp_path / "no.db", tmp_path, output)
    assert (output / "0" / "cameras.bin").read_bytes() == b"the user's model"
    with pytest.raises(ValueError, match="overwrite='yes'"):
        colmap_sdr.global_mapping(tmp_path / "no.db", tmp_path, output, overwrite="yes")
    database = tmp_path / "database.db"
    synthesize_database(database, relative_pose=True, num_frames=8, point2d_stddev_px=0.3)
    models = colmap_sdr.global_mapping(database, tmp_path, output, overwrite=True)
    assert pycolmap.Reconstruction(output / "0").num_reg_images() == models[0].num_reg_images()


def test_pycolmap_imported_before_colmap_sdr_costs_the_plot_not_the_run(tmp_path):
    # Imported first, pycolmap's own zlib would make Pillow's PNG encoder abort the process
    # (docs/reliability.md): the run writes everything but cameras.png, and says why.
    database = tmp_path / "database.db"
    synthesize_database(database, relative_pose=True, num_frames=8, point2d_stddev_px=0.3)
    code = (
        "import pycolmap\n"
        "import colmap_sdr\n"
        f"colmap_sdr.map_database({str(database)!r}, {str(tmp_path)!r}, {str(tmp_path / 'out')!r})\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "out" / "0" / "cameras.bin").is_file()
    assert (tmp_path / "out" / "report.json").is_file()
    assert not (tmp_path / "out" / "cameras.png").exists()
