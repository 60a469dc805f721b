import signal
from pathlib import Path

import numpy as np
import pytest
from helpers import synthesize_database

# A suite started in the background of a script (nohup ... &) inherits SIGINT ignored, and so
# would every process a test starts; the Ctrl-C tests need Python's own handler.
signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def _seed_everything():
    """Seed numpy's global generator and pycolmap so every test is reproducible."""
    np.random.seed(0)
    try:
        import pycolmap

        pycolmap.set_random_seed(0)
    except (ImportError, AttributeError):
        pass
    yield


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def mapper_project(tmp_path) -> Path:
    """A synthetic 8-image COLMAP database at ``tmp_path/project/database.db`` (0.3 px noise)
    beside an empty ``tmp_path/images``: what ``colmap-sdr mapper`` tests run on."""
    path = tmp_path / "project" / "database.db"
    path.parent.mkdir()
    synthesize_database(path, relative_pose=True, num_frames=8, point2d_stddev_px=0.3)
    (tmp_path / "images").mkdir()
    return path


# --- rendered images and runs on them, shared by the modules that need the same setup ----------

SCENE_NUM_IMAGES = 6


@pytest.fixture(scope="session")
def scene_images(tmp_path_factory) -> Path:
    """Six rendered synthetic images (seed 5), never modified: tests that change the folder
    copy it first."""
    from colmap_sdr.colmap.demo_scene import synthesize_scene

    folder = tmp_path_factory.mktemp("scene6") / "images"
    synthesize_scene(folder, num_images=SCENE_NUM_IMAGES, random_seed=5)
    return folder


@pytest.fixture(scope="session")
def api_run(scene_images, tmp_path_factory):
    """One ``reconstruct()`` run with the default options on ``scene_images``: its output folder
    and returned models. Read only; tests that change it work on a copy."""
    from colmap_sdr.pipeline.reconstruct import reconstruct

    output = tmp_path_factory.mktemp("api_run") / "out"
    return output, reconstruct(scene_images, output)


@pytest.fixture(scope="session")
def cli_run(scene_images, tmp_path_factory) -> Path:
    """One ``colmap-sdr reconstruct`` (a subprocess, default options) on ``scene_images``: the
    output folder an earlier run wrote. Read only; tests that change it copy it first."""
    import subprocess
    import sys

    output = tmp_path_factory.mktemp("cli_run") / "out"
    run = subprocess.run([sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING",
                          "reconstruct", str(scene_images), "--output_path", str(output)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    return output


@pytest.fixture(scope="session")
def mapper_run(tmp_path_factory):
    """One ``colmap-sdr mapper`` (a subprocess, default options) on a synthetic 8-image database
    as ``mapper_project`` makes it: the database, the output folder and the finished process.
    Read only; tests that change the folder copy it first."""
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("mapper_run")
    database = root / "project" / "database.db"
    database.parent.mkdir()
    synthesize_database(database, relative_pose=True, num_frames=8, point2d_stddev_px=0.3)
    (root / "images").mkdir()
    output = root / "out"
    result = subprocess.run(
        [sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING", "mapper",
         "--database_path", str(database), "--image_path", str(root / "images"),
         "--output_path", str(output)], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    return database, output, result
