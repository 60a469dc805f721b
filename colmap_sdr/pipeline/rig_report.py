"""The report's account of a model's rigs: which calibration was used (the database's, held or
refined, or estimated by the mapper), how far bundle adjustment moved each sensor's pose, and
whether the model is metric."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.so3 import rotation_angles_deg
from .results import LocatedModel

if TYPE_CHECKING:
    from ..colmap.refinement_job import RefinedModel


def _sensor_poses(reconstruction) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """cam_from_rig (rotation, centre in the rig) of every non-reference camera sensor."""
    poses = {}
    for rig in reconstruction.rigs.values():
        for sensor, pose in rig.non_ref_sensors.items():
            rotation = np.asarray(pose.rotation.matrix())
            poses[int(sensor.id)] = (rotation, -rotation.T @ np.asarray(pose.translation))
    return poses


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    norms = np.linalg.norm(a) * np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b / norms, -1.0, 1.0)))) if norms else 0.0


def rig_report(model: RefinedModel, located: LocatedModel,
               refine_known: bool) -> dict[str, Any]:
    """The rigs of one output model (empty without a sensor off its rig's reference):
    ``calibration`` ("database, held", "database, refined" or "estimated, refined"),
    ``metric``, and per sensor how far the refined pose is from the one the refinement
    started from: its rotation (deg), its centre in the rig (metres when metric) and the
    direction of that centre (deg, scale-free)."""
    calibration = located.rig_calibration
    final = _sensor_poses(model.reconstruction)
    if calibration is None or not final:
        return {}
    sensors = []
    for sensor, rotation, translation, estimated in zip(
            calibration.sensor_ids, calibration.rotations, calibration.translations,
            calibration.estimated):
        if int(sensor) not in final:
            continue
        rotation_out, centre_out = final[int(sensor)]
        centre = -rotation.T @ translation
        sensors.append({
            "camera_id": int(sensor), "estimated": bool(estimated),
            "rotation_moved_deg": float(rotation_angles_deg(rotation[None],
                                                            rotation_out[None])[0]),
            "centre_moved_m": float(np.linalg.norm(centre_out - centre))
            if calibration.metric else None,
            "centre_direction_moved_deg": _angle_deg(centre, centre_out),
            "baseline": float(np.linalg.norm(centre_out)),
        })
    estimated = bool(calibration.estimated.any())
    metric = calibration.metric and not refine_known
    return {
        "calibration": ("estimated, refined" if estimated else
                        "database, refined" if refine_known else "database, held"),
        "metric": metric,
        "num_sensors": len(sensors) + 1,
        "num_frames": int(model.reconstruction.num_reg_frames()),
        "largest_rotation_moved_deg": max(s["rotation_moved_deg"] for s in sensors)
        if sensors else 0.0,
        "sensors": sensors,
    }
