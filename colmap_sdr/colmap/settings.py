"""The refinement's settings: the fields of :class:`colmap_sdr.pipeline.options.MapperOptions`
that the refinement's child process reads (:class:`RefineSettings`), and pycolmap's triangulator
options built from them. Every module of the refinement reads them from here."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import pycolmap

# Names of pycolmap's robust losses for MapperOptions.ba_loss_function (any case).
LOSS_FUNCTIONS = tuple(name.lower() for name in pycolmap.LossFunctionType.__members__)


def triangulator_options(
    overrides: Mapping[str, Any], *, random_seed: int = -1, **changes: Any
) -> pycolmap.IncrementalTriangulatorOptions:
    """pycolmap's triangulator options: ``random_seed``, then ``overrides`` (its own names),
    then ``changes``.

    Raises
    ------
    ValueError
        An unknown name or a value of the wrong type in ``overrides``.
    """
    try:
        return pycolmap.IncrementalTriangulatorOptions(
            **{"random_seed": random_seed, **overrides, **changes}
        )
    except (AttributeError, TypeError, ValueError) as exc:
        raise ValueError(f"triangulation={overrides!r} is not valid: {exc}") from None


@dataclass(frozen=True, kw_only=True)
class RefineSettings:
    """The refinement fields of :class:`colmap_sdr.pipeline.options.MapperOptions` (documented
    and checked there; :meth:`~colmap_sdr.pipeline.options.MapperOptions.refine_settings`),
    without the numerical stages' options: what the refinement's child process needs."""

    min_num_images: int
    ba_refinements: int
    ba_max_refinement_change: float
    ba_max_num_iterations: int
    ba_function_tolerance: float
    ba_max_direct_sparse_images: int
    ba_iterative_min_images: int
    ba_iterative_min_covisible_share: float
    ba_loss_function: str
    ba_loss_scale_px: float
    ba_refine_focal_length: bool
    ba_refine_principal_point: bool
    ba_refine_extra_params: bool
    filter_max_reproj_error_px: float
    filter_min_tri_angle_deg: float
    register_left_out: bool
    max_resection_rounds: int
    min_image_observations: int
    min_image_observed_fraction: float
    initial_max_angle_error_deg: float
    positioning_tracks_per_image: int
    ba_tracks_per_image: int
    ba_tracks_max_share: float
    prior_stddev_m: float
    triangulation: Mapping[str, Any]
    num_threads: int
    extract_colors: bool
    random_seed: int

    def triangulator_options(self, **changes: Any) -> pycolmap.IncrementalTriangulatorOptions:
        """pycolmap's triangulator options: ``random_seed``, the ``triangulation`` overrides,
        then ``changes``."""
        return triangulator_options(self.triangulation, random_seed=self.random_seed, **changes)
