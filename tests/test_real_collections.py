"""The hard real collections of issue 12, end to end on their cached databases (slow).

The databases are those of ``scripts/bench_real.py`` (``data/<set>/database.db``, built on its
first run); a test is skipped when its database is not there. The bounds leave a margin over
what BENCHMARKS.md ("Real collections and a synthetic set (issue 25)") measured.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from colmap_sdr.evaluation.datasets import load_middlebury_ground_truth
from colmap_sdr.evaluation.evaluate import evaluate_reconstruction
from colmap_sdr.evaluation.poses import CameraPoses
from colmap_sdr.pipeline.mapper import run_mapper

from helpers import REPO_ROOT, digest, mapper_options

DATASETS = REPO_ROOT.parent / "shared" / "datasets"

pytestmark = pytest.mark.slow


def database_of(name: str):
    path = REPO_ROOT / "data" / name / "database.db"
    if not path.is_file():
        pytest.skip(f"{path} is built by scripts/bench_real.py")
    return path


def test_dino_gives_one_accurate_model_of_every_view():
    """363 views of an untextured object: one model, every view, GLOMAP's accuracy (measured
    363 / 363, median centre error 1.46 mm, largest 5.7 mm, rotation 0.16 deg; GLOMAP 1.83 mm,
    7.0 mm, 0.195 deg). With the tracks of the rotation-inlier pairs only, two views whose
    pairs were all 8-40 deg off the truth were solved 12 cm off, the rest as now."""
    folder = DATASETS / "middlebury" / "dino"
    result = run_mapper(database_of("dino"), folder, mapper_options(extract_colors=False))
    assert len(result.reconstructions) == 1
    model = result.reconstructions[0]
    assert model.num_reg_images() >= 360
    truth = CameraPoses.from_poses(load_middlebury_ground_truth(folder / "dino_par.txt"))
    errors = evaluate_reconstruction(model, truth)
    assert np.median(errors.centre_errors_m) < 0.0025
    assert np.max(errors.centre_errors_m) < 0.015
    assert np.median(errors.rotation_errors_deg) < 0.3


def test_kitti_forward_driving_gives_one_model_of_every_frame():
    """51 frames of forward driving (nearly collinear centres): one model with every frame
    (measured 51 / 51, median centre error 23.6 mm; GLOMAP 21.8 mm)."""
    folder = DATASETS / "kitti" / "clip_1"
    result = run_mapper(database_of("kitti-clip_1"), folder / "image_l",
                        mapper_options(extract_colors=False))
    assert len(result.reconstructions) == 1
    model = result.reconstructions[0]
    assert model.num_reg_images() == 51
    report = result.report.models[0]
    assert report.repositioned and report.location_problems
    names = sorted(p.name for p in (folder / "image_l").iterdir())
    poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    truth = CameraPoses.from_centres({name: poses[k][:, 3] for k, name in enumerate(names)})
    errors = evaluate_reconstruction(model, truth)
    assert np.median(errors.centre_errors_m) < 0.035


@pytest.mark.parametrize(("signum", "returncode"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_during_bundle_adjustment_stops_the_mapper_at_once(tmp_path, signum,
                                                                    returncode):
    """Ctrl-C or SIGTERM while dino's bundle adjustment runs (one C++ call of 30 to 45 s per
    round, measured) ends the run within seconds, with one sentence and the input untouched."""
    database = database_of("dino")
    before = digest(database)
    output = tmp_path / "out"
    process = subprocess.Popen(
        [sys.executable, "-m", "colmap_sdr.cli", "mapper", "--database_path", database,
         "--image_path", DATASETS / "middlebury" / "dino", "--output_path", output],
        stderr=subprocess.PIPE, text=True)
    seen = []
    for line in process.stderr:
        seen.append(line)
        if "stage triangulation ... done" in line:
            break
    time.sleep(3.0)  # inside the first round
    process.send_signal(signum)
    start = time.monotonic()
    _, rest = process.communicate(timeout=120)
    err = "".join(seen) + rest
    assert time.monotonic() - start < 5, err
    assert process.returncode == returncode, err
    assert "bundle_adjustment ... done" not in err
    assert rest.strip().splitlines()[-1].startswith("colmap-sdr: "), err
    assert digest(database) == before
    assert not list(output.glob("[0-9]*"))  # no model written
    assert subprocess.run(["pgrep", "-f", "colmap_sdr.colmap.child"], capture_output=True,
                          text=True).stdout.strip() == ""
