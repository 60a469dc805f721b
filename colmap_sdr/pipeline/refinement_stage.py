"""Stage 6 of the mapper: triangulation, rounds of robust bundle adjustment and resection by
pycolmap, per located model, largest first (:mod:`colmap_sdr.colmap.refinement_job`).

The mapper runs it in a child process (:mod:`colmap_sdr.colmap.child`): a bundle-adjustment round
is one C++ call of tens of seconds on a few hundred images, which a Ctrl-C or SIGTERM could only
stop at its end; the parent waits for the child and stops it within a second. The child gets a
:class:`~colmap_sdr.colmap.refinement_job.RefinementJob` of arrays (not the stages' results, whose
classes would make it import every numerical stage), reads the database itself and returns the
:class:`~colmap_sdr.colmap.refinement_job.RefinedModel` objects the stage hands on.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..colmap.child import Child
from ..colmap.refinement_job import ModelToRefine, RefinedModel, RefinementJob, refine_models
from ..core.timing import StageTimer
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from .options import MapperOptions
from .results import LocatedModel, LocationStage, RefinementStage, RotationStage

__all__ = ["RefinedModel", "RefinementStage", "refinement_job", "refinement_stage"]

logger = logging.getLogger(__name__)


def _model_to_refine(model: LocatedModel, duplicate_of: np.ndarray,
                     use_covariances: bool) -> ModelToRefine:
    """The arrays of one located model the refinement reads, with the repeats of its images
    (:mod:`colmap_sdr.colmap.duplicates`) at their original's centre: the global stages never
    see a repeat (no baseline, no line), but bundle adjustment refines it from the start, as
    if the same camera had taken the picture again."""
    copies = np.flatnonzero(np.isin(duplicate_of, model.nodes))
    originals = np.searchsorted(model.nodes, duplicate_of[copies])
    order = np.argsort(np.concatenate([model.nodes, copies]), kind="stable")
    metric = model.priors is not None and model.priors.used
    kept = model.priors.kept if metric else np.zeros(0, dtype=bool)
    return ModelToRefine(
        nodes=np.concatenate([model.nodes, copies])[order],
        centres=np.concatenate([model.centres, model.centres[originals]])[order],
        reposition=model.reposition,
        reposition_from_centres=model.conditioning is not None
        and model.conditioning.general_position,
        frame_rotation=model.frame_rotation,
        prior_nodes=model.priors.nodes[kept] if metric else np.zeros(0, dtype=np.int64),
        prior_positions_m=model.priors.positions_m[kept] if metric else np.zeros((0, 3)),
        # Covariances not trusted: NaN, so that bundle adjustment takes prior_stddev_m.
        prior_covariances_m2=(model.priors.covariances_m2[kept] if metric and use_covariances
                              else np.full((int(kept.sum()), 3, 3), np.nan)),
        rig_calibration=model.rig_calibration)


def _repeats_posed(rotations: np.ndarray, track_pairs: np.ndarray,
                   duplicate_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rotations with each repeat given its original's, and the track pairs with each
    repeat paired with its original: its matches, at the same pixels, join its original's
    tracks."""
    copies = np.flatnonzero(duplicate_of >= 0)
    if not copies.size:
        return rotations, track_pairs
    rotations = rotations.copy()
    rotations[copies] = rotations[duplicate_of[copies]]
    pairs = np.column_stack([duplicate_of[copies], copies])
    return rotations, np.concatenate([track_pairs, pairs]).astype(np.int64)


def refinement_job(
    database_path: Path,
    image_path: Path,
    view_graph: ViewGraph,
    rotations: RotationStage,
    locations: LocationStage,
    options: MapperOptions,
) -> RefinementJob:
    """The refinement's input: the located models' arrays, the relative poses and the pairs
    whose matches make the tracks."""
    # Tracks come from every verified pair, as COLMAP's incremental mapper and GLOMAP's
    # retriangulation make them: a pair the rotation averaging rejected can hold right matches
    # under a poor relative pose, and the triangulator checks each track against the poses.
    # With the rotation-inlier pairs' tracks only, two dino views whose pairs were 8-40 deg
    # off the truth kept only each other and one neighbour, and were solved 11 deg and 12 cm
    # off, which neither bundle adjustment nor the weak-frame test could see (BENCHMARKS.md,
    # "Reliability round 2").
    inlier = rotations.inlier_edges
    posed_rotations, track_pairs = _repeats_posed(rotations.rotations, view_graph.edges,
                                                  view_graph.duplicate_of)
    return RefinementJob(
        database_path=Path(database_path), image_path=Path(image_path),
        image_ids=view_graph.image_ids, image_names=view_graph.image_names,
        rotations=posed_rotations, track_pairs=track_pairs,
        pose_pairs=view_graph.edges[inlier],
        relative_rotations=view_graph.relative_rotations[inlier],
        relative_translations=view_graph.relative_translations[inlier],
        num_inliers=view_graph.num_inliers[inlier],
        models=tuple(_model_to_refine(model, view_graph.duplicate_of,
                                      options.priors.use_covariances)
                     for model in locations.models),
        settings=options.refine_settings(),
    )


def refinement_stage(
    database_path: Path,
    image_path: Path,
    view_graph: ViewGraph,
    rotations: RotationStage,
    locations: LocationStage,
    options: MapperOptions,
    *,
    timer: StageTimer | None = None,
    child: Child | None = None,
) -> RefinementStage:
    """Posed, triangulated and bundle-adjusted reconstructions of the located models, largest
    first (:func:`~colmap_sdr.colmap.refinement_job.refine_models`); a model left with fewer
    than min_num_images registered images is dropped. A model the location stage marked for
    repositioning (``LocatedModel.reposition``) has its centres solved again from the points
    first.

    With ``options.refinement.register_left_out``, each model then registers by resection
    every image with verified pairs that no larger model holds: the images the global stages
    left out and those of smaller models. A smaller model keeps only its images no larger
    model registered, and is merged (dropped) when fewer than ``min_num_images`` remain.

    Parameters
    ----------
    timer : StageTimer, optional
        Gets the seconds of "database_cache", "triangulation", "positioning",
        "bundle_adjustment", "resection" and "colors".
    child : Child, optional
        A started child process to refine in (Ctrl-C stops it at once); by default, and for a
        view graph of fewer than ``options.refinement.refine_in_child_min_correspondences``
        verified correspondences, this one.

    Raises
    ------
    ReconstructionError
        No model kept ``min_num_images`` registered images; the child died.
    KeyboardInterrupt
        Ctrl-C (and the CLI's SIGTERM exception); a child is stopped at once.
    """
    job = refinement_job(database_path, image_path, view_graph, rotations, locations, options)
    for model in locations.models:
        if model.reposition:
            logger.warning("a %d-camera model: %s; its centres are solved again from the points",
                           model.nodes.size, "; ".join(model.conditioning.problems))
    if view_graph.points1.shape[0] < options.refinement.refine_in_child_min_correspondences:
        child = None  # a small refinement: its pycolmap calls are short (see the option)
    outcome = (refine_models(job) if child is None else
               child.run(refine_models, job, what="triangulation and bundle adjustment"))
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
        models=outcome.models,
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
