"""Multi-camera rigs beside COLMAP's global mapper (issue 28): is every frame in one model, is
the rig's calibration kept (or, unknown, recovered), is the model metric?

Synthetic cases are ``pycolmap.synthesize_dataset`` databases with one rig of N cameras (known
intrinsics as focal priors, relative poses stored, ``sensor_from_rig_translation_stddev`` 0.3
so that the sensors stand tenths of a unit apart, 1 px keypoint noise), written to
``data/rigs-<case>/`` (git-ignored); the ``-unknown`` cases are copies whose rigs table leaves
every non-reference sensor pose unknown. The dino cases are real images, a stereo rig built
from a calibrated set: the Middlebury dino views 2-49 are one ring whose consecutive views
stand in the same relative pose (to 1e-8 and 1e-6 deg in the ground truth), so views 2k and
2k + 1 are the left and right images of one frame (24 frames, the right camera's pose in the
rig from the truth). ``dino-stereo`` is the whole set (363 views) on the database of
``bench_real.py``, the 24 frames written into a copy of it and the other 315 views one frame
each (a third camera of the same K). ``dino-ring-stereo`` is the ring alone, in
``data/rigs-dino-ring-stereo/images/{left,right}/`` as links to the dataset, set up by
``colmap-sdr``'s own rig configuration (``ExtractionOptions.rig_config_path``) with known
PINHOLE intrinsics and exhaustive matching.

Our mapper and GLOMAP (``pycolmap.global_mapping``) run in child processes on copies of each
database. Per model: registered images, the median centre error after the least-squares
similarity to the truth, that similarity's scale (1 for a metric model), the ratio of the
output's sensor baselines (``sensor_from_rig`` of the non-reference sensors) to the truth's
(1 when the rig is kept as calibrated), and the largest error of a sensor's pose against the
truth: its centre in the rig after the similarity's scale, over its baseline, and its
rotation.

Usage::

    python scripts/bench_rigs.py
    python scripts/bench_rigs.py --cases stereo stereo-unknown --no_write
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sqlite3
import sys
import tempfile
from contextlib import closing
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, publish  # noqa: E402
from _mapper_runs import REPO_ROOT, run_mapper_on_copy, snapshot  # noqa: E402

# Cameras per rig and frames per synthetic case.
SYNTHETIC = {"stereo": (2, 40), "six-camera": (6, 25)}
CASES = [*SYNTHETIC, *(f"{case}-unknown" for case in SYNTHETIC), "dino-stereo",
         "dino-ring-stereo"]
MAPPERS = {"ours": "colmap-sdr", "glomap": "pycolmap.global_mapping (GLOMAP)"}
DINO = REPO_ROOT.parent / "shared" / "datasets" / "middlebury" / "dino"
# The dino ring of equal steps: views dino0002 .. dino0049 (measured in the ground truth).
DINO_RING = range(2, 50)


def synthesize_rig_database(case: str) -> tuple[Path, Path]:
    """The synthetic case's database and its truth model (built once, then reused)."""
    import pycolmap

    folder = REPO_ROOT / "data" / f"rigs-{case}"
    database, truth = folder / "database.db", folder / "truth"
    if database.is_file() and truth.is_dir():
        return database, truth
    folder.mkdir(parents=True, exist_ok=True)
    database.unlink(missing_ok=True)
    cameras, frames = SYNTHETIC[case]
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


def unknown_rig_database(case: str) -> tuple[Path, Path]:
    """A copy of the synthetic case's database whose rigs leave every non-reference sensor
    pose unknown, and the case's truth."""
    import pycolmap

    source, truth = synthesize_rig_database(case)
    folder = REPO_ROOT / "data" / f"rigs-{case}-unknown"
    database = folder / "database.db"
    if not database.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        snapshot(source, folder / "partial.db")
        with pycolmap.Database.open(folder / "partial.db") as opened:
            for rig in opened.read_all_rigs():
                for sensor in list(rig.non_ref_sensors):
                    rig.reset_sensor_from_rig(sensor)
                opened.update_rig(rig)
        (folder / "partial.db").replace(database)
    (folder / "images").mkdir(exist_ok=True)
    return database, truth


def dino_ring_database(threads: int):
    """The dino-ring stereo rig (module docstring): its database (built once), the true
    cam_from_world ``{name: (R, t)}`` of its images and the right sensor's true cam_from_rig
    ``(R, t)``."""
    from colmap_sdr.colmap.features import ExtractionOptions, MatchingOptions, build_database
    from colmap_sdr.evaluation.datasets import load_middlebury_ground_truth
    from bench_real import middlebury_pinhole

    folder = REPO_ROOT / "data" / "rigs-dino-ring-stereo"
    gt = load_middlebury_ground_truth(DINO / "dino_par.txt")
    poses = {}
    images = folder / "images"
    for k, view in enumerate(DINO_RING):
        side = "left" if k % 2 == 0 else "right"
        name = f"{side}/frame{k // 2:02d}.png"
        poses[name] = gt[f"dino{view:04d}.png"]
        link = images / name
        if not link.is_symlink():
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(DINO / f"dino{view:04d}.png")
    (left_r, left_t), (right_r, right_t) = poses["left/frame00.png"], poses["right/frame00.png"]
    rotation = np.asarray(right_r) @ np.asarray(left_r).T
    translation = np.asarray(right_t).reshape(3) - rotation @ np.asarray(left_t).reshape(3)
    database = folder / "database.db"
    if not database.is_file():
        import pycolmap
        quaternion = pycolmap.Rotation3d(rotation).quat  # x, y, z, w
        config = folder / "rig.json"
        config.write_text(json.dumps([{"cameras": [
            {"image_prefix": "left/", "ref_sensor": True},
            {"image_prefix": "right/",
             "cam_from_rig_rotation": [quaternion[3], *quaternion[:3]],
             "cam_from_rig_translation": translation.tolist()}]}]))
        building = folder / ".building"
        shutil.rmtree(building, ignore_errors=True)
        building.mkdir()
        build_database(images, building / "database.db",
                       ExtractionOptions(camera_model="PINHOLE",
                                         camera_params=middlebury_pinhole(DINO),
                                         rig_config_path=str(config), num_threads=threads,
                                         device="cpu"),
                       MatchingOptions(num_threads=threads, device="cpu"), random_seed=0)
        (building / "database.db").replace(database)
        shutil.rmtree(building, ignore_errors=True)
    return database, poses, (rotation, translation)


def dino_stereo_database():
    """The whole dino set with its equal-step ring paired into a stereo rig (module
    docstring): a copy of ``data/dino/database.db`` (bench_real.py builds it) whose ring views
    get a left and a right camera and 24 two-image frames, the other 315 views a third camera
    and a frame each; the truth and the right sensor's true cam_from_rig ``(R, t)``."""
    import pycolmap
    from colmap_sdr.evaluation.datasets import load_middlebury_ground_truth

    gt = load_middlebury_ground_truth(DINO / "dino_par.txt")
    pairs = [(f"dino{view:04d}.png", f"dino{view + 1:04d}.png") for view in DINO_RING[::2]]
    (left_r, left_t), (right_r, right_t) = gt[pairs[0][0]], gt[pairs[0][1]]
    rotation = np.asarray(right_r) @ np.asarray(left_r).T
    translation = np.asarray(right_t).reshape(3) - rotation @ np.asarray(left_t).reshape(3)
    folder = REPO_ROOT / "data" / "rigs-dino-stereo"
    database = folder / "database.db"
    if not database.is_file():
        source = REPO_ROOT / "data" / "dino" / "database.db"
        if not source.is_file():
            raise SystemExit(f"{source} is missing: build it with scripts/bench_real.py")
        folder.mkdir(parents=True, exist_ok=True)
        partial = folder / "partial.db"
        snapshot(source, partial)
        with pycolmap.Database.open(partial) as opened:
            (camera,) = opened.read_all_cameras()
            right, rest = (opened.write_camera(camera, use_camera_id=False) for _ in range(2))
        side = {name: k for pair in pairs for k, name in enumerate(pair)}
        # pycolmap refuses an image whose camera its frame does not name: the cameras change
        # in the table, then the rigs and frames are written anew.
        with closing(sqlite3.connect(partial)) as connection, connection:
            connection.executemany("UPDATE images SET camera_id = ? WHERE name = ?", [
                (camera.camera_id if k == 0 else right, name) for name, k in side.items()])
            connection.execute(f"UPDATE images SET camera_id = {rest} WHERE camera_id = "
                               f"{camera.camera_id} AND name NOT IN "
                               f"({','.join(repr(n) for n in side)})")
        with pycolmap.Database.open(partial) as opened:
            opened.clear_frames()
            opened.clear_rigs()
            images = {image.name: image for image in opened.read_all_images()}
            sensor = pycolmap.sensor_t
            rig = pycolmap.Rig()
            rig.add_ref_sensor(sensor(pycolmap.SensorType.CAMERA, camera.camera_id))
            rig.add_sensor(sensor(pycolmap.SensorType.CAMERA, right),
                           pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation))
            single = pycolmap.Rig()
            single.add_ref_sensor(sensor(pycolmap.SensorType.CAMERA, rest))
            rig_id, single_id = opened.write_rig(rig), opened.write_rig(single)
            for members in [*pairs, *([name] for name in sorted(images) if name not in side)]:
                frame = pycolmap.Frame()
                frame.rig_id = rig_id if len(members) == 2 else single_id
                for name in members:
                    frame.add_data_id(images[name].data_id)
                opened.write_frame(frame)
        partial.replace(database)
    return database, gt, (rotation, translation)


def _sensor_poses(reconstruction) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Non-reference camera sensor id -> (cam_from_rig rotation, centre in the rig)."""
    out = {}
    for rig in reconstruction.rigs.values():
        for sensor, pose in rig.non_ref_sensors.items():
            rotation = np.asarray(pose.rotation.matrix())
            out[sensor.id] = (rotation, -rotation.T @ np.asarray(pose.translation))
    return out


def evaluate(model, truth_poses, truth_sensors) -> list[object]:
    """The table's cells of one model against the truth (module docstring)."""
    from colmap_sdr.core.so3 import rotation_angles_deg
    from colmap_sdr.evaluation.evaluate import evaluate_reconstruction

    result = evaluate_reconstruction(model, truth_poses)
    scale = result.similarity.scale
    found = _sensor_poses(model)
    ratios, offsets, angles = [], [], []
    for sensor, (rotation, centre) in truth_sensors.items():
        if sensor not in found:
            continue
        out_rotation, out_centre = found[sensor]
        ratios.append(np.linalg.norm(out_centre) / np.linalg.norm(centre))
        offsets.append(np.linalg.norm(scale * out_centre - centre) / np.linalg.norm(centre))
        angles.append(rotation_angles_deg(out_rotation[None], rotation[None])[0])
    return [f"{model.num_reg_images()} / {len(truth_poses)}",
            f"{np.median(result.centre_errors_m):.3g}", f"{scale:.4f}",
            f"{np.median(ratios):.4f}" if ratios else "-",
            f"{100 * max(offsets):.2f} %" if offsets else "-",
            f"{max(angles):.3f}" if angles else "-"]


def case_truth(case: str, threads: int):
    """The case's database, image folder, truth poses and truth sensor poses."""
    import pycolmap
    from colmap_sdr.evaluation.poses import CameraPoses

    if case.startswith("dino"):
        database, poses, (rotation, translation) = (
            dino_ring_database(threads) if case == "dino-ring-stereo" else
            dino_stereo_database())
        with pycolmap.Database.open(database) as opened:
            (sensor,) = [sensor for rig in opened.read_all_rigs() for sensor in rig.non_ref_sensors]
        images = database.parent / "images" if case == "dino-ring-stereo" else DINO
        return (database, images, CameraPoses.from_poses(poses),
                {sensor.id: (rotation, -rotation.T @ translation)})
    base = case.removesuffix("-unknown")
    database, truth_path = (unknown_rig_database(base) if case.endswith("-unknown")
                            else synthesize_rig_database(base))
    truth = pycolmap.Reconstruction(truth_path)
    return (database, database.parent / "images", CameraPoses.from_reconstruction(truth),
            _sensor_poses(truth))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", default=CASES, choices=CASES)
    parser.add_argument("--num_threads", type=int, default=os.cpu_count())
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()

    rows = []
    for case in args.cases:
        database, images, truth, sensors = case_truth(case, args.num_threads)
        with tempfile.TemporaryDirectory(prefix=f"bench_rigs_{case}_") as work:
            for index, mapper in enumerate(MAPPERS):
                run = run_mapper_on_copy(mapper, database, images, Path(work) / str(index),
                                         args.num_threads)
                if run.failure or not run.models:
                    cells = [run.failure or "no model", "", "", "", "", ""]
                else:
                    cells = evaluate(run.models[0], truth, sensors)
                rows.append([case, MAPPERS[mapper], len(run.models), *cells,
                             f"{run.seconds:.1f}" if run.seconds else "-"])
                print(rows[-1], flush=True)
    body = (
        "Synthetic: `pycolmap.synthesize_dataset`, one rig (stereo: 2 cameras, 40 frames; "
        "six-camera: 6 cameras, 25 frames), 1000 points, known intrinsics, relative poses "
        "stored, sensor_from_rig_translation_stddev 0.3, 1 px keypoint noise, random_seed 0; "
        "'-unknown': the same database with every non-reference sensor pose left unknown in "
        "the rigs table. Real images, a stereo rig built from a calibrated set: Middlebury dino "
        "views 2-49 are one ring of equal steps, views 2k and 2k + 1 the left and right images "
        "of frame k (24 frames, baseline 0.0877 m), the right camera's pose from the truth; "
        "dino-stereo: the whole set (363 views, bench_real.py's exhaustive database with known "
        "K), the other 315 views a frame each; dino-ring-stereo: the 48 ring views alone, set "
        "up by colmap-sdr's rig configuration, known PINHOLE K, exhaustive matching. Default "
        f"options, {args.num_threads} threads, each mapper in a "
        "child process on its own copy. Errors of the largest model after the least-squares "
        "similarity of its centres to the truth; 'scale' is that similarity's (1: metric); "
        "'baseline ratio' is the median over the non-reference sensors of the output's "
        "sensor_from_rig distance over the truth's; 'sensor centre err' the largest distance "
        "of a sensor's centre in the rig from the truth's after the similarity's scale, over "
        "its baseline; 'sensor rot err' the largest angle of a sensor's rotation in the rig "
        "from the truth's. The table before rigs were solved as rigs is in "
        "docs/benchmark-history.md.\n\n"
        + markdown_table(["case", "mapper", "models", "registered (largest / images)",
                          "centre err median", "similarity scale", "baseline ratio",
                          "sensor centre err", "sensor rot err deg", "mapper s"], rows)
    )
    publish("rigs", "Multi-camera rigs beside COLMAP's global mapper (issue 28)", body,
            write=not args.no_write)


if __name__ == "__main__":
    main()
