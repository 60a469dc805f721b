"""Multi-camera rigs beside COLMAP's global mapper (issue 28): is every frame in one model, is
the rig's baseline kept, is the model metric?

Each case is a ``pycolmap.synthesize_dataset`` database with one rig of N cameras (known
intrinsics as focal priors, relative poses stored, ``sensor_from_rig_translation_stddev``
0.3 so that the sensors stand tenths of a unit apart, 1 px keypoint noise), written to
``data/rigs-<case>/`` (git-ignored). Our mapper and GLOMAP (``pycolmap.global_mapping``) run
in child processes on copies of it. Per model: registered images, the median centre error
after the least-squares similarity to the truth, that similarity's scale (1 for a metric
model), and the ratio of the output's sensor baselines (``sensor_from_rig`` of the non-
reference sensors) to the truth's (1 when the rig is kept as calibrated).

Usage::

    python scripts/bench_rigs.py
    python scripts/bench_rigs.py --cases stereo --no_write
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, publish  # noqa: E402
from _mapper_runs import REPO_ROOT, run_mapper_on_copy  # noqa: E402

# Cameras per rig and frames per case.
CASES = {"stereo": (2, 40), "six-camera": (6, 25)}
MAPPERS = {"ours": "colmap-sdr", "glomap": "pycolmap.global_mapping (GLOMAP)"}


def synthesize_rig_database(case: str) -> tuple[Path, Path]:
    """The case's database and its truth model (built once, then reused)."""
    import pycolmap

    folder = REPO_ROOT / "data" / f"rigs-{case}"
    database, truth = folder / "database.db", folder / "truth"
    if database.is_file() and truth.is_dir():
        return database, truth
    folder.mkdir(parents=True, exist_ok=True)
    database.unlink(missing_ok=True)
    cameras, frames = CASES[case]
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, cameras, frames
    options.num_points3D = 1000
    options.camera_has_prior_focal_length = True
    options.two_view_geometry_has_relative_pose = True
    options.sensor_from_rig_translation_stddev = 0.3
    with pycolmap.Database.open(database) as opened:
        reconstruction = pycolmap.synthesize_dataset(options, opened)
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = 1.0
        pycolmap.synthesize_noise(noise, reconstruction, opened)
    truth.mkdir(exist_ok=True)
    reconstruction.write(truth)
    (folder / "images").mkdir(exist_ok=True)
    return database, truth


def baselines(reconstruction) -> np.ndarray:
    """Distances of every non-reference sensor's centre from its rig's reference sensor."""
    out = []
    for rig in reconstruction.rigs.values():
        for sensor in rig.non_ref_sensors:
            out.append(np.linalg.norm(rig.sensor_from_rig(sensor).translation))
    return np.array(out)


def evaluate(model, truth) -> list[object]:
    from colmap_sdr.evaluation.evaluate import evaluate_reconstruction
    from colmap_sdr.evaluation.poses import CameraPoses

    result = evaluate_reconstruction(model, CameraPoses.from_reconstruction(truth))
    ratio = baselines(model) / baselines(truth)
    return [f"{model.num_reg_images()} / {truth.num_reg_images()}",
            f"{np.median(result.centre_errors_m):.3g}", f"{result.similarity.scale:.4f}",
            f"{np.median(ratio):.4f}" if ratio.size else "-"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    parser.add_argument("--num_threads", type=int, default=os.cpu_count())
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    import pycolmap

    rows = []
    for case in args.cases:
        database, truth_path = synthesize_rig_database(case)
        truth = pycolmap.Reconstruction(truth_path)
        with tempfile.TemporaryDirectory(prefix=f"bench_rigs_{case}_") as work:
            for index, mapper in enumerate(MAPPERS):
                run = run_mapper_on_copy(mapper, database, database.parent / "images",
                                         Path(work) / str(index), args.num_threads)
                if run.failure or not run.models:
                    cells = [run.failure or "no model", "", "", ""]
                else:
                    cells = evaluate(run.models[0], truth)
                rows.append([case, MAPPERS[mapper], len(run.models), *cells,
                             f"{run.seconds:.1f}" if run.seconds else "-"])
                print(rows[-1], flush=True)
    body = (
        "`pycolmap.synthesize_dataset`, one rig (stereo: 2 cameras, 40 frames; six-camera: 6 "
        "cameras, 25 frames), 1000 points, known intrinsics, relative poses stored, "
        "sensor_from_rig_translation_stddev 0.3, 1 px keypoint noise, random_seed 0. Default "
        f"options, {args.num_threads} threads, each mapper in a child process on its own copy. "
        "Errors of the largest model after the least-squares similarity of its centres to the "
        "truth; 'scale' is that similarity's (1: metric); 'baseline ratio' is the median over "
        "the non-reference sensors of the output's sensor_from_rig distance over the truth's.\n\n"
        + markdown_table(["case", "mapper", "models", "registered (largest / images)",
                          "centre err median", "similarity scale", "baseline ratio",
                          "mapper s"], rows)
    )
    publish("rigs", "Multi-camera rigs beside COLMAP's global mapper (issue 28)", body,
            write=not args.no_write)


if __name__ == "__main__":
    main()
