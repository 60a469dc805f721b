"""The mapper's report: :class:`~.results.MapperReport` from the stage results (counts per
stage, each output model's location method, verdict and priors, and why each left-out image
was left out)."""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from ..colmap.statistics import model_statistics
from ..core.graph import induced_edge_mask
from ..core.status import Status
from ..locations.distributed import DistributedResult
from .conditioning import solve_problems
from .rig_report import rig_report
from .results import (LineStage, LocatedModel, LocationStage, MapperReport, ModelReport,
                      RefinementStage, RigidityStage, RotationStage)

if TYPE_CHECKING:
    import pycolmap

    from ..colmap.pose_priors import ImagePriors
    from ..colmap.refinement_job import RefinedModel
    from ..core.view_graph import ViewGraph

logger = logging.getLogger(__name__)


# Median angle (deg) between a model's baselines c_i - c_j and their pairs' two-view
# translations, past which its centres are not those the verified pairs saw. Measured on the
# final models: 2.1 on dino, 3.6 on 8 fountain-P11 views, 9.1 on templeSparseRing-noK (its
# pairs verified under a focal length guessed at half the true one); 57 on three temple views
# positioned from the points to 0.15 m on a 0.1 m object, with the verdict "good".
BASELINE_DISAGREEMENT_MAX_DEG = 30.0


def baseline_disagreement_deg(reconstruction: pycolmap.Reconstruction,
                              view_graph: ViewGraph) -> float:
    """The median angle (deg) between the model's baseline ``c_i - c_j`` of each verified pair
    of its registered images and that pair's translation, ``R_j^T t_ij`` in the model's frame
    (the two-view geometry's ``cam2_from_cam1 = [R_ij | t_ij]`` gives ``t_ij ~ R_j (c_i -
    c_j)``); NaN when no pair has two posed images."""
    poses = {}
    for image_id in reconstruction.reg_image_ids():
        pose = reconstruction.image(image_id).cam_from_world()
        rotation = pose.rotation.matrix()
        poses[int(image_id)] = (rotation, -rotation.T @ pose.translation)
    angles = []
    for (i, j), translation in zip(view_graph.edges, view_graph.relative_translations):
        first, second = poses.get(int(view_graph.image_ids[i])), poses.get(
            int(view_graph.image_ids[j]))
        if first is None or second is None:
            continue
        baseline, seen = first[1] - second[1], second[0].T @ translation
        norms = np.linalg.norm(baseline) * np.linalg.norm(seen)
        if norms > 0:
            angles.append(np.degrees(np.arccos(np.clip(baseline @ seen / norms, -1.0, 1.0))))
    return float(np.median(angles)) if angles else math.nan


def _model_report(index: int, model: RefinedModel, located: LocatedModel,
                  lines: LineStage, view_graph: ViewGraph) -> ModelReport:
    result, nodes = located.result, located.nodes
    certified = result.certified
    if isinstance(result, DistributedResult):
        gaps = [r.spectral_gap for r in result.patch_results]
        # The smallest gap of the patches that have one (an LS patch's is NaN).
        gap = min((g for g in gaps if not math.isnan(g)), default=math.nan)
        method, num_patches = "sdr-distributed", len(gaps)
    else:
        method, gap, num_patches = result.method, result.spectral_gap, 0
    if located.sdr_skipped:
        # No SDR ran: the centres are the points' (the LS start only stood by).
        method, gap, certified = "points", math.nan, None
    counts = model_statistics(model.reconstruction)
    problems = model_problems(counts.num_points3D, result.status, certified)
    if located.reposition or (located.priors is not None and located.priors.used):
        # The exported centres come from the points or the priors, not from the doubtful SDR
        # solve.
        problems = [p for p in problems if p == "no 3D points"]
    else:
        problems += [p for p in located.conditioning.problems if p not in problems]
    disagreement = baseline_disagreement_deg(model.reconstruction, view_graph)
    if disagreement > BASELINE_DISAGREEMENT_MAX_DEG:
        problems.append(f"its centres disagree with the verified pairs (a baseline "
                        f"{disagreement:.0f} deg off its pair's translation at the median)")
    return ModelReport(
        index=index,
        num_cameras_rigid=int(nodes.size),
        num_reg_images=counts.num_reg_images,
        num_resected=int(model.resected_nodes.size),
        num_points3D=counts.num_points3D,
        num_observations=counts.num_observations,
        mean_reprojection_error_px=counts.mean_reprojection_error_px,
        location_method=method,
        location_status=result.status.name,
        spectral_gap=float(gap),
        certified=certified,
        num_lines=int(induced_edge_mask(lines.edges, nodes).sum()),
        num_patches=num_patches,
        num_color_images=model.num_color_images,
        verdict="suspect" if problems else "good",
        problems=problems,
        collinearity=located.conditioning.collinearity,
        location_problems=list(located.conditioning.problems),
        repositioned=located.reposition,
        baseline_disagreement_deg=disagreement,
    )


def model_problems(num_points3D: int, location_status: Status, certified: bool | None) -> list[str]:
    """Why a model should not be trusted like a good one (empty when nothing is wrong)."""
    return (["no 3D points"] if num_points3D == 0 else []) + solve_problems(location_status,
                                                                           certified)


def _first_dropping_stage(
    view_graph: ViewGraph, rotations: RotationStage, lines: LineStage,
    models: list[np.ndarray], min_num_images: int,
) -> dict[int, str]:
    """Why each node outside every model was left out, by the first stage that dropped it."""
    n = view_graph.num_nodes
    has_pair = np.zeros(n, dtype=bool)
    has_pair[view_graph.edges.ravel()] = True
    kept = np.zeros(n, dtype=bool)
    kept[rotations.kept_nodes] = True
    with_line = np.zeros(n, dtype=bool)
    with_line[lines.edges.ravel()] = True
    in_model = np.zeros(n, dtype=bool)
    for nodes in models:
        in_model[nodes] = True
    reasons = {}
    for node in np.flatnonzero(~in_model):
        original = int(view_graph.duplicate_of[node])
        if original >= 0:
            reasons[node] = (f"a copy of {view_graph.image_names[original]} (no baseline), "
                             "which no model holds")
        elif not has_pair[node]:
            reasons[node] = "no verified image pair with enough inlier matches"
        elif not rotations.in_large_part[node]:
            reasons[node] = (
                f"in a connected part of the view graph with fewer than {min_num_images} images"
            )
        elif not kept[node]:
            reasons[node] = (
                "rotation outlier: its relative rotations disagree with the averaged rotations"
            )
        elif not with_line[node]:
            reasons[node] = (
                "only degenerate pairwise lines (too little parallax or no clear epipolar plane)"
            )
        else:
            reasons[node] = (
                f"not in a parallel rigid component of at least {min_num_images} cameras"
            )
    return reasons


def _left_out_images(view_graph: ViewGraph, rotations: RotationStage, lines: LineStage,
                     locations: LocationStage, refined: RefinementStage,
                     min_num_images: int) -> list[dict[str, str]]:
    """``{"image_name", "reason"}`` of every image no output model holds, each logged."""
    reasons = {
        **_first_dropping_stage(
            view_graph, rotations, lines, [m.nodes for m in locations.models], min_num_images
        ),
        **locations.left_out,
    }
    if refined.resection_tried:
        # Resection is offered only the images with a verified pair.
        paired = set(view_graph.edges.ravel().tolist())
        reasons = {k: f"{why}; resection did not register it either (too few matches to a "
                      "model's points)" if k in paired else why
                   for k, why in reasons.items()}
    reasons.update(refined.left_out)
    # A node resection (or a larger model) registered is not left out, whatever dropped it.
    for node in refined.registered:
        reasons.pop(int(node), None)
    left_out = [
        {"image_name": view_graph.image_names[k], "reason": reasons[k]} for k in sorted(reasons)
    ]
    for entry in left_out:
        logger.info("left out %s: %s", entry["image_name"], entry["reason"])
    return left_out


def mapper_report(
    view_graph: ViewGraph,
    rotations: RotationStage,
    lines: LineStage,
    rigidity: RigidityStage,
    locations: LocationStage,
    refined: RefinementStage,
    min_num_images: int,
    *,
    timings_s: dict[str, float],
    focal_calibration: dict[str, Any] | None = None,
    priors: ImagePriors | None = None,
    refine_sensor_from_rig: bool = False,
) -> MapperReport:
    """The report of one mapper run from its stage results; logs every left-out image.

    An image's reason is that of the last stage that dropped it: bundle adjustment, then the
    location stage, then the first of the view graph, rotation, line and rigidity stages.
    """
    left_out = _left_out_images(view_graph, rotations, lines, locations, refined,
                                min_num_images)
    models = [dataclasses.replace(
        _model_report(index, model, located, lines, view_graph),
        priors=prior_report(model, located, view_graph, priors) if priors else {},
        rigs=rig_report(model, located, refine_sensor_from_rig))
        for index, model in enumerate(refined.models)
        for located in (locations.models[model.model_index],)]
    # A repeat starts at its original's pose (refinement_stage), whatever located the rest.
    posed = sorted(
        (int(node), index, "original" if view_graph.duplicate_of[node] >= 0 else how)
        for index, (model, report) in enumerate(zip(refined.models, models))
        for nodes, how in ((model.located_nodes, report.location_method),
                           (model.resected_nodes, "resection"))
        for node in nodes
    )
    main, copies = models[0], duplicate_images(view_graph)
    return MapperReport(
        num_images=view_graph.num_nodes,
        num_verified_pairs=view_graph.num_edges,
        num_images_with_pairs=int(np.unique(view_graph.edges).size),
        num_rotation_nodes=int(rotations.kept_nodes.size),
        num_rotation_edges=int(rotations.inlier_edges.size),
        rotation_outlier_edges=rotations.num_outlier_edges,
        rotation_status=rotations.status.name,
        rotation_stop_reason=rotations.stop_reason.name,
        num_lines=lines.num_lines,
        num_degenerate_lines=lines.num_degenerate,
        rigid_component_sizes=list(rigidity.component_sizes),
        num_models=len(models),
        num_reg_images=sum(m.num_reg_images for m in models),
        spectral_gap=main.spectral_gap,
        certified=main.certified,
        mean_reprojection_error_px=main.mean_reprojection_error_px,
        models=models,
        timings_s=timings_s,
        left_out_images=left_out,
        posed_images=[{"image_name": view_graph.image_names[node], "model": index,
                       "posed_by": how} for node, index, how in posed],
        focal_calibration=dict(focal_calibration or {}),
        duplicate_images=copies,
        warnings=report_warnings(copies, models, rig_sensors=_rig_sensors(refined)
                                 if not rotations.rig else 1),
    )


def _rig_sensors(refined: RefinementStage) -> int:
    """The most cameras of any rig of the output models (1: no rig of several)."""
    return max((rig.num_sensors() for model in refined.models
                for rig in model.reconstruction.rigs.values()), default=1)


def duplicate_images(view_graph: ViewGraph) -> list[dict[str, str]]:
    """``{"image_name", "duplicate_of"}`` of every image the view graph found a copy of another
    (:mod:`colmap_sdr.colmap.duplicates`)."""
    names = view_graph.image_names
    return [{"image_name": names[node], "duplicate_of": names[original]}
            for node, original in enumerate(view_graph.duplicate_of.tolist()) if original >= 0]


def report_warnings(copies: list[dict[str, str]], models: list[ModelReport], *,
                    rig_sensors: int = 1) -> list[str]:
    """What the user should know although the models are written: images left out as copies of
    others, models whose point colours miss some or all of their images (each logged as a
    warning where it was found), a rig of ``rig_sensors`` cameras left unsolved as a rig
    (``rigs.use_rigs`` off), and models whose rigs fix no metric scale."""
    warnings = []
    if rig_sensors > 1:
        # rigs.use_rigs off: each image is solved on its own, the rig's known offsets do not
        # fix the scale, and its sensors' relative poses come back scaled with the model.
        warnings.append(f"the database describes a rig of {rig_sensors} cameras, which "
                        "rigs.use_rigs = false leaves unsolved as a rig: each image is posed on "
                        "its own, so the model is not metric and its rig offsets are scaled "
                        "with it")
        logger.warning("%s", warnings[-1])
    for model in models:
        if model.rigs and not model.rigs["metric"]:
            why = {"estimated, refined": "the database leaves some sensor poses unknown, so "
                                         "they were estimated and refined",
                   "database, refined": "ba_refine_sensor_from_rig refines the known sensor "
                                        "poses"}.get(model.rigs["calibration"],
                                                     "its sensors' offsets fix no scale")
            warnings.append(f"model {model.index}: {why}; the model is not metric (its scale "
                            "is arbitrary)")
            logger.warning("%s", warnings[-1])
    if copies:
        named = [f"{c['image_name']} (of {c['duplicate_of']})" for c in copies[:5]]
        warnings.append(f"{len(copies)} image(s) repeat another image (no baseline between "
                        "them): the global stages left them out, each is posed beside its "
                        f"original: {', '.join(named)}{', ...' if len(copies) > 5 else ''}")
    for model in models:
        found = model.num_color_images
        if found is not None and found < model.num_reg_images:
            warnings.append(
                f"model {model.index}: only {found} of its {model.num_reg_images} images were "
                "found in the image folder for the point colours; points seen only in the "
                f"others are black{' (all of them)' if found == 0 else ''}")
    return warnings


def prior_report(model: RefinedModel, located: LocatedModel, view_graph: ViewGraph,
                 priors: ImagePriors) -> dict:
    """The priors of one output model for the report: their frame, how many, which images'
    were rejected, and the distances (m) of the kept ones from the refined centres (empty
    when the model had none)."""
    record = located.priors
    if record is None or not record.nodes.size:
        return {}
    reconstruction = model.reconstruction
    distances = []
    for node, position in zip(record.nodes[record.kept], record.positions_m[record.kept]):
        image_id = int(view_graph.image_ids[node])
        if reconstruction.exists_image(image_id) and reconstruction.image(image_id).has_pose:
            centre = reconstruction.image(image_id).projection_center()
            distances.append(float(np.linalg.norm(centre - position)))
    return {
        "frame": priors.frame if record.used else "none (the model is not metric)",
        "origin_wgs84": list(priors.origin_wgs84) if record.used and priors.origin_wgs84
        else None,
        "num_priors": int(record.nodes.size),
        "used": record.used,
        "status": record.status.name if record.status is not None else None,
        "message": record.message,
        "num_rejected": int(record.rejected.sum()),
        "rejected_images": [view_graph.image_names[node] for node in record.nodes[record.rejected]],
        "residual_median_m": float(np.median(distances)) if distances and record.used else None,
        "residual_max_m": float(np.max(distances)) if distances and record.used else None,
    }
