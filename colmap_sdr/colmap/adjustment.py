"""Bundle adjustment of a whole model: pycolmap's bundle-adjustment and mapper options from the
refinement's settings, one global adjustment with its gauge (:class:`GlobalAdjustment`), and
the choice of Ceres's linear solver for the rounds after the first (:func:`dense_covisibility`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import pycolmap
import pycolmap.pyceres

from .settings import RefineSettings

logger = logging.getLogger(__name__)


def bundle_adjustment_options(options: RefineSettings) -> pycolmap.BundleAdjustmentOptions:
    """pycolmap's bundle-adjustment options from the ``ba_*`` settings: the robust loss, the
    intrinsics refined, Ceres's iterations, tolerance and threads, and the image count up to
    which pycolmap picks a direct solver."""
    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = options.ba_refine_focal_length
    ba.refine_principal_point = options.ba_refine_principal_point
    ba.refine_extra_params = options.ba_refine_extra_params
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.__members__[
        options.ba_loss_function.upper()
    ]
    ba.ceres.loss_function_scale = options.ba_loss_scale_px
    ba.ceres.solver_options.max_num_iterations = options.ba_max_num_iterations
    ba.ceres.solver_options.function_tolerance = options.ba_function_tolerance
    ba.ceres.max_num_images_direct_sparse_cpu_solver = options.ba_max_direct_sparse_images
    ba.ceres.solver_options.num_threads = options.num_threads
    return ba


def iterative_schur(ba: pycolmap.BundleAdjustmentOptions) -> pycolmap.BundleAdjustmentOptions:
    """A copy of ``ba`` solving each step by conjugate gradients on the reduced camera system
    (Ceres ITERATIVE_SCHUR, Schur-Jacobi preconditioner) whatever the image count."""
    iterative = pycolmap.BundleAdjustmentOptions(ba.todict())
    iterative.ceres.auto_select_solver_type = False
    iterative.ceres.solver_options.linear_solver_type = (
        pycolmap.pyceres.LinearSolverType.ITERATIVE_SCHUR)
    iterative.ceres.solver_options.preconditioner_type = (
        pycolmap.pyceres.PreconditionerType.SCHUR_JACOBI)
    return iterative


def covisible_share(reconstruction: pycolmap.Reconstruction, max_points: int = 2000) -> float:
    """The share of the pairs of registered images that see a common point, counted over at
    most ``max_points`` of the points (evenly spaced in id order): a lower bound of the
    density of bundle adjustment's reduced camera system, cheap on any model size."""
    registered = sorted(reconstruction.reg_image_ids())
    n = len(registered)
    point_ids = sorted(reconstruction.point3D_ids())
    if n < 2 or not point_ids:
        return 0.0
    index = {image_id: k for k, image_id in enumerate(registered)}
    codes = []
    for point_id in point_ids[:: max(1, -(-len(point_ids) // max_points))]:
        seen = np.unique([index[element.image_id]
                          for element in reconstruction.point3D(point_id).track.elements
                          if element.image_id in index])
        first, second = np.triu_indices(seen.size, k=1)
        codes.append(seen[first] * n + seen[second])
    return 2.0 * np.unique(np.concatenate(codes)).size / (n * (n - 1))


@dataclass(frozen=True)
class GlobalAdjustment:
    """One global bundle adjustment of a model, then its gauge: COLMAP's (two cameras fixed,
    then the model normalised); with ``pose_priors``, pycolmap's pose-prior bundle adjuster
    (position priors in the model's metric frame fix the gauge; the model stays in it); with
    ``metric_rig``, one frame held and the scale left to the rigs' held sensor offsets (the
    model stays metric)."""

    mapper_options: pycolmap.IncrementalMapperOptions
    ba_options: pycolmap.BundleAdjustmentOptions
    pose_priors: tuple[pycolmap.PosePrior, ...] = ()
    # The standard deviation of a prior without a covariance (the location stage's).
    prior_stddev_m: float = 1.0
    metric_rig: bool = False

    @property
    def metric(self) -> bool:
        """Whether the model keeps its frame and scale (no normalisation)."""
        return bool(self.pose_priors) or self.metric_rig

    def __call__(self, mapper: pycolmap.IncrementalMapper,
                 reconstruction: pycolmap.Reconstruction) -> bool:
        """Whether the solution is usable (Ceres's word)."""
        if not self.metric:
            usable = mapper.adjust_global_bundle(self.mapper_options, self.ba_options)
            reconstruction.normalize()
            return usable
        # As adjust_global_bundle does: a point behind a camera would pull it through.
        mapper.observation_manager.filter_observations_with_negative_depth()
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in reconstruction.reg_image_ids():
            config.add_image(image_id)
        if not self.pose_priors:
            # COLMAP's gauge would also hold one coordinate of a second frame, fixing the
            # scale at the start's; the held sensor offsets fix it, one frame the rest.
            config.set_constant_rig_from_world_pose(min(reconstruction.reg_frame_ids()))
            return pycolmap.create_default_bundle_adjuster(
                self.ba_options, config, reconstruction).solve().is_solution_usable()
        prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
        prior_options.prior_position_fallback_stddev = self.prior_stddev_m
        adjuster = pycolmap.create_pose_prior_bundle_adjuster(
            self.ba_options, prior_options, config, list(self.pose_priors), reconstruction)
        return adjuster.solve().is_solution_usable()


def dense_covisibility(reconstruction: pycolmap.Reconstruction,
                        options: RefineSettings) -> bool:
    """Whether the model is large and its reduced camera system dense enough for the later
    rounds to use the iterative Schur solver (``ba_iterative_min_*``)."""
    if not options.ba_iterative_min_images:
        return False
    if reconstruction.num_reg_images() < options.ba_iterative_min_images:
        return False
    share = covisible_share(reconstruction)
    logger.info("covisible image pairs: %.0f %% of %d images' pairs%s", 100 * share,
                reconstruction.num_reg_images(),
                "; the later rounds solve iteratively"
                if share >= options.ba_iterative_min_covisible_share else "")
    return share >= options.ba_iterative_min_covisible_share


def incremental_mapper_options(options: RefineSettings) -> pycolmap.IncrementalMapperOptions:
    """pycolmap's incremental-mapper options for the refinement's filtering, resection and
    threads (its ``filter_*``, ``num_threads`` and ``random_seed`` settings)."""
    mapper_options = pycolmap.IncrementalMapperOptions()
    mapper_options.filter_max_reproj_error = options.filter_max_reproj_error_px
    mapper_options.filter_min_tri_angle = options.filter_min_tri_angle_deg
    mapper_options.num_threads = options.num_threads
    mapper_options.random_seed = options.random_seed
    return mapper_options
