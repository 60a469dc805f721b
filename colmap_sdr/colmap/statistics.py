"""The counts a report gives of one refined model."""

from __future__ import annotations

from dataclasses import dataclass

import pycolmap


@dataclass(frozen=True)
class ModelStatistics:
    """The counts a report gives of one reconstruction."""

    num_reg_images: int
    num_points3D: int
    num_observations: int
    mean_track_length: float
    mean_reprojection_error_px: float


def model_statistics(reconstruction: pycolmap.Reconstruction) -> ModelStatistics:
    """Registered images, points, observations, mean track length and reprojection error."""
    return ModelStatistics(
        num_reg_images=int(reconstruction.num_reg_images()),
        num_points3D=int(reconstruction.num_points3D()),
        num_observations=int(reconstruction.compute_num_observations()),
        mean_track_length=float(reconstruction.compute_mean_track_length()),
        mean_reprojection_error_px=float(reconstruction.compute_mean_reprojection_error()),
    )
