"""Unknown intrinsics (issue 12, deliverable 4): our mapper with and without the focal-length
calibration of cameras without a prior, and GLOMAP with and without pycolmap's own
``calibrate_view_graph`` first, on databases of real sets stripped of their K.

Variants: ``ours`` (default options: calibrated when the pairs see the focal length, see
``colmap_sdr.colmap.calibration``), ``ours-no-calibration`` (``calibrate_unknown_focal=False``),
``ours-forced`` (the calibration used even when the observability check rejects it),
``glomap`` (``pycolmap.global_mapping``) and ``glomap-calibrated`` (``calibrate_view_graph``
on the copy, then ``global_mapping``, as pycolmap's documentation suggests).

Each run maps its own snapshot of the database (an SQLite backup into a temporary folder), in
this process, with random_seed 0. With ``--strip`` the database's known camera is replaced by
COLMAP's guess without EXIF (SIMPLE_RADIAL, focal 1.2 * max(width, height), principal point at
the centre, no prior) and every matched pair is verified again with it, as COLMAP's matcher
would have (the features and matches do not depend on K). Measured per run: registered images
of the largest model, models, median centre and rotation errors of the largest model after the
least-squares similarity to the ground truth
(``colmap_sdr.evaluation.evaluate.evaluate_reconstruction``), the focal length of the
calibration and the one the largest model ends with (medians over cameras), against the true
one (mean of fx and fy of the set's K).

Usage, from the repository root (under the shared benchmark lock)::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_focal_calibration.py \\
        --set templeSparseRing data/templeSparseRing-noK/database.db /tmp/temple_noK/database.db
    flock /tmp/colmap_sdr_bench.lock python scripts/bench_focal_calibration.py \\
        --set fountain-P11 --strip data/fountain-P11/database.db
"""

from __future__ import annotations

import argparse
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))
DATASETS = REPO_ROOT.parent / "shared" / "datasets"
# Set name -> (image folder, ground-truth folder or file, file of the true K).
SETS = {
    "templeSparseRing": (DATASETS / "middlebury/templeSparseRing",
                         DATASETS / "middlebury/templeSparseRing/templeSR_par.txt",
                         DATASETS / "middlebury/templeSparseRing/templeSR_par.txt"),
    "fountain-P11": (DATASETS / "strecha/fountain-P11/images", DATASETS / "strecha/fountain-P11",
                     DATASETS / "strecha/fountain-P11/images/K.txt"),
    "Herz-Jesus-P25": (DATASETS / "strecha/Herz-Jesus-P25/images",
                       DATASETS / "strecha/Herz-Jesus-P25",
                       DATASETS / "strecha/Herz-Jesus-P25/images/K.txt"),
}
VARIANTS = ("ours", "ours-no-calibration", "ours-forced", "glomap", "glomap-calibrated")


def true_focal_px(path: Path) -> float:
    """Mean of fx and fy of a K.txt (3 x 3) or of the first camera of a *_par.txt file."""
    if path.name == "K.txt":
        k = np.loadtxt(path).reshape(3, 3)
    else:
        rows = [line.split() for line in path.read_text().splitlines()[1:] if line.strip()]
        k = np.array(rows[0][1:10], dtype=float).reshape(3, 3)
    return float((k[0, 0] + k[1, 1]) / 2)


def reference_of(path: Path):
    from colmap_sdr.evaluation.datasets import load_middlebury_ground_truth
    from colmap_sdr.evaluation.evaluate import CameraPoses, load_reference

    if path.suffix == ".txt":
        return CameraPoses.from_poses(load_middlebury_ground_truth(path))
    return load_reference(path)


def snapshot(database: Path, target: Path) -> Path:
    """A consistent copy of ``database`` (read-only source, -wal included)."""
    with sqlite3.connect(f"file:{database.resolve()}?mode=ro", uri=True) as source, \
            sqlite3.connect(target) as copy:
        source.backup(copy)
    source.close()
    copy.close()
    return target


def strip_intrinsics(database: Path) -> None:
    """Replace every camera by COLMAP's no-EXIF guess and verify every matched pair again."""
    import pycolmap

    with pycolmap.Database.open(database) as db:
        guesses = {}
        for camera in db.read_all_cameras():
            guess = pycolmap.Camera.create_from_model_name(
                camera.camera_id, "SIMPLE_RADIAL", 1.2 * max(camera.width, camera.height),
                camera.width, camera.height)
            guess.has_prior_focal_length = False
            db.update_camera(guess)
            guesses[camera.camera_id] = guess
        camera_of = {image.image_id: guesses[image.camera_id] for image in db.read_all_images()}
        points = {i: np.asarray(db.read_keypoints(i), dtype=np.float64)[:, :2] for i in camera_of}
        options = pycolmap.TwoViewGeometryOptions()  # as colmap_sdr.colmap.features verifies
        options.compute_relative_pose = True
        options.ransac.random_seed = 0
        for pair_id, matches in zip(*db.read_all_matches()):
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            geometry = pycolmap.estimate_two_view_geometry(
                camera_of[a], points[a], camera_of[b], points[b], matches, options)
            if db.exists_two_view_geometry(a, b):
                db.update_two_view_geometry(a, b, geometry)
            else:
                db.write_two_view_geometry(a, b, geometry)


def run_variant(variant: str, database: Path, images: Path,
                work: Path) -> tuple[list, dict, float]:
    """Models (largest first), the calibration's report and the wall time of one variant."""
    import pycolmap

    from colmap_sdr.colmap import calibration as module
    from colmap_sdr.pipeline.mapper import run_mapper
    from colmap_sdr.pipeline.options import MapperOptions

    start = time.perf_counter()
    calibration: dict = {}
    if variant.startswith("ours"):
        options = MapperOptions.from_dict({
            "random_seed": 0, "refinement": {"extract_colors": False},
            "calibrate_unknown_focal": variant != "ours-no-calibration"})
        limit = module._MIN_OBSERVABILITY
        module._MIN_OBSERVABILITY = 0.0 if variant == "ours-forced" else limit
        try:
            result = run_mapper(database, images, options)
        finally:
            module._MIN_OBSERVABILITY = limit
        models = list(result.reconstructions.values())
        calibration = dict(result.report.focal_calibration)
        # The SDR's centres of the main model before bundle adjustment (its own frame).
        located = [e["image_name"] for e in result.report.posed_images
                   if e["model"] == 0 and e["posed_by"] != "resection"]
        calibration["sdr"] = (located, np.array([result.sdr_locations[n] for n in located]))
    else:
        if variant == "glomap-calibrated":
            options = pycolmap.ViewGraphCalibrationOptions()
            options.random_seed = 0
            before = {c.camera_id: c.mean_focal_length() for c in _cameras(database)}
            ok = pycolmap.calibrate_view_graph(database, options)
            after = {c.camera_id: c.mean_focal_length() for c in _cameras(database)}
            calibration = {"outcome": "calibrated" if ok else "failed", "cameras": [
                {"camera_id": k, "focal_before_px": before[k], "focal_after_px": after[k]}
                for k in before]}
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed = 0
        output = work / "sparse"
        output.mkdir()
        models = list(pycolmap.global_mapping(database, images, output, options).values())
    models.sort(key=lambda r: r.num_reg_images(), reverse=True)
    return models, calibration, time.perf_counter() - start


def _cameras(database: Path) -> list:
    import pycolmap

    with pycolmap.Database.open(database) as db:
        return db.read_all_cameras()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("databases", nargs="+", type=Path)
    parser.add_argument("--set", choices=sorted(SETS), default="templeSparseRing")
    parser.add_argument("--strip", action="store_true",
                        help="replace the known camera by COLMAP's guess and verify again")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    args = parser.parse_args()

    import pycolmap

    from colmap_sdr.evaluation.evaluate import CameraPoses, evaluate_reconstruction

    pycolmap.logging.minloglevel = 1
    images, truth_path, k_path = SETS[args.set]
    reference = reference_of(truth_path)
    print(f"{args.set}: true focal {true_focal_px(k_path):.1f} px; {len(reference)} images\n")
    print("| database | mapper | calibration (observability) | reg. (largest) | models | "
          "median centre err | median rot. err (deg) | SDR centre err before BA | "
          "calibrated focal (px) | final focal (px) | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for database in args.databases:
        name = f"{database}{' (stripped)' if args.strip else ''}"
        for variant in args.variants:
            with tempfile.TemporaryDirectory(prefix="bench_focal_") as folder:
                copy = snapshot(database, Path(folder) / "database.db")
                if args.strip:
                    strip_intrinsics(copy)
                try:
                    models, calibration, seconds = run_variant(variant, copy, images,
                                                               Path(folder))
                except Exception as exc:  # noqa: BLE001 - a failure is a row
                    print(f"| {name} | {variant} | | failed: {type(exc).__name__}: "
                          f"{str(exc).splitlines()[0][:80]} ||||||||", flush=True)
                    continue
            calibrated = [c["focal_after_px"] for c in calibration.get("cameras", [])]
            calibrated_text = (f"{np.median(calibrated):.0f} (median of {len(calibrated)})"
                               if calibrated else "-")
            status = calibration.get("outcome", "-")
            if status in ("calibrated", "unobservable") and "observability" in calibration:
                status += f" ({calibration['observability']:.2f})"
            row = f"| {name} | {variant} | {status} |"
            sdr = "-"
            if "sdr" in calibration and len(calibration["sdr"][0]) >= 3:
                names, centres = calibration["sdr"]
                error = evaluate_reconstruction(CameraPoses(names, centres), reference)
                sdr = f"{error.median_centre_error_m:.4f}"
            if not models:
                print(f"{row} 0 | 0 | - | - | {sdr} | {calibrated_text} | - | {seconds:.0f} |")
                continue
            largest = models[0]
            result = evaluate_reconstruction(largest, reference)
            registered = {largest.images[i].camera_id for i in largest.reg_image_ids()}
            focal = np.median([largest.cameras[c].mean_focal_length() for c in registered])
            print(f"{row} {largest.num_reg_images()} / {len(reference)} | {len(models)} | "
                  f"{result.median_centre_error_m:.4f} | "
                  f"{result.median_rotation_error_deg:.2f} | {sdr} | {calibrated_text} | "
                  f"{focal:.0f} | "
                  f"{seconds:.0f} |", flush=True)


if __name__ == "__main__":
    main()
