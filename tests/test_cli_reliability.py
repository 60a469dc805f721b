"""The command line under a hostile user (issue 11): one run per output folder, Ctrl-C and
SIGTERM, file-system errors and unexpected exceptions end in one sentence and the right exit
code, and a model that should not be trusted says so. The CLI cases run in a subprocess."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from filelock import FileLock

from colmap_sdr import cli
from colmap_sdr.colmap.output import LOCK_NAME
from colmap_sdr.core.status import Status
from colmap_sdr.pipeline.mapper_report import model_problems

COMMAND = [sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING"]


def run(*args: str | Path) -> subprocess.CompletedProcess:
    return subprocess.run([*COMMAND, *map(str, args)], capture_output=True, text=True, timeout=300)


def one_sentence(err: str, *parts: str) -> None:
    err = err.strip()
    assert err.startswith("colmap-sdr:") and len(err.splitlines()) == 1, err
    for part in parts:
        assert part in err, err


def mapper_args(database: Path, output: Path, *extra: str) -> list[str | Path]:
    return ["mapper", "--database_path", database, "--image_path", database.parent.parent / "images",
            "--output_path", output, *extra]


def test_a_second_run_into_a_busy_folder_is_refused(mapper_project, tmp_path):
    database = mapper_project
    output = tmp_path / "out"
    output.mkdir()
    with FileLock(output / LOCK_NAME, timeout=0):  # as the first run holds it
        busy = run(*mapper_args(database, output, "--overwrite"))
    assert busy.returncode == 2
    one_sentence(busy.stderr, "another colmap-sdr run is writing to")
    assert sorted(p.name for p in output.iterdir()) == [LOCK_NAME]
    # Once the first run is done the folder is free again, and the lock file alone does not
    # make it "not empty".
    assert run(*mapper_args(database, output)).returncode == 0


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_end_the_demo_at_once(signum):
    # The demo writes nothing and solves in long numerical calls, where a Python handler
    # would wait for the call to return (a 9999-camera demo ignored SIGTERM for ten minutes):
    # both signals take their default action. The runs that write (reconstruct, mapper) end
    # with one sentence (tests/test_refused_inputs.py, tests/test_rerun_changes.py).
    process = subprocess.Popen([*COMMAND, "demo", "--num_images", "3000"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    for line in process.stdout:
        if line.startswith("Synthetic problem"):
            break
    time.sleep(1.0)
    process.send_signal(signum)
    start = time.monotonic()
    process.communicate(timeout=120)
    assert process.returncode == -signum
    assert time.monotonic() - start < 5


def test_an_output_folder_under_a_file_is_one_sentence(mapper_project, tmp_path):
    database = mapper_project
    (tmp_path / "a_file").write_text("not a folder")
    result = run(*mapper_args(database, tmp_path / "a_file" / "out"))
    assert result.returncode == 2
    one_sentence(result.stderr, "a_file")


def test_an_unwritable_json_path_is_one_sentence(mapper_run, tmp_path):
    _, output, _ = mapper_run
    # A folder where the JSON file should go: an OSError that is not a missing file.
    (tmp_path / "errors.json").mkdir()
    result = run("evaluate", "--reconstruction", output / "0", "--reference", output / "0",
                 "--json_path", tmp_path / "errors.json")
    assert result.returncode == 2
    one_sentence(result.stderr, "errors.json", "is a directory")


def test_an_unexpected_error_is_one_sentence_and_a_log(monkeypatch, capsys, tmp_path):
    def broken(args):
        raise RuntimeError("something no check foresaw")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    monkeypatch.setattr(parser._subparsers._group_actions[0].choices["demo"], "_defaults",
                        {"func": broken})
    assert cli.main(["demo"]) == 1
    err = capsys.readouterr().err
    one_sentence(err, "unexpected RuntimeError: something no check foresaw", "the traceback is in")
    log = Path(err.strip().rsplit(" ", 1)[-1])
    assert "Traceback" in log.read_text() and "something no check foresaw" in log.read_text()
    log.unlink()


def test_a_suspect_model_is_not_reported_like_a_good_one(mapper_run, tmp_path):
    database, good_output, good = mapper_run
    # One ADM iteration cannot converge: the location solve ends at its iteration limit, and
    # with the fallback off (it would solve the centres again from the points) the doubt stays.
    config = tmp_path / "one_iteration.toml"
    config.write_text('[mapper]\nlocation_fallback = "none"\n[mapper.locations]\nsolver = "admm"\n'
                      '[mapper.locations.admm]\nmax_iterations = 1\n')
    output = tmp_path / "out"
    result = run(*mapper_args(database, output, "--config", config))
    assert result.returncode == 0
    assert result.stdout.strip().splitlines()[-1] == (
        "model 0 is SUSPECT: the location solve ended MAX_ITERATIONS")
    model = json.loads((output / "report.json").read_text())["mapper"]["models"][0]
    assert model["verdict"] == "suspect"
    assert "SUSPECT" in (output / "report.txt").read_text()
    # The same database with the default options (the shared run): a good model, said so.
    assert "SUSPECT" not in good.stdout
    assert json.loads((good_output / "report.json").read_text())["mapper"]["models"][0]["verdict"] == "good"


def test_model_problems():
    assert model_problems(10, Status.SOLVED, True) == []
    assert model_problems(10, Status.SOLVED, None) == []  # LS: no certificate to fail
    assert model_problems(0, Status.PARTIAL, False) == [
        "no 3D points", "the location solve ended PARTIAL", "the SDR optimum is not certified"]


@pytest.mark.parametrize(
    ("params", "model", "message"),
    [
        ("700,700,400,266", None, "needs its camera_model (--camera_model): 4 numbers fit"),
        ("700,700,400", "PINHOLE", "PINHOLE takes 4 comma-separated numbers (fx, fy, cx, cy)"),
        ("700,nan,400,266", "PINHOLE", "holds a value that is not finite"),
        ("700,700,400,inf", "PINHOLE", "holds a value that is not finite"),
        ("-700,700,400,266", "PINHOLE", "must be at least 1 px"),
        ("0,400,266,0", "SIMPLE_RADIAL", "must be at least 1 px"),
        ("1e-300,1e-300,512,341", "PINHOLE", "must be at least 1 px"),
    ],
)
def test_known_intrinsics_that_fit_no_model_are_refused_before_any_work(tmp_path, params, model, message):
    images = tmp_path / "images"
    images.mkdir()
    args = ["reconstruct", images, "--output_path", tmp_path / "out", f"--camera_params={params}"]
    result = run(*args, *(["--camera_model", model] if model else []))
    assert result.returncode == 2
    one_sentence(result.stderr, message)
    assert not (tmp_path / "out").exists()


def test_two_reconstruct_runs_give_the_same_cameras(scene_images, cli_run, tmp_path):
    # Same input, same output: the default random_seed seeds every RANSAC of the verification
    # and of the mapper, so two runs on the same images agree up to the order in which Ceres'
    # threads add up the bundle adjustment's costs (docs/reliability.md, "Same input, same
    # output"; measured up to 1.5e-10 under load, where an unseeded verification moved the
    # poses by a quarter of their error against the truth). The first run is the shared
    # ``cli_run`` (the same command on the same images), the second runs here.
    import numpy as np
    import pycolmap

    assert run("reconstruct", scene_images, "--output_path", tmp_path / "b").returncode == 0
    poses = []
    for folder in (cli_run, tmp_path / "b"):
        model = pycolmap.Reconstruction(folder / "sparse" / "0")
        poses.append({im.name: im.cam_from_world().matrix() for im in model.images.values()})
    assert poses[0].keys() == poses[1].keys() and len(poses[0]) == 6
    for image, pose in poses[0].items():
        np.testing.assert_allclose(pose, poses[1][image], rtol=0, atol=1e-8)
    # A given seed is recorded: a rerun into the second folder (its features are reused, only
    # the verification and the mapper run again with the new seed).
    seeded = run("reconstruct", scene_images, "--output_path", tmp_path / "b", "--random_seed", "7",
                 "--overwrite")
    assert seeded.returncode == 0
    report = json.loads((tmp_path / "b" / "report.json").read_text())
    assert report["inputs"]["options"]["mapper"]["random_seed"] == 7


@pytest.mark.parametrize("damage", ["no keypoints", "keypoints cut short"])
def test_matches_past_an_images_keypoints_are_one_sentence(mapper_project, tmp_path, damage):
    import sqlite3

    from helpers import cut_keypoints, digest

    database = mapper_project
    if damage == "no keypoints":
        with sqlite3.connect(database) as connection:
            connection.execute("DELETE FROM keypoints WHERE image_id = 1")
        connection.close()
    else:
        cut_keypoints(database, 2, keep=5)
    before = digest(database)
    result = run(*mapper_args(database, tmp_path / "out"))
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, "the database is inconsistent", "keypoints")
    assert digest(database) == before


@pytest.fixture
def read_only_folder(tmp_path):
    """A folder on a read-only bind mount (needs the rights to mount; skipped without them)."""
    source, mount = tmp_path / "source", tmp_path / "read_only"
    source.mkdir()
    mount.mkdir()
    bind = subprocess.run(["mount", "--bind", source, mount], capture_output=True)
    if bind.returncode != 0:
        pytest.skip("cannot bind-mount here (not root?)")
    try:
        if subprocess.run(["mount", "-o", "remount,bind,ro", mount], capture_output=True).returncode:
            pytest.skip("cannot remount read-only here")
        yield mount
    finally:
        subprocess.run(["umount", mount], capture_output=True)


@pytest.mark.parametrize("where", [".", "out"])
def test_a_read_only_output_is_one_sentence(mapper_project, read_only_folder, where):
    output = read_only_folder / where
    result = run(*mapper_args(mapper_project, output))
    assert result.returncode == 2
    one_sentence(result.stderr, "read-only file system")


@pytest.mark.parametrize(
    ("sql", "message"),
    [("UPDATE images SET camera_id = 99 WHERE image_id = 2", "has camera_id 99, which the cameras table does not hold"),
     ("DELETE FROM images WHERE image_id = 5", "refers to image_id 5, which the images table does not hold"),
     ("UPDATE cameras SET params = zeroblob(32) WHERE camera_id = 1", "has the focal length f = 0")],
    ids=["camera missing", "image deleted", "focal length 0"],
)
def test_a_database_record_pycolmap_trips_over_is_one_sentence(mapper_project, tmp_path, sql, message):
    import sqlite3
    from contextlib import closing

    database = mapper_project
    with closing(sqlite3.connect(database)) as connection:
        connection.execute(sql)
        connection.commit()
    result = run(*mapper_args(database, tmp_path / "out"))
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, message)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("text", "message"),
    [("mapper = 5\n", "[mapper] must be a table, got 5"),
     ("[mapper.refinement]\nba_max_num_iterations = 9999999999999999\n",
      "mapper.refinement.ba_max_num_iterations=9999999999999999 but expected an integer")],
    ids=["scalar for a table", "integer too large"],
)
def test_a_bad_configuration_is_one_sentence_before_any_work(mapper_project, tmp_path, text, message):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    # --random_seed sets a key of [mapper] as well: the file's value must not be dropped for it.
    result = run(*mapper_args(mapper_project, tmp_path / "out", "--config", config,
                              "--random_seed", "1"))
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, message)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("flag", "value", "message"),
    [("--outlier_probability", "2", "--outlier_probability=2.0 but expected a number in [0, 1]"),
     ("--noise_sigma", "-1", "--noise_sigma=-1.0 but expected a number in [0, 10]"),
     ("--average_degree", "nan", "--average_degree=nan but expected None or a number > 0")],
)
def test_demo_flags_out_of_range_are_one_sentence(flag, value, message):
    result = run("demo", "--num_images", "8", flag, value)
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, message)
    assert "Synthetic problem" not in result.stdout


@pytest.mark.parametrize(("flag", "value"), [("--num_images", "99999999"), ("--num_images", "3"),
                                             ("--random_seed", "-1"), ("--noise_sigma", "1e308")])
def test_the_location_demo_names_a_flag_out_of_range(flag, value):
    result = run("demo", flag, value)
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, flag)


def test_demo_num_images_belongs_to_the_demo(tmp_path):
    (tmp_path / "images").mkdir()
    result = run("reconstruct", tmp_path / "images", "--output_path", tmp_path / "out",
                 "--demo_num_images", "5")
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, "--demo_num_images", "--demo")
    result = run("reconstruct", "--demo", "--demo_num_images", "3")
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, "--demo_num_images=3", "4 to")
    assert not (tmp_path / "out").exists()


def test_an_output_folder_the_system_will_not_make_is_one_sentence(mapper_project, tmp_path):
    # /proc takes no new folder: the OS's own error, worded as the others (path first).
    result = run(*mapper_args(mapper_project, Path("/proc/colmap_sdr_out")))
    assert result.returncode == 2
    one_sentence(result.stderr, "/proc/colmap_sdr_out: ")
    assert "[Errno" not in result.stderr
