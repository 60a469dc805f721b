"""The mapper's report (:class:`MapperReport` from the stage results) and the run report of
``reconstruct`` and ``mapper``: JSON, a short text summary and a top-view plot.

``report.json`` holds every count the stages produced (images skipped and why, database
counts, the mapper's per-stage report with rotation outliers, rigid component sizes, the SDR's
spectral gap and certificate, reprojection errors, left-out images, timings); ``report.txt``
the few lines a user reads first; ``cameras.png`` the main model's camera centres seen from
above.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..colmap.output import PYCOLMAP_VERSION
from ..colmap.refine import model_statistics
from ..core.graph import induced_edge_mask
from ..core.status import Status
from ..evaluation.plots import plot_top_view
from ..evaluation.poses import CameraPoses
from ..locations.distributed import DistributedResult
from .conditioning import solve_problems
from .results import (LineStage, LocationStage, MapperReport, MapperResult, ModelReport,
                      RefinedModel, RefinementStage, RigidityStage, RotationStage)

if TYPE_CHECKING:
    import pycolmap

    from ..colmap.priors import ImagePriors
    from ..core.view_graph import ViewGraph

logger = logging.getLogger(__name__)


def _model_report(index: int, model: RefinedModel, lines: LineStage) -> ModelReport:
    result, nodes = model.located.result, model.located.nodes
    certified = result.certified
    if isinstance(result, DistributedResult):
        gaps = [r.spectral_gap for r in result.patch_results]
        # The smallest gap of the patches that have one (an LS patch's is NaN).
        gap = min((g for g in gaps if not math.isnan(g)), default=math.nan)
        method, num_patches = "sdr-distributed", len(gaps)
    else:
        method, gap, num_patches = result.method, result.spectral_gap, 0
    if model.located.sdr_skipped:
        # No SDR ran: the centres are the points' (the LS start only stood by).
        method, gap, certified = "points", math.nan, None
    counts = model_statistics(model.reconstruction)
    problems = model_problems(counts.num_points3D, result.status, certified)
    if model.repositioned or (model.located.priors is not None and model.located.priors.used):
        # The exported centres come from the points or the priors, not from the doubtful SDR
        # solve.
        problems = [p for p in problems if p == "no 3D points"]
    else:
        problems += [p for p in model.conditioning.problems if p not in problems]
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
        verdict="suspect" if problems else "good",
        problems=problems,
        collinearity=model.conditioning.collinearity,
        location_problems=list(model.conditioning.problems),
        repositioned=model.repositioned,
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
        if not has_pair[node]:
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
) -> MapperReport:
    """The report of one mapper run from its stage results; logs every left-out image.

    An image's reason is that of the last stage that dropped it: bundle adjustment, then the
    location stage, then the first of the view graph, rotation, line and rigidity stages.
    """
    reasons = {
        **_first_dropping_stage(
            view_graph, rotations, lines, [m.nodes for m in locations.models], min_num_images
        ),
        **locations.left_out,
    }
    if refined.resection_tried:
        reasons = {k: f"{why}; resection did not register it either (too few matches to a "
                      "model's points)" if not why.startswith("no verified") else why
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
    models = [dataclasses.replace(_model_report(index, model, lines),
                                  priors=prior_report(model, view_graph, priors) if priors else {})
              for index, model in enumerate(refined.models)]
    posed = sorted(
        (int(node), index, how)
        for index, (model, report) in enumerate(zip(refined.models, models))
        for nodes, how in ((model.located_nodes, report.location_method),
                           (model.resected_nodes, "resection"))
        for node in nodes
    )
    main = models[0]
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
    )


def _json_ready(value: Any) -> Any:
    """Replace NaN and infinities (invalid JSON) by None, recursively; paths and enums become
    strings."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, enum.Enum):
        return value.value
    return value


# ------------------------------------------------------------------------------------------
# position priors (issue 14)


def prior_report(model: RefinedModel, view_graph: ViewGraph, priors: ImagePriors) -> dict:
    """The priors of one output model for the report: their frame, how many, which images'
    were rejected, and the distances (m) of the kept ones from the refined centres (empty
    when the model had none)."""
    record = model.located.priors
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


def prior_text(model: dict) -> str:
    """One line of the report's text for a model's priors ("" without priors)."""
    entry = model.get("priors") or {}
    if not entry:
        return ""
    if not entry["used"]:
        return f"  priors: {entry['num_priors']}, not used ({entry['message']})"
    origin = entry.get("origin_wgs84")
    frame = (f"ENU about {origin[0]:.7f}, {origin[1]:.7f}, {origin[2]:.2f} m" if origin
             else entry["frame"])
    rejected = entry["rejected_images"]
    return (f"  priors: {entry['num_priors']} in {frame}; {entry['num_rejected']} rejected"
            f"{' (' + ', '.join(rejected[:5]) + (', ...' if len(rejected) > 5 else '') + ')' if rejected else ''}"
            f"; residual median {_metres(entry['residual_median_m'])}, max "
            f"{_metres(entry['residual_max_m'])}")


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g} m"


def build_report(
    mapper_result: MapperResult,
    *,
    inputs: Mapping[str, Any],
    database: Mapping[str, Any] | None = None,
    skipped_files: list[tuple[str, str]] | None = None,
    timings_s: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Collect one run's report as a JSON-ready dict.

    Parameters
    ----------
    mapper_result : MapperResult
        What :func:`colmap_sdr.mapper.run_mapper` returned.
    inputs : mapping
        Paths and settings of the run (image folder, database, output folder, options).
    database : mapping, optional
        Counts of the feature stage (``reconstruct`` only).
    skipped_files : list of (name, reason), optional
        Files of the image folder that were not used.
    timings_s : mapping, optional
        Seconds of the whole run's stages in order (the mapper's own stages are in its report).

    Returns
    -------
    dict
    """
    from .. import __version__

    models = []
    for index, reconstruction in mapper_result.reconstructions.items():
        counts = model_statistics(reconstruction)
        models.append({
            "index": index,
            "num_reg_images": counts.num_reg_images,
            "num_points3D": counts.num_points3D,
            "mean_track_length": counts.mean_track_length,
            "mean_reprojection_error_px": counts.mean_reprojection_error_px,
        })
    report = {
        "colmap_sdr_version": __version__,
        "pycolmap_version": PYCOLMAP_VERSION,
        "inputs": dict(inputs),
        "skipped_files": [{"file": name, "reason": reason} for name, reason in skipped_files or []],
        "database": dict(database or {}),
        "mapper": mapper_result.report.to_dict(),
        "models": models,
        "timings_s": dict(timings_s or {}),
    }
    return _json_ready(report)


def report_text(report: Mapping[str, Any]) -> str:
    """The short summary a user reads first (a few lines, no trailing newline)."""
    mapper = report["mapper"]
    lines = []
    if report["database"]:
        db = report["database"]
        lines.append(
            f"images: {db['num_images']} in the database ({db['num_extracted']} extracted, "
            f"{db['num_reused']} reused), {len(report['skipped_files'])} files skipped, "
            f"{db['num_verified_pairs']} verified pairs"
        )
    lines.append(
        f"view graph: {mapper['num_images']} images, {mapper['num_verified_pairs']} pairs; "
        f"rotations kept {mapper['num_rotation_nodes']} cameras, removed "
        f"{mapper['rotation_outlier_edges']} outlier pairs"
    )
    calibration = mapper.get("focal_calibration") or {}
    if calibration.get("outcome") not in (None, "not needed", "disabled"):
        focal = ", ".join(f"{_number(c.get('focal_before_px'), '.0f')} -> "
                          f"{_number(c.get('focal_after_px'), '.0f')} px"
                          for c in calibration.get("cameras", [])[:4])
        lines.append(f"focal calibration ({len(calibration.get('cameras', []))} cameras without "
                     f"a prior): {calibration['outcome']}{f'; {focal}' if focal else ''}")
    lines.append(
        f"lines: {mapper['num_lines']} ({mapper['num_degenerate_lines']} degenerate); "
        f"rigid components: {', '.join(map(str, mapper['rigid_component_sizes'][:8])) or 'none'}"
    )
    for model in mapper["models"]:
        gap = model["spectral_gap"]
        certified = {True: "certified", False: "not certified", None: "no certificate"}[
            model["certified"]]
        resected = model.get("num_resected") or 0
        lines.append(
            f"model {model['index']}: {model['num_reg_images']} images"
            f"{f' ({resected} by resection)' if resected else ''}, {model['num_points3D']} "
            f"points, reprojection error {_number(model['mean_reprojection_error_px'])} px, "
            + (f"centres from the points ({'; '.join(model['location_problems'])})"
               if model["location_method"] == "points" else
               f"locations {model['location_method']} {model['location_status']}, spectral gap "
               f"{_number(gap)} ({certified})"
               f"{'; centres solved again from the points' if model.get('repositioned') else ''}")
            + f"; {verdict_text(model)}"
        )
        if prior_text(model):
            lines.append(prior_text(model))
    if mapper["left_out_images"]:
        lines.append(f"left out {len(mapper['left_out_images'])} images:")
        lines += [f"  {e['image_name']}: {e['reason']}" for e in mapper["left_out_images"]]
    lines.append("time (s): " + ", ".join(
        f"{name} {_number(seconds, '.1f')}" for name, seconds in report["timings_s"].items()
    ))
    return "\n".join(lines)


def verdict_text(model: Mapping[str, Any]) -> str:
    """``"good"``, or ``"SUSPECT: <problems>"`` for one model of a report."""
    if model.get("verdict", "good") == "good":
        return "good"
    return "SUSPECT: " + "; ".join(model.get("problems", []))


def _number(value: float | None, spec: str = ".4g") -> str:
    return "n/a" if value is None else format(value, spec)


def write_report(
    output_path: str | Path,
    report: Mapping[str, Any],
    reconstructions: Mapping[int, pycolmap.Reconstruction],
) -> dict[str, Path]:
    """Write ``report.json``, ``report.txt`` and ``cameras.png`` into ``output_path``.

    Returns
    -------
    dict of str to Path
        The files written, by kind ("json", "text", "plot"; no plot without a model).
    """
    folder = Path(output_path)
    written = {"json": folder / "report.json", "text": folder / "report.txt"}
    written["json"].write_text(json.dumps(report, indent=2) + "\n")
    written["text"].write_text(report_text(report) + "\n")
    if reconstructions:
        main = reconstructions[min(reconstructions)]
        poses = CameraPoses.from_reconstruction(main)
        if len(poses) >= 1:
            written["plot"] = plot_top_view(
                folder / "cameras.png", poses.centres,
                title=f"model {min(reconstructions)}: {len(poses)} cameras, top view",
            )
    logger.info("report written to %s", written["json"])
    return written
