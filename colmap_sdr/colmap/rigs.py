"""A COLMAP database's rigs and frames: read into the numerical stages' :class:`RigLayout`, and
written from a rig configuration in COLMAP's ``rig_configurator`` JSON format.

A rig configuration lists, per rig, its cameras by image-name prefix (``cam0/``, ``cam1/``,
...), one of them the reference sensor, each optionally with its known pose in the rig
(``cam_from_rig_rotation`` [w, x, y, z], ``cam_from_rig_translation``). Images whose names
match after their prefix are one frame. pycolmap reads and applies it (``read_rig_config``,
``apply_rig_config``, as ``colmap rig_configurator`` does); a sensor given without a pose is
left unknown in the rigs table, for the mapper to estimate.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pycolmap

from ..core.rigs import RigCalibration, RigLayout

logger = logging.getLogger(__name__)


def read_rig_layout(database: pycolmap.Database, images: list[pycolmap.Image]) -> RigLayout:
    """The frames and sensor poses of ``images`` (the view graph's nodes, in node order).

    A sensor's pose in its rig is R_s = cam_from_rig's rotation and o_s its centre; the
    reference sensor's is the identity; one the rigs table leaves out, or gives with a
    non-finite value, is unknown. An image in no frame of the database (or one of another
    rig's) is a frame of its own.
    """
    rigs = {rig.rig_id: rig for rig in database.read_all_rigs()}
    frame_rigs = {frame.frame_id: frame.rig_id for frame in database.read_all_frames()}
    n = len(images)
    rotations = np.repeat(np.eye(3)[None], n, axis=0)
    centres = np.zeros((n, 3))
    known = np.ones(n, dtype=bool)
    keys = []
    for node, image in enumerate(images):
        rig = rigs.get(frame_rigs.get(image.frame_id, -1))
        sensor = pycolmap.sensor_t(pycolmap.SensorType.CAMERA, image.camera_id)
        if rig is None or not (rig.ref_sensor_id == sensor or rig.has_sensor(sensor)):
            keys.append(("image", image.image_id))
            continue
        keys.append(("frame", image.frame_id))
        if rig.ref_sensor_id == sensor:
            continue
        pose = rig.sensor_from_rig(sensor) if rig.has_sensor_from_rig(sensor) else None
        # COLMAP writes a NaN translation for a pose to be estimated.
        if pose is None or not (np.all(np.isfinite(pose.rotation.quat))
                                and np.all(np.isfinite(pose.translation))
                                and np.linalg.norm(pose.rotation.quat) > 0):
            known[node] = False
            continue
        rotations[node] = pose.rotation.matrix()
        centres[node] = -rotations[node].T @ np.asarray(pose.translation)
    order = {key: k for k, key in enumerate(sorted(set(keys)))}
    return RigLayout(frames=np.array([order[key] for key in keys], dtype=np.int64).reshape(n),
                     sensor_rotations=rotations, sensor_centres=centres, known=known,
                     sensor_ids=np.array([image.camera_id for image in images],
                                         dtype=np.int64).reshape(n))


def check_rig_config(path: str | Path) -> list[pycolmap.RigConfig]:
    """The rig configuration at ``path``, read and checked before any work (raises
    FileNotFoundError or ValueError with one sentence)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"rig configuration {path} does not exist")
    try:
        text = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"rig configuration {path} is not JSON ({error})") from None
    if not isinstance(text, list) or not text or not all(
            isinstance(rig, dict) and isinstance(rig.get("cameras"), list) and rig["cameras"]
            for rig in text):
        raise ValueError(f"rig configuration {path} is not COLMAP's rig_configurator format: "
                         "a list of rigs, each with a non-empty list of \"cameras\"")
    for rig in text:
        refs = [camera for camera in rig["cameras"]
                if isinstance(camera, dict) and camera.get("ref_sensor")]
        if len(refs) != 1:
            raise ValueError(f"rig configuration {path}: each rig needs exactly one camera "
                             f"with \"ref_sensor\": true (one rig has {len(refs)})")
        for camera in rig["cameras"]:
            if not isinstance(camera, dict) or not camera.get("image_prefix"):
                raise ValueError(f"rig configuration {path}: every camera needs an "
                                 "\"image_prefix\"")
            _check_known_pose(camera, path)
    try:
        configs = pycolmap.read_rig_config(path)
    except Exception as error:  # pycolmap's check failures carry its message
        raise ValueError(f"rig configuration {path} cannot be read: "
                         f"{str(error).splitlines()[-1]}") from None
    # pycolmap keeps a quaternion as written; a rotation needs it of unit length.
    for config in configs:
        cameras = list(config.cameras)
        for camera in cameras:
            if camera.cam_from_rig is not None:
                quaternion = np.asarray(camera.cam_from_rig.rotation.quat)
                camera.cam_from_rig = pycolmap.Rigid3d(
                    pycolmap.Rotation3d(quaternion / np.linalg.norm(quaternion)),
                    np.asarray(camera.cam_from_rig.translation))
        config.cameras = cameras
    return configs


def _check_known_pose(camera: dict, path: Path) -> None:
    """A camera's known pose: both of cam_from_rig_rotation (a unit quaternion [w, x, y, z],
    to 1e-3) and cam_from_rig_translation (3 numbers), or neither (the pose is unknown)."""
    given = [key in camera for key in ("cam_from_rig_rotation", "cam_from_rig_translation")]
    if not any(given):
        return
    prefix = camera["image_prefix"]
    if not all(given):
        raise ValueError(f"rig configuration {path}: camera {prefix} gives only one of "
                         "cam_from_rig_rotation and cam_from_rig_translation; give both (a "
                         "known pose) or neither (estimated)")
    for key, size in (("cam_from_rig_rotation", 4), ("cam_from_rig_translation", 3)):
        value = camera[key]
        if not (isinstance(value, list) and len(value) == size and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
                for v in value)):
            raise ValueError(f"rig configuration {path}: {key} of camera {prefix} is "
                             f"{value!r} but expected {size} finite numbers")
    norm = float(np.linalg.norm(camera["cam_from_rig_rotation"]))
    if abs(norm - 1.0) > 1e-3:
        raise ValueError(f"rig configuration {path}: cam_from_rig_rotation of camera {prefix} "
                         f"has length {norm:.4g} but a rotation is a unit quaternion "
                         "[w, x, y, z]")


def apply_rig_config(configs: list[pycolmap.RigConfig], database_path: Path) -> int:
    """Write the rigs and frames of ``configs`` into the database (after feature extraction,
    before matching, as ``colmap rig_configurator`` is run); returns the number of frames of
    more than one image."""
    with pycolmap.Database.open(database_path) as database:
        try:
            pycolmap.apply_rig_config(configs, database)
        except Exception as error:
            raise ValueError(f"the rig configuration does not fit the images: "
                             f"{str(error).splitlines()[-1]}") from None
        frames = database.read_all_frames()
    several = sum(1 for frame in frames if len(frame.data_ids) > 1)
    logger.info("rig configuration: %d rig(s), %d frames, %d of several images", len(configs),
                len(frames), several)
    return several


def apply_rig_calibration(reconstruction: pycolmap.Reconstruction,
                          calibration: RigCalibration) -> None:
    """Set every rig's sensor_from_rig of the calibration's estimated sensors (the database
    leaves them unknown) in ``reconstruction``, before its frames are posed."""
    poses = {int(sensor): pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation)
             for sensor, rotation, translation, estimated in zip(
                 calibration.sensor_ids, calibration.rotations, calibration.translations,
                 calibration.estimated) if estimated}
    for rig in reconstruction.rigs.values():
        for sensor in list(rig.non_ref_sensors):
            if sensor.type == pycolmap.SensorType.CAMERA and sensor.id in poses:
                rig.set_sensor_from_rig(sensor, poses[sensor.id])
