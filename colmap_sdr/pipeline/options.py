"""Options of the whole pipeline: the mapper's stage tables and the image-to-model run.

A TOML configuration has the same layout (:meth:`MapperOptions.from_dict`); named presets and
configuration files are read by :mod:`.presets`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import ClassVar, Literal

from ..colmap.database import ViewGraphOptions
from ..colmap.feature_options import ExtractionOptions, MatchingOptions
from ..colmap.settings import RefinementOptions, RefineSettings
from ..core.options import Options, check_bool, check_number, check_random_seed
from ..locations import LocationOptions
from ..locations.distributed import DistributedOptions
from ..locations.rig_frames import RigLocationOptions
from ..locations.with_priors import PriorLocationOptions
from ..motion.lines import LineOptions
from ..motion.rotations import RotationOptions


@dataclass(kw_only=True)
class MapperOptions(Options):
    """Options of the whole mapper: one table per stage plus the pycolmap refinement settings.

    A TOML configuration has the same layout (see :meth:`Options.from_dict`): top-level keys for the
    scalar fields and tables ``[view_graph]``, ``[rotations]``, ``[lines]``, ``[locations]``
    (with ``[locations.lowrank]`` and ``[locations.admm]``), ``[distributed]``, ``[priors]``,
    ``[rigs]`` and ``[refinement]`` (with ``[refinement.triangulation]``). The refinement's keys of
    earlier releases at the top level (``ba_refinements``, ...) are refused with a sentence
    naming their new place.
    """

    # Keys that moved into a table, for the message that refuses them at their old place.
    MOVED: ClassVar[dict[str, str]] = {
        name: f"refinement.{name}" for name in (
            "ba_refinements", "ba_max_refinement_change", "ba_max_num_iterations",
            "ba_function_tolerance", "ba_max_direct_sparse_images", "ba_iterative_min_images",
            "ba_iterative_min_covisible_share", "ba_loss_function", "ba_loss_scale_px",
            "ba_refine_focal_length", "ba_refine_principal_point", "ba_refine_extra_params",
            "filter_max_reproj_error_px", "filter_min_tri_angle_deg", "register_left_out",
            "max_resection_rounds", "min_image_observations", "min_image_observed_fraction",
            "initial_max_angle_error_deg", "positioning_tracks_per_image", "ba_tracks_per_image",
            "ba_tracks_max_share", "triangulation", "extract_colors",
            "refine_in_child_min_correspondences")
    }

    view_graph: ViewGraphOptions = field(default_factory=ViewGraphOptions)  # database reading
    rotations: RotationOptions = field(default_factory=RotationOptions)  # section 4.1
    lines: LineOptions = field(default_factory=LineOptions)  # section 4.2
    locations: LocationOptions = field(default_factory=LocationOptions)  # SDR (2.6) or LS (2.2)
    # Rigid models of more than distributed.max_patch_size cameras go to the distributed SDR
    # (section 3) when locations.method is "sdr"; its patch SDRs take the [locations] settings,
    # which replace the table's own `local`.
    distributed: DistributedOptions = field(default_factory=DistributedOptions)
    # The database's position priors (GPS): used by default wherever a model has three or more
    # (its centres solved with them in their metric frame, then bundle adjustment held to
    # them: a metric, geo-registered model); use_priors = false ignores them.
    priors: PriorLocationOptions = field(default_factory=PriorLocationOptions)
    # Multi-camera rigs (the database's rigs and frames): rotations and centres solved per
    # frame, metric from the known sensor offsets (locations/rig_frames.py).
    rigs: RigLocationOptions = field(default_factory=RigLocationOptions)
    # Triangulation, bundle adjustment, filtering and resection (stage 6): [refinement].
    refinement: RefinementOptions = field(default_factory=RefinementOptions)
    # Cameras without a focal-length prior (no EXIF: COLMAP guessed 1.2 * max(width, height))
    # get a focal length estimated from the pairs' fundamental matrices before the rays are
    # read (pycolmap.calibrate_view_graph, on a private copy of the database); the whole run
    # maps from that copy. No effect when every camera has a prior.
    calibrate_unknown_focal: bool = True
    # Models with fewer cameras are not reconstructed (3 is the least a rigid component of
    # lines can hold beyond a single edge).
    min_num_images: int = 3
    # At most this many models (disjoint rigid components), largest first.
    max_num_models: int = 50
    # A model's centres count as nearly collinear (forward motion, a corridor, a drone strip:
    # the spacing along the line is not observable from directions alone) when the second
    # singular value of the centred SDR centres is below this fraction of the first.
    collinear_ratio_max: float = 0.05
    # Lines this aligned (the share of their scatter on its main axis; 1: all parallel) mark
    # a forward-moving model before any solve: with location_fallback "points" its SDR is
    # skipped for an LS start. Driving clips come near 1, object and facade captures well
    # below 0.9 (BENCHMARKS.md, "Measurements behind the defaults").
    parallel_lines_min: float = 0.99
    # Lines whose triangles leave their planes by more than this many degrees at the 90th
    # percentile (motion.lines.triangles, read before any solve) are too noisy for their SDR
    # centres to be kept: with location_fallback "points" the SDR is skipped and the centres
    # are solved from the points. Well-textured sets stay far below 1 deg, untextured dino
    # is above (BENCHMARKS.md, "Measurements behind the defaults").
    line_triangle_p90_max_deg: float = 1.0
    # A connected part of the view graph whose largest parallel rigid component holds fewer
    # than this share of its cameras is one model located from the points alone (with
    # location_fallback "points"), not rigid pieces: templeSparseRing's 27 pairs give rigid
    # components of at most 5 of 16 cameras, which separate models and resection joined to 13.
    min_rigid_share: float = 0.5
    # A model whose located centres leave a tenth of its lines more than this many degrees
    # off counts as roughly located (repositioned with location_fallback "points"), even at a
    # certified optimum: bundle adjustment from such centres can end in a wrong model
    # (BENCHMARKS.md, "Measurements behind the defaults").
    line_residual_p90_max_deg: float = 1.0
    # Cameras of a rigid model whose centre the lines fix only loosely (the location
    # Laplacian's soft modes, locations/softness.py: this many times the median softness; a
    # nearly collinear chain, a dead end, a branch attached through one) are left out of the
    # location solve and registered by resection from the points. Nothing is left out when
    # more than loose_cameras_max_fraction of the cameras are loose (the whole model is soft,
    # e.g. a straight road). 0: off, the default: it helped a long street without fixing it,
    # and broke dino (BENCHMARKS.md, "Measurements behind the defaults").
    loose_camera_ratio_max: float = 0.0
    loose_cameras_max_fraction: float = 0.25
    # For a model with nearly collinear centres, centres that fit the lines poorly, or whose
    # location solve did not end SOLVED and certified: "points" solves its centres again from
    # the tracks before bundle adjustment (GLOMAP's global positioning, our rotations held);
    # "none" keeps the SDR's.
    location_fallback: Literal["points", "none"] = "points"
    # Threads for pycolmap's triangulation and bundle adjustment (-1: all cores). Ceres adds
    # up a multi-threaded bundle adjustment's costs in any order, so two runs agree to round-off;
    # 1 gives bit-identical models unless their centres are solved from the points, whose
    # global positioning pycolmap runs on every core (docs/reliability.md, "Same input, same
    # output").
    num_threads: int = -1
    # Seed of every randomized pycolmap step: the RANSAC of reconstruct's two-view verification
    # (reconstruct passes it to build_database, which then also numbers the images in name
    # order), of triangulation and of the mapper's estimators. Two runs on the same input give
    # the same cameras. -1: unseeded, a fresh seed per RANSAC (COLMAP's default). The numerical
    # stages are deterministic either way (their own seeds: locations.lowrank.random_seed,
    # distributed.random_seed).
    random_seed: int = 0

    def __post_init__(self) -> None:
        check_number(self, "min_num_images", low=3, integer=True)
        check_number(self, "num_threads", low=-1, integer=True)
        if self.num_threads == 0:
            raise ValueError("num_threads=0 but expected -1 (all cores) or >= 1")
        check_number(self, "collinear_ratio_max", "parallel_lines_min", "min_rigid_share",
                     "loose_cameras_max_fraction", low=0, high=1)
        check_number(self, "loose_camera_ratio_max", "line_residual_p90_max_deg",
                     "line_triangle_p90_max_deg", low=0)
        check_number(self, "max_num_models", low=1, integer=True)
        check_bool(self, "calibrate_unknown_focal")
        check_random_seed(self.random_seed)

    def refine_settings(self) -> RefineSettings:
        """What the refinement's child process reads: ``refinement`` and the mapper-wide
        settings it needs."""
        return RefineSettings(
            **{f.name: getattr(self.refinement, f.name) for f in fields(RefinementOptions)},
            min_num_images=self.min_num_images, num_threads=self.num_threads,
            random_seed=self.random_seed, prior_stddev_m=self.priors.prior_stddev_m,
        )


@dataclass(kw_only=True)
class ReconstructOptions(Options):
    """Every stage of :func:`~colmap_sdr.pipeline.reconstruct.reconstruct`; a TOML config file has one table per field."""

    # Image reading and feature extraction.
    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    # Pairing, matching and verification.
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    # The global mapper.
    mapper: MapperOptions = field(default_factory=MapperOptions)

