"""The refinement's options (:class:`RefinementOptions`, ``MapperOptions.refinement``), what the
refinement's child process reads (:class:`RefineSettings`: those and a few mapper-wide
settings), and pycolmap's triangulator options built from them. Every module of the refinement
reads them from here."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import pycolmap

from ..core.options import Options, check_bool, check_number, check_positive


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


@dataclass(kw_only=True)
class RefinementOptions(Options):
    """Options of the refinement (the mapper's stage 6): bundle-adjustment rounds, filtering,
    resection, the capped rounds on the longest tracks, triangulation and colours; the
    ``[mapper.refinement]`` table of a configuration, ``MapperOptions.refinement``."""

    # Rounds of global bundle adjustment, each followed by track completion and merging,
    # filtering, retriangulation and resection (min_image_observations, register_left_out).
    ba_refinements: int = 5
    # Stop the rounds early once fewer than this fraction of observations changed in a round
    # (COLMAP's incremental mapper stops at 0.0005; its rounds start from far worse poses).
    ba_max_refinement_change: float = 0.01
    # Ceres iterations per bundle adjustment.
    ba_max_num_iterations: int = 100
    # Ceres stops when the cost decreases by less than this fraction in an iteration: 1e-4
    # halves dino's and Herz-Jesus-P25's bundle adjustment against 1e-5 at the same errors,
    # 3e-4 loses accuracy (BENCHMARKS.md, "Measurements behind the defaults").
    ba_function_tolerance: float = 1e-4
    # Up to this many images bundle adjustment solves each step with a sparse direct Schur
    # factorisation (Ceres SPARSE_SCHUR); past it pycolmap's choice, an iterative Schur with a
    # Schur-Jacobi preconditioner. pycolmap switches at 1000, but on a long street the
    # iterative solver costs more per iteration and gains less (BENCHMARKS.md, "Measurements
    # behind the defaults").
    ba_max_direct_sparse_images: int = 10000
    # The rounds after the first solve by conjugate gradients on the reduced camera system
    # (ITERATIVE_SCHUR, Schur-Jacobi) when the model has at least this many images (0: never)
    # and at least this share of its image pairs see a common point after the first round
    # (counted over 2000 of its points: a lower bound). A large, densely covisible model
    # (dino) gains; small models and sparse streets keep the direct solver (BENCHMARKS.md,
    # "Measurements behind the defaults").
    ba_iterative_min_images: int = 100
    ba_iterative_min_covisible_share: float = 0.25
    # Robust loss of the reprojection residuals (pycolmap.LossFunctionType, lower case).
    ba_loss_function: Literal["cauchy", "soft_l1", "huber", "trivial"] = "cauchy"
    # Scale of the robust loss in pixels: residuals beyond it are down-weighted.
    ba_loss_scale_px: float = 1.0
    # Intrinsics refined by bundle adjustment (COLMAP's ba_refine_* flags); turn them off for
    # known calibrations.
    ba_refine_focal_length: bool = True
    ba_refine_principal_point: bool = False
    ba_refine_extra_params: bool = True
    # Refine the rigs' sensor poses the database gives (COLMAP's ba_refine_sensor_from_rig):
    # the model is then not metric and is normalised. Poses the database leaves unknown are
    # estimated by the mapper and always refined; known ones are held by default, so that
    # their offsets fix the model's scale.
    ba_refine_sensor_from_rig: bool = False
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
    # to resection again. COLMAP's resection needs 30 inliers and 25 %; well-placed cameras
    # keep far more (BENCHMARKS.md, "Measurements behind the defaults"). 0 and 0: images are
    # kept as they are.
    min_image_observations: int = 30
    min_image_observed_fraction: float = 0.25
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
    # observations. The long tracks fix a long model's large-scale shape (BENCHMARKS.md,
    # "Measurements behind the defaults").
    ba_tracks_per_image: int = 100
    ba_tracks_max_share: float = 0.5
    # Overrides of pycolmap.IncrementalTriangulatorOptions (its own names; it rejects unknown
    # keys and wrong types).
    triangulation: dict[str, Any] = field(default_factory=dict)
    # Extract point colours from the image folder (needs the images to be readable).
    extract_colors: bool = True
    # The refinement runs in a child process (Ctrl-C stops a bundle-adjustment round at once)
    # when the view graph holds at least this many verified correspondences; a smaller one
    # runs in the mapper's own process, where each of its pycolmap calls lasts hundredths of
    # a second and the child's start-up (0.3-0.4 s, the whole refinement's time on
    # templeSparseRing's 7240) is not waited for. 0: always in the child.
    refine_in_child_min_correspondences: int = 20000

    def __post_init__(self) -> None:
        check_number(self, "max_resection_rounds", low=1, integer=True)
        check_number(self, "min_image_observed_fraction", "ba_tracks_max_share",
                     "ba_iterative_min_covisible_share", low=0, high=1)
        check_number(self, "ba_max_num_iterations", "ba_max_direct_sparse_images", low=1,
                     integer=True)
        check_number(self, "ba_refinements", "positioning_tracks_per_image", "min_image_observations",
                     "ba_tracks_per_image", "ba_iterative_min_images",
                     "refine_in_child_min_correspondences", low=0, integer=True)
        check_positive(
            self, "ba_loss_scale_px", "filter_max_reproj_error_px", "initial_max_angle_error_deg"
        )
        check_number(self, "filter_min_tri_angle_deg", low=0, high=90, high_open=True)
        check_number(self, "ba_function_tolerance", "ba_max_refinement_change", low=0)
        check_bool(self, "ba_refine_focal_length", "ba_refine_principal_point",
                   "ba_refine_extra_params", "ba_refine_sensor_from_rig", "extract_colors",
                   "register_left_out")
        # Fail at construction, not mid-run, on a bad triangulation override.
        triangulator_options(self.triangulation)


@dataclass(kw_only=True)
class RefineSettings(RefinementOptions):
    """What the refinement's child process reads: the refinement's options and the few
    mapper-wide settings it needs (:meth:`colmap_sdr.pipeline.options.MapperOptions.refine_settings`)."""

    min_num_images: int = 3
    num_threads: int = -1
    random_seed: int = 0
    prior_stddev_m: float = 1.0

    def __post_init__(self) -> None:
        RefinementOptions.__post_init__(self)

    def triangulator_options(self, **changes: Any) -> pycolmap.IncrementalTriangulatorOptions:
        """pycolmap's triangulator options: ``random_seed``, the ``triangulation`` overrides,
        then ``changes``."""
        return triangulator_options(self.triangulation, random_seed=self.random_seed, **changes)
