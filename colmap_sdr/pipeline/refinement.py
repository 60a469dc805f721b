"""Stage 6 of the mapper: triangulation, rounds of robust bundle adjustment and resection by
pycolmap, per located model, largest first (:mod:`colmap_sdr.colmap.refine_models`).

The mapper runs it in a child process (:mod:`colmap_sdr.colmap.child`): a bundle-adjustment round
is one C++ call of tens of seconds on a few hundred images, which a Ctrl-C or SIGTERM could only
stop at its end; the parent waits for the child and stops it within a second. The child gets a
:class:`~colmap_sdr.colmap.refine_models.RefinementJob` of arrays (not the stages' results, whose
classes would make it import every numerical stage) and reads the database itself.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..colmap.child import Child
from ..colmap.refine import Timer
from ..colmap.refine_models import ModelToRefine, RefinementJob, refine_models, refine_models_timed
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from .conditioning import assess_location
from .options import MapperOptions
from .results import Conditioning, LocationStage, RefinedModel, RefinementStage, RotationStage

__all__ = ["RefinedModel", "RefinementStage", "refinement_job", "refinement_stage"]

logger = logging.getLogger(__name__)


def refinement_job(
    database_path: Path,
    image_path: Path,
    view_graph: ViewGraph,
    rotations: RotationStage,
    locations: LocationStage,
    options: MapperOptions,
) -> tuple[RefinementJob, tuple[Conditioning, ...]]:
    """The refinement's input, and each located model's conditioning
    (:func:`~.conditioning.assess_location`), which decides its repositioning."""
    in_model = np.zeros(view_graph.num_nodes, dtype=bool)
    for model in locations.models:
        in_model[model.nodes] = True
    # Tracks come from the rotation-inlier pairs, plus every pair of an image outside the
    # located models: all such an image has, and what resection needs to see the points.
    touching = np.flatnonzero((~in_model)[view_graph.edges].any(axis=1)) \
        if options.refinement.register_left_out else np.zeros(0, dtype=np.int64)
    pairs = np.union1d(rotations.inlier_edges, touching).astype(np.int64)
    conditionings, models = [], []
    for model in locations.models:
        conditioning = assess_location(model, options.collinear_ratio_max,
                                       options.line_residual_p90_max_deg)
        metric = model.priors is not None and model.priors.used
        # Priors fix what an ill-posed problem leaves free (the spacing along a road): the
        # centres solved with them are kept.
        reposition = (conditioning.ill_posed and options.location_fallback == "points"
                      and not metric)
        if reposition:
            logger.warning("a %d-camera model: %s; its centres are solved again from the points",
                           model.nodes.size, "; ".join(conditioning.problems))
        conditionings.append(conditioning)
        kept = model.priors.kept if metric else np.zeros(0, dtype=bool)
        models.append(ModelToRefine(
            nodes=model.nodes, centres=model.centres, reposition=reposition,
            reposition_from_centres=conditioning.general_position,
            frame_rotation=model.frame_rotation,
            prior_nodes=model.priors.nodes[kept] if metric else np.zeros(0, dtype=np.int64),
            prior_positions_m=model.priors.positions_m[kept] if metric else np.zeros((0, 3)),
            # Covariances not trusted: NaN, so that bundle adjustment takes prior_stddev_m.
            prior_covariances_m2=(model.priors.covariances_m2[kept]
                                  if metric and options.priors.use_covariances
                                  else np.full((int(kept.sum()), 3, 3), np.nan))))
    inlier = rotations.inlier_edges
    job = RefinementJob(
        database_path=Path(database_path), image_path=Path(image_path),
        image_ids=view_graph.image_ids, image_names=view_graph.image_names,
        rotations=rotations.rotations, track_pairs=view_graph.edges[pairs],
        pose_pairs=view_graph.edges[inlier],
        relative_rotations=view_graph.relative_rotations[inlier],
        relative_translations=view_graph.relative_translations[inlier],
        num_inliers=view_graph.num_inliers[inlier], models=tuple(models),
        settings=options.refine_settings(),
    )
    return job, tuple(conditionings)


def refinement_stage(
    database_path: Path,
    image_path: Path,
    view_graph: ViewGraph,
    rotations: RotationStage,
    locations: LocationStage,
    options: MapperOptions,
    *,
    timer: Timer | None = None,
    child: Child | None = None,
) -> RefinementStage:
    """Posed, triangulated and bundle-adjusted reconstructions of the located models, largest
    first (:func:`~colmap_sdr.colmap.refine_models.refine_models`); a model left with fewer
    than min_num_images registered images is dropped.

    With ``options.refinement.register_left_out``, each model then registers by resection every image with
    verified pairs that no larger model holds: the images the global stages left out and those
    of smaller models. A smaller model keeps only its images no larger model registered, and
    is merged (dropped) when fewer than ``min_num_images`` remain.

    Parameters
    ----------
    timer : callable, optional
        ``timer(name)``, a context manager factory, times "database_cache", "triangulation",
        "positioning", "bundle_adjustment", "resection" and "colors". With ``child``, a
        :class:`~colmap_sdr.core.timing.StageTimer` (the child's seconds are added to it).
    child : Child, optional
        A started child process to refine in (Ctrl-C stops it at once); by default, and for a
        view graph of fewer than ``options.refinement.refine_in_child_min_correspondences`` verified
        correspondences, this one.

    Raises
    ------
    ReconstructionError
        No model kept ``min_num_images`` registered images; the child died.
    KeyboardInterrupt
        Ctrl-C (and the CLI's SIGTERM exception); a child is stopped at once.
    """
    job, conditionings = refinement_job(database_path, image_path, view_graph, rotations,
                                        locations, options)
    if view_graph.points1.shape[0] < options.refinement.refine_in_child_min_correspondences:
        child = None  # a small refinement: its pycolmap calls are short (see the option)
    if child is None:
        outcome = refine_models(job, *(() if timer is None else (timer,)))
    else:
        outcome = child.run(refine_models_timed, job,
                            what="triangulation and bundle adjustment")
        if timer is not None:
            timer.add(outcome.seconds)
    if not outcome.models:
        raise ReconstructionError(
            f"bundle adjustment left no model with {options.min_num_images} registered images; "
            "check the matches (too few well-triangulated points)"
        )
    registered = np.zeros(view_graph.num_nodes, dtype=bool)
    registered[outcome.registered] = True
    return RefinementStage(
        models=tuple(
            RefinedModel(
                reconstruction=model.reconstruction,
                located=locations.models[model.model_index],
                located_nodes=model.located_nodes, resected_nodes=model.resected_nodes,
                conditioning=conditionings[model.model_index], repositioned=model.repositioned,
            )
            for model in outcome.models
        ),
        left_out={
            **{int(node): "deregistered after bundle adjustment: too few well-triangulated points"
               for model in locations.models for node in model.nodes if not registered[node]},
            **{int(node): "its rigid model merged into a larger one by resection, which this "
                          "camera sees too few points of to join"
               for node in outcome.merged if not registered[node]},
        },
        registered=outcome.registered,
        resection_tried=options.refinement.register_left_out,
    )
