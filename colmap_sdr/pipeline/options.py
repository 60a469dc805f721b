"""Options of the whole pipeline: the mapper's stage tables and the image-to-model run.

A TOML configuration has the same layout (:meth:`MapperOptions.from_dict`); named presets and
configuration files are read by :mod:`.presets`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import TYPE_CHECKING, Any

from ..colmap.database import ViewGraphOptions
from ..colmap.features import ExtractionOptions, MatchingOptions, check_random_seed
from ..colmap.settings import LOSS_FUNCTIONS, RefineSettings, triangulator_options
from ..core.options import Options, check_bool, check_choice, check_number, check_positive
from ..locations import LocationOptions
from ..locations.distributed import DistributedOptions
from ..locations.priors import PriorLocationOptions
from ..motion.lines import LineOptions
from ..motion.rotations import RotationOptions

if TYPE_CHECKING:
    import pycolmap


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
    # The database's position priors (GPS): used by default wherever a model has three or more
    # (its centres solved with them in their metric frame, then bundle adjustment held to
    # them: a metric, geo-registered model); use_priors = false ignores them.
    priors: PriorLocationOptions = field(default_factory=PriorLocationOptions)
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
    # Rounds of global bundle adjustment, each followed by track completion and merging,
    # filtering, retriangulation and resection (min_image_observations, register_left_out).
    ba_refinements: int = 5
    # Stop the rounds early once fewer than this fraction of observations changed in a round
    # (COLMAP's incremental mapper stops at 0.0005; its rounds start from far worse poses).
    ba_max_refinement_change: float = 0.01
    # Ceres iterations per bundle adjustment.
    ba_max_num_iterations: int = 100
    # Ceres stops when the cost decreases by less than this fraction in an iteration.
    # Measured (issue 25, scripts/bench_refinement.py, the refinement alone on one located
    # model): with 1e-4 and a refinement change of 0.01, dino's bundle adjustment took 12.5 s
    # against 23.6 s with 1e-5 and 0.0005 (1.53 against 1.56 mm, 0.162 deg both),
    # Herz-Jesus-P25's 4.8 s against 11.0 s (5.49 mm, 0.037 deg both); kitti, fountain and
    # templeSparseRing kept their errors. 3e-4 lost accuracy on dino (1.66 mm, 0.167 deg).
    ba_function_tolerance: float = 1e-4
    # Up to this many images bundle adjustment solves each step with a sparse direct Schur
    # factorisation (Ceres SPARSE_SCHUR); past it pycolmap's choice, an iterative Schur with a
    # Schur-Jacobi preconditioner. pycolmap switches at 1000. Measured on the 983-image
    # synthetic street model (issue 13): 22.6 s per Ceres iteration iterative against 6.4 s
    # direct, and less cost decrease per iteration; at 2000 frames the first round did not end
    # in 50 minutes with the iterative solver.
    ba_max_direct_sparse_images: int = 10000
    # The rounds after the first solve by conjugate gradients on the reduced camera system
    # (ITERATIVE_SCHUR, Schur-Jacobi) when the model has at least this many images (0: never)
    # and at least this share of its image pairs see a common point after the first round
    # (counted over 2000 of its points: a lower bound). Measured (scripts/bench_refinement.py):
    # dino (363 images, 58 %) 8.5 s of bundle adjustment against 13.0 s, the same errors
    # (1.530 against 1.532 mm); with the later rounds iterative whatever the share,
    # Herz-Jesus-P25 (25 images) took 6.0 s against 4.9 s and fountain-P11 (11) 2.6 against
    # 2.2 s, so small models keep the direct solver; the 500-frame street's model is 7 %
    # covisible (every point counted).
    ba_iterative_min_images: int = 100
    ba_iterative_min_covisible_share: float = 0.25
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
    # After bundle adjustment, register by absolute pose against the model's points the images
    # the global stages left out (rotation outliers, outside every rigid component or usable
    # patch, only degenerate lines) and those of smaller models, as COLMAP's incremental mapper
    # registers its next images; each round adds what it can, then bundle-adjusts, until none
    # is added. A smaller model whose images all join a larger one is merged into it.
    register_left_out: bool = True
    # Rounds beyond ba_refinements while resection still registers images, at most.
    max_resection_rounds: int = 10
    # A registered image left with fewer observations than this after a round, or observing
    # less than this fraction of the model's points its matches see (bundle adjustment and
    # filtering removed what its pose disagrees with), is taken out of the model and offered
    # to resection again. COLMAP's resection needs 30 inliers and 25 %. Measured on a
    # 500-frame synthetic street: every well-placed camera keeps 97 % or more, misplaced ones
    # 0.3 to 83 %. 0 and 0: images are kept as they are.
    min_image_observations: int = 30
    min_image_observed_fraction: float = 0.25
    # A model's centres count as nearly collinear (forward motion, a corridor, a drone strip:
    # the spacing along the line is not observable from directions alone) when the second
    # singular value of the centred SDR centres is below this fraction of the first.
    collinear_ratio_max: float = 0.05
    # Lines this aligned (the share of their scatter on its main axis; 1: all parallel) mark
    # a forward-moving model before any solve: with location_fallback "points" its SDR is
    # skipped for an LS start. Measured: kitti/clip_1 0.99995, the Strecha and Middlebury
    # scenes 0.57 to 0.87.
    parallel_lines_min: float = 0.99
    # Lines whose triangles leave their planes by more than this many degrees at the 90th
    # percentile (motion.lines.triangles, read before any solve) are too noisy for their SDR
    # centres to be kept: with location_fallback "points" the SDR is skipped and the centres
    # are solved from the points. Measured before any solve: Strecha, templeSparseRing and
    # kitti/clip_1 0.003 to 0.18; dino 2.08 (its SDR centres had left a tenth of the lines
    # 3.2 deg off and were solved again from the points).
    line_triangle_p90_max_deg: float = 1.0
    # A connected part of the view graph whose largest parallel rigid component holds fewer
    # than this share of its cameras is one model located from the points alone (with
    # location_fallback "points"), not rigid pieces: templeSparseRing's 27 pairs give rigid
    # components of at most 5 of 16 cameras, which separate models and resection joined to 13.
    min_rigid_share: float = 0.5
    # A model whose located centres leave a tenth of its lines more than this many degrees
    # off counts as roughly located (repositioned with location_fallback "points"), even at a
    # certified optimum. Measured 90th percentiles: Strecha and templeSparseRing 0.00 to 0.03;
    # dino 3.2, whose bundle adjustment from the SDR centres ends in a wrong model (7.9 deg
    # median rotation error) and from the repositioned ones in the right one (0.17 deg).
    line_residual_p90_max_deg: float = 1.0
    # Cameras of a rigid model whose centre the lines fix only loosely (the location
    # Laplacian's soft modes, locations/softness.py: this many times the median softness; a
    # nearly collinear chain, a dead end, a branch attached through one) are left out of the
    # location solve and registered by resection from the points. Nothing is left out when
    # more than loose_cameras_max_fraction of the cameras are loose (the whole model is soft,
    # e.g. a straight road). 0: off, the default. Measured at 10 (issue 13): on a 1000-frame
    # synthetic street it took out 154 cameras, among them all 65 SDR centres more than 20 m
    # off, and the model's median error went from 9.41 to 7.26 m (max 375 to 55 m), still
    # bent; on dino it took out 12 of 350 cameras and the model came out wrong (7.76 deg
    # median rotation error against 0.165 without it: with all its patches solved, the
    # model was not repositioned from the points, which dino needs); Herz-Jesus-P25 was
    # unchanged.
    loose_camera_ratio_max: float = 0.0
    loose_cameras_max_fraction: float = 0.25
    # For a model with nearly collinear centres, centres that fit the lines poorly, or whose
    # location solve did not end SOLVED and certified: "points" solves its centres again from the tracks before bundle
    # adjustment (GLOMAP's global positioning, our rotations held); "none" keeps the SDR's.
    location_fallback: str = "points"
    # Largest angle (degrees) between a ray and its triangulated point when tracks are first
    # made from the SDR poses, before any bundle adjustment; later rounds use the
    # triangulation table's (tighter) values.
    initial_max_angle_error_deg: float = 4.0
    # Global positioning (location_fallback "points") solves on each image's longest tracks,
    # this many of them (the union over the images), not on every point; 0: every point.
    positioning_tracks_per_image: int = 100
    # Before the full rounds, up to ba_refinements rounds of bundle adjustment and filtering
    # on each image's longest tracks, this many of them (the union over the images), then
    # every track triangulated again from those poses (as COLMAP's global mapper caps its
    # tracks); 0: none. Skipped when those tracks hold more than ba_tracks_max_share of the
    # observations. Measured (issue 13): the 1000-frame synthetic street 2.51 m median
    # centre error against 9.41 m without (the long tracks fix the model's large-scale
    # shape; 1457 s against 1042 s), templeSparseRing 0.59 against 0.85 mm, kitti, fountain
    # and Herz-Jesus unchanged; dino (two thirds of its observations) 25 s slower, unchanged.
    ba_tracks_per_image: int = 100
    ba_tracks_max_share: float = 0.5
    # Overrides of pycolmap.IncrementalTriangulatorOptions (its own names; it rejects unknown
    # keys and wrong types).
    triangulation: dict[str, Any] = field(default_factory=dict)
    # Threads for pycolmap's triangulation and bundle adjustment (-1: all cores). Ceres adds
    # up a multi-threaded bundle adjustment's costs in any order, so two runs agree to round-off
    # (~1e-14); 1 gives bit-identical models.
    num_threads: int = -1
    # Extract point colours from the image folder (needs the images to be readable).
    extract_colors: bool = True
    # The refinement runs in a child process (Ctrl-C stops a bundle-adjustment round at once)
    # when the view graph holds at least this many verified correspondences; a smaller one
    # runs in the mapper's own process, where each of its pycolmap calls lasts hundredths of
    # a second and the child's start-up (0.3-0.4 s, the whole refinement's time on
    # templeSparseRing's 7240) is not waited for. 0: always in the child.
    refine_in_child_min_correspondences: int = 20000
    # Seed of every randomized pycolmap step: the RANSAC of reconstruct's two-view verification
    # (reconstruct passes it to build_database, which then also numbers the images in name
    # order), of triangulation and of the mapper's estimators. Two runs on the same input give
    # the same cameras. -1: unseeded, a fresh seed per RANSAC (COLMAP's default). The numerical
    # stages are deterministic either way (their own seeds: locations.lowrank.random_seed,
    # distributed.random_seed).
    random_seed: int = 0

    def __post_init__(self) -> None:
        check_number(self, "min_num_images", low=3, integer=True)
        check_number(self, "max_resection_rounds", low=1, integer=True)
        check_number(self, "collinear_ratio_max", "parallel_lines_min", "min_rigid_share",
                     "min_image_observed_fraction", "loose_cameras_max_fraction",
                     "ba_tracks_max_share", "ba_iterative_min_covisible_share", low=0, high=1)
        check_number(self, "loose_camera_ratio_max", "line_residual_p90_max_deg",
                     "line_triangle_p90_max_deg", low=0)
        check_choice(self, "location_fallback", ("points", "none"))
        check_number(self, "max_num_models", "ba_max_num_iterations", "ba_max_direct_sparse_images",
                     low=1, integer=True)
        check_number(self, "ba_refinements", "positioning_tracks_per_image", "min_image_observations",
                     "ba_tracks_per_image", "ba_iterative_min_images",
                     "refine_in_child_min_correspondences", low=0, integer=True)
        loss = self.ba_loss_function
        if not (isinstance(loss, str) and loss.lower() in LOSS_FUNCTIONS):
            check_choice(self, "ba_loss_function", LOSS_FUNCTIONS)
        check_positive(
            self, "ba_loss_scale_px", "filter_max_reproj_error_px", "initial_max_angle_error_deg"
        )
        check_number(self, "filter_min_tri_angle_deg", low=0, high=90, high_open=True)
        check_number(self, "ba_function_tolerance", "ba_max_refinement_change", low=0)
        check_bool(self, "ba_refine_focal_length", "ba_refine_principal_point",
                   "ba_refine_extra_params", "extract_colors", "register_left_out")
        check_bool(self, "calibrate_unknown_focal")
        check_random_seed(self.random_seed)
        # Fail at construction, not mid-run, on a bad triangulation override.
        self.triangulator_options()

    def triangulator_options(self, **changes: Any) -> pycolmap.IncrementalTriangulatorOptions:
        """pycolmap's triangulator options: ``random_seed``, the ``triangulation`` overrides,
        then ``changes``."""
        return triangulator_options(self.triangulation, random_seed=self.random_seed, **changes)

    def refine_settings(self) -> RefineSettings:
        """The refinement's fields alone (the refinement's child process reads no other)."""
        own = {f.name for f in fields(RefineSettings)} - {"prior_stddev_m"}
        return RefineSettings(**{name: getattr(self, name) for name in own},
                              prior_stddev_m=self.priors.prior_stddev_m)


@dataclass(kw_only=True)
class ReconstructOptions(Options):
    """Every stage of :func:`reconstruct`; a TOML config file has one table per field."""

    # Image reading and feature extraction.
    extraction: ExtractionOptions = field(default_factory=ExtractionOptions)
    # Pairing, matching and verification.
    matching: MatchingOptions = field(default_factory=MatchingOptions)
    # The global mapper.
    mapper: MapperOptions = field(default_factory=MapperOptions)

