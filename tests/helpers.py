"""Helpers shared by the tests: synthetic COLMAP databases, pose errors against the truth, file
hashes and the shared datasets' folders."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pycolmap

REPO_ROOT = Path(__file__).resolve().parent.parent
STRECHA = REPO_ROOT.parent / "shared" / "datasets" / "strecha"
MIDDLEBURY = REPO_ROOT.parent / "shared" / "datasets" / "middlebury" / "templeSparseRing"


def synthesize_database(
    path: Path,
    *,
    relative_pose: bool,
    num_frames: int = 8,
    point2d_stddev_px: float = 0.0,
    inlier_match_ratio: float = 0.8,
    camera_model: str = "SIMPLE_RADIAL",
    prior_focal: bool = False,
) -> pycolmap.Reconstruction:
    """A synthetic scene written into the database at ``path``; returns the true reconstruction."""
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = num_frames
    options.num_points3D = 120
    options.inlier_match_ratio = inlier_match_ratio
    options.two_view_geometry_has_relative_pose = relative_pose
    options.camera_has_prior_focal_length = prior_focal
    if camera_model == "OPENCV":
        options.camera_model_id = pycolmap.CameraModelId.OPENCV
        options.camera_params = [1200.0, 1250.0, 512.0, 384.0, 0.05, -0.02, 0.001, 0.002]
    with pycolmap.Database.open(path) as database:
        reconstruction = pycolmap.synthesize_dataset(options, database)
        if point2d_stddev_px:
            noise = pycolmap.SyntheticNoiseOptions()
            noise.point2D_stddev = point2d_stddev_px
            pycolmap.synthesize_noise(noise, reconstruction, database)
    return reconstruction


def synthesize(path: Path, *, num_frames: int = 12, point2d_stddev_px: float = 0.0):
    """A synthetic scene (one camera, relative poses stored) in the database at ``path``."""
    return synthesize_database(
        path, relative_pose=True, num_frames=num_frames, point2d_stddev_px=point2d_stddev_px
    )


def delete_pairs(path: Path, pairs: Iterable[tuple[int, int]]) -> None:
    """Delete the two-view geometries of the image id pairs ``pairs``."""
    with pycolmap.Database.open(path) as database:
        for a, b in pairs:
            database.delete_two_view_geometry(int(a), int(b))


def errors(reconstruction: pycolmap.Reconstruction, truth: pycolmap.Reconstruction):
    """Rotation errors (deg) and centre errors (scene units) after a similarity alignment."""
    comparison = pycolmap.compare_reconstructions(
        reconstruction, truth, alignment_error="proj_center", max_proj_center_error=1.0
    )
    assert comparison is not None, "no alignment found"
    rotation = np.array([e.rotation_error_deg for e in comparison["errors"]])
    centre = np.array([e.proj_center_error for e in comparison["errors"]])
    return rotation, centre


def digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def write_noise_images(folder: Path, count: int = 3) -> Path:
    """``count`` 320 x 240 images of uniform noise in ``folder`` (created): SIFT finds features,
    no pair verifies."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(count):
        pixels = rng.integers(0, 256, (240, 320), dtype=np.uint8)
        pycolmap.Bitmap.from_array(pixels).write(folder / f"noise{k}.png")
    return folder


def cut_keypoints(path: Path, image_id: int, keep: int) -> None:
    """Keep only the first ``keep`` keypoints of an image, its matches untouched (a database
    whose matches point past the keypoints)."""
    import sqlite3

    with sqlite3.connect(path) as connection:
        rows, cols, data = connection.execute(
            "SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (image_id,)).fetchone()
        kept = np.frombuffer(data, dtype=np.float32).reshape(rows, cols)[:keep]
        connection.execute("UPDATE keypoints SET rows = ?, data = ? WHERE image_id = ?",
                           (keep, kept.tobytes(), image_id))
    connection.close()


def mapper_options(**fields):
    """MapperOptions from flat keyword arguments, those of the refinement
    (``MapperOptions.MOVED``) given to its ``refinement`` table."""
    from colmap_sdr.colmap.settings import RefinementOptions
    from colmap_sdr.pipeline.options import MapperOptions

    refinement = {k: fields.pop(k) for k in list(fields) if k in MapperOptions.MOVED}
    return MapperOptions(**fields, refinement=RefinementOptions(**refinement))

