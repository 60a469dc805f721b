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
