"""Position priors in the mapper: the database's priors on each located model's
cameras, its centres solved again with them in their metric frame
(:func:`colmap_sdr.locations.with_priors.locate_with_priors`), and what they did, for the report.

A model with three or more priors is made metric: the lines-only centres are aligned to the
priors (a robust similarity, :func:`colmap_sdr.colmap.pose_priors.align_to_priors`), which gives the
rotation from the rotations' frame to the priors'; then the centres are solved from the lines
and the priors together, and the priors the solve finds far off are rejected. The refinement
then poses the cameras in the priors' frame (each rotation R_i becomes R_i R^T) and holds every
bundle adjustment to the kept priors. A model with fewer priors, or whose solve fails, keeps
its lines-only centres and is refined as without priors.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from ..colmap.pose_priors import ImagePriors, align_to_priors
from ..core.status import Status
from ..core.view_graph import ViewGraph
from ..locations.with_priors import PositionPriors, PriorLocationOptions, locate_with_priors
from .conditioning import conditioned
from .options import MapperOptions
from .results import LineStage, LocatedModel, LocationStage, ModelPriors
from .stages import induced_lines

logger = logging.getLogger(__name__)

# A model needs this many priors to be put in their frame: two fix the scale, a third the
# rotation about the line through them.
MIN_PRIORS_PER_MODEL = 3


def node_priors(view_graph: ViewGraph, priors: ImagePriors) -> dict[int, int]:
    """View-graph node -> row of ``priors``, for the images the view graph holds."""
    rows = {int(image_id): row for row, image_id in enumerate(priors.image_ids)}
    return {node: rows[int(image_id)] for node, image_id in enumerate(view_graph.image_ids)
            if int(image_id) in rows}


def _prior_threshold_m(covariances: np.ndarray, options: PriorLocationOptions) -> float:
    """The alignment's inlier distance: three of the priors' largest standard deviations
    (their median), or of ``prior_stddev_m`` where they have none or are not trusted."""
    has = np.all(np.isfinite(covariances), axis=(1, 2))
    if not options.use_covariances or not np.any(has):
        return 3.0 * options.prior_stddev_m
    largest = np.sqrt(np.linalg.eigvalsh(covariances[has])[:, -1])
    return 3.0 * float(np.median(largest))


def locate_model_with_priors(model: LocatedModel, lines: LineStage, priors: ImagePriors,
                             rows: dict[int, int], options: PriorLocationOptions) -> LocatedModel:
    """``model`` with its centres solved again with its cameras' priors (module docstring), or
    as it was with its :class:`ModelPriors` noting why not."""
    mine = [(k, rows[int(node)]) for k, node in enumerate(model.nodes) if int(node) in rows]
    local = np.array([k for k, _ in mine], dtype=np.int64)
    picked = np.array([row for _, row in mine], dtype=np.int64)
    positions = priors.positions_m[picked] if picked.size else np.zeros((0, 3))
    covariances = priors.covariances_m2[picked] if picked.size else np.zeros((0, 3, 3))
    unsolved = ModelPriors(model.nodes[local], positions, covariances,
                           np.zeros(local.size, dtype=bool), np.full(local.size, np.nan))
    if local.size < MIN_PRIORS_PER_MODEL:
        if local.size:
            logger.info("a %d-camera model: %d position prior(s), fewer than %d; mapped without "
                        "them", model.nodes.size, local.size, MIN_PRIORS_PER_MODEL)
        return dataclasses.replace(model, priors=dataclasses.replace(
            unsolved, message=f"{local.size} prior(s), fewer than {MIN_PRIORS_PER_MODEL}"))
    edges, directions = induced_lines(lines, model.nodes)
    threshold = _prior_threshold_m(covariances, options)
    alignment = align_to_priors(model.centres, local, positions, threshold)
    if alignment is None:
        message = "no similarity takes the lines-only centres to the priors"
        logger.warning("a %d-camera model: %s; mapped without them", model.nodes.size, message)
        return dataclasses.replace(model, priors=dataclasses.replace(
            unsolved, status=Status.NUMERICAL_ERROR, message=message))
    solved = locate_with_priors(
        model.nodes.size, edges, directions,
        PositionPriors(local, positions, covariances), options,
        rotation=alignment.rotation, start=alignment.moved, start_inliers=alignment.inliers)
    record = ModelPriors(model.nodes[local], positions, covariances, solved.rejected,
                         solved.residuals_m, solved.status, solved.message)
    if not record.used:
        logger.warning("a %d-camera model: the location solve with its priors failed (%s); "
                       "mapped without them", model.nodes.size, solved.message)
        return dataclasses.replace(model, priors=record)
    logger.info("a %d-camera model: centres solved with %d position prior(s), %d rejected, "
                "median residual %.3g m", model.nodes.size, local.size, record.rejected.sum(),
                float(np.nanmedian(solved.residuals_m[~solved.rejected]))
                if np.any(~solved.rejected) else float("nan"))
    return dataclasses.replace(model, centres=solved.locations, frame_rotation=solved.rotation,
                               priors=record)


def prior_stage(locations: LocationStage, lines: LineStage, view_graph: ViewGraph,
                priors: ImagePriors, options: MapperOptions) -> LocationStage:
    """Every located model with its priors (:func:`locate_model_with_priors`), conditioned
    again on its new centres (:func:`.conditioning.conditioned`: metric centres are not
    solved again from the points); the stage as it was when the database has none or
    ``priors.use_priors`` is off."""
    if not options.priors.use_priors or not priors.num_priors:
        return locations
    rows = node_priors(view_graph, priors)
    models = tuple(
        conditioned(locate_model_with_priors(model, lines, priors, rows, options.priors), options)
        for model in locations.models)
    return dataclasses.replace(locations, models=models)
