"""Options of the whole pipeline: the mapper's stage tables and the image-to-model run.

A TOML configuration has the same layout (:meth:`MapperOptions.from_dict`); named presets and
configuration files are read by :mod:`.presets`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import pycolmap

from ..colmap.database import ViewGraphOptions
from ..colmap.features import ExtractionOptions, MatchingOptions
from ..core.options import Options, check_number, check_positive, from_dict
from ..locations import LocationOptions
from ..locations.distributed import DistributedOptions
from ..motion.lines import LineOptions
from ..motion.rotations import RotationOptions


@dataclass(kw_only=True)
class MapperOptions(Options):
    """Options of the whole mapper: one table per stage plus the pycolmap refinement settings.

    A TOML configuration has the same layout (see :meth:`Options.from_dict`): top-level keys for the
    scalar fields and tables ``[view_graph]``, ``[rotations]``, ``[lines]``, ``[locations]``
    (with ``[locations.lowrank]`` and ``[locations.admm]``), ``[distributed]`` and
    ``[triangulation]``.
    """

    view_graph: ViewGraphOptions = field(default_factory=ViewGraphOptions)  # database reading
    rotations: RotationOptions = field(default_factory=RotationOptions)  # section 4.1
    lines: LineOptions = field(default_factory=LineOptions)  # section 4.2
    locations: LocationOptions = field(default_factory=LocationOptions)  # SDR (2.6) or LS (2.2)
    # Rigid models of more than distributed.max_patch_size cameras go to the distributed SDR
    # (section 3) when locations.method is "sdr"; its patch SDRs take the [locations] settings,
    # which replace the table's own `local`.
    distributed: DistributedOptions = field(default_factory=DistributedOptions)
    # Models with fewer cameras are not reconstructed (3 is the least a rigid component of
    # lines can hold beyond a single edge).
    min_num_images: int = 3
    # At most this many models (disjoint rigid components), largest first.
    max_num_models: int = 50
    # Rounds of global bundle adjustment, each followed by track completion and merging,
    # filtering and retriangulation.
    ba_refinements: int = 5
    # Stop the rounds early once fewer than this fraction of observations changed in a round
    # (COLMAP's ba_global_max_refinement_change).
    ba_max_refinement_change: float = 0.0005
    # Ceres iterations per bundle adjustment.
    ba_max_num_iterations: int = 100
    # Ceres stops when the cost decreases by less than this fraction in an iteration.
    ba_function_tolerance: float = 1e-6
    # Robust loss of the reprojection residuals: "cauchy", "soft_l1", "huber" or "trivial".
    ba_loss_function: str = "cauchy"
    # Scale of the robust loss in pixels: residuals beyond it are down-weighted.
    ba_loss_scale_px: float = 1.0
    # Intrinsics refined by bundle adjustment (COLMAP's ba_refine_* flags); turn them off for
    # known calibrations.
    ba_refine_focal_length: bool = True
    ba_refine_principal_point: bool = False
    ba_refine_extra_params: bool = True
    # Observations with a larger reprojection error are removed after each round.
    filter_max_reproj_error_px: float = 4.0
    # Points whose rays meet at a smaller angle are removed after each round.
    filter_min_tri_angle_deg: float = 1.5
    # Largest angle (degrees) between a ray and its triangulated point when tracks are first
    # made from the SDR poses, before any bundle adjustment; later rounds use the
    # triangulation table's (tighter) values.
    initial_max_angle_error_deg: float = 4.0
    # Overrides of pycolmap.IncrementalTriangulatorOptions (its own names; it rejects unknown
    # keys and wrong types).
    triangulation: dict[str, Any] = field(default_factory=dict)
    # Threads for pycolmap's triangulation and bundle adjustment (-1: all cores).
    num_threads: int = -1
    # Extract point colours from the image folder (needs the images to be readable).
    extract_colors: bool = True

    def __post_init__(self) -> None:
        for name in ("min_num_images", "max_num_models", "ba_refinements", "ba_max_num_iterations"):
            value = getattr(self, name)
            low = 0 if name == "ba_refinements" else 1
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"{name}={value!r} but expected an integer >= {low}")
        if self.min_num_images < 3:
            raise ValueError(f"min_num_images={self.min_num_images!r} but expected >= 3")
        if self.ba_loss_function.upper() not in pycolmap.LossFunctionType.__members__:
            choices = [m.lower() for m in pycolmap.LossFunctionType.__members__]
            raise ValueError(
                f"ba_loss_function={self.ba_loss_function!r} but expected one of {choices}"
            )
        positive = ("ba_loss_scale_px", "filter_max_reproj_error_px", "initial_max_angle_error_deg")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r} but expected a positive number")
        if not 0 <= self.filter_min_tri_angle_deg < 90:
            raise ValueError(
                f"filter_min_tri_angle_deg={self.filter_min_tri_angle_deg!r} but expected [0, 90)"
            )
        if not self.ba_function_tolerance >= 0:
            raise ValueError(
                f"ba_function_tolerance={self.ba_function_tolerance!r} but expected >= 0"
            )
        if not self.ba_max_refinement_change >= 0:
            raise ValueError(
                f"ba_max_refinement_change={self.ba_max_refinement_change!r} but expected >= 0"
            )
        # Fail at construction, not mid-run, on a bad triangulation override.
        self.triangulator_options()


    def triangulator_options(self, **changes: Any) -> pycolmap.IncrementalTriangulatorOptions:
        """pycolmap's triangulator options: the ``triangulation`` overrides, then ``changes``."""
        try:
            options = pycolmap.IncrementalTriangulatorOptions(**{**self.triangulation, **changes})
        except (AttributeError, TypeError, ValueError) as exc:
            raise ValueError(f"triangulation={self.triangulation!r} is not valid: {exc}") from None
        return options


@dataclass(kw_only=True)
class ReconstructOptions(Options):
    """Every stage of :func:`reconstruct`; a TOML config file has one table per field."""

    # Image reading and feature extraction.
    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    # Pairing, matching and verification.
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    # The global mapper.
    mapper: MapperOptions = field(default_factory=MapperOptions)

