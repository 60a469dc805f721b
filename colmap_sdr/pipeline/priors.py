"""Position priors in the mapper (issue 14): the database's priors on each located model's
cameras, its centres solved again with them in their metric frame
(:func:`colmap_sdr.locations.priors.locate_with_priors`), and what they did, for the report.

A model with three or more priors is made metric: the lines-only centres are aligned to the
priors (a robust similarity, :func:`colmap_sdr.colmap.priors.align_to_priors`), which gives the
rotation from the rotations' frame to the priors'; then the centres are solved from the lines
and the priors together, and the priors the solve finds far off are rejected. The refinement
then poses the cameras in the priors' frame (each rotation R_i becomes R_i R^T) and holds every
bundle adjustment to the kept priors. A model with fewer priors, or whose solve fails, keeps
its lines-only centres and is refined as without priors.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..colmap.priors import ImagePriors, align_to_priors
from ..core.status import Status
from ..core.view_graph import ViewGraph
from ..locations.priors import PositionPriors, PriorLocationOptions, locate_with_priors
from .stages import LineStage, LocatedModel, LocationStage, induced_lines

if TYPE_CHECKING:
    from .refinement import RefinedModel

logger = logging.getLogger(__name__)

# A model needs this many priors to be put in their frame: two fix the scale, a third the
# rotation about the line through them.
MIN_PRIORS_PER_MODEL = 3


@dataclass(frozen=True)
class ModelPriors:
    """The priors of one located model and what the location solve made of them."""

    nodes: np.ndarray  # (k,) view-graph nodes with a prior, sorted
    positions_m: np.ndarray  # (k, 3) in the priors' frame
    covariances_m2: np.ndarray  # (k, 3, 3), NaN where none
    rejected: np.ndarray  # (k,) bool: left out of the solve and of bundle adjustment
    residuals_m: np.ndarray  # (k,) distance from the solved centre, NaN where not solved
    status: Status | None = None  # of the location solve; None: too few priors to try
    message: str = ""

    @property
    def used(self) -> bool:
        """The model's centres were solved with the priors: they are metric, in their frame."""
        return self.status in (Status.SOLVED, Status.MAX_ITERATIONS)

    @property
    def kept(self) -> np.ndarray:
        return ~self.rejected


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
                priors: ImagePriors, options: PriorLocationOptions) -> LocationStage:
    """Every located model with its priors (:func:`locate_model_with_priors`); the stage as
    it was when the database has none or ``use_priors`` is off."""
    if not options.use_priors or not priors.num_priors:
        return locations
    rows = node_priors(view_graph, priors)
    models = tuple(locate_model_with_priors(model, lines, priors, rows, options)
                   for model in locations.models)
    return dataclasses.replace(locations, models=models)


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
