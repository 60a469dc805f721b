"""The mapper's numerical stages for multi-camera rigs: frames as the unknowns.

A database whose frames hold several images (stereo pairs, camera rings; COLMAP's ``rigs`` and
``frames`` tables, :class:`~colmap_sdr.core.rigs.RigLayout`) is mapped frame by frame:

- rotations (:func:`rig_rotation_stage`): averaged over the frame graph, each pair between
  two frames read as a frame-to-frame rotation through the known sensor rotations
  (:mod:`colmap_sdr.motion.rig_rotations`); a pair within a frame is no edge. Sensor
  rotations the database leaves unknown are estimated first from an averaging of the images.
- lines: per image pair as without rigs (the images' rotations are the frames' composed with
  the sensors').
- parallel rigidity (:func:`rig_rigidity_stage`): of the frame graph of the lines; a model is
  every image of its frames.
- locations (:func:`rig_location_stage`): the frames' centres by the relaxation with the
  sensors' known offsets (:mod:`colmap_sdr.locations.rig_frames`), metric; where the offsets
  do not fix the scale (co-located sensors) or some sensor pose is unknown, the images are
  located one by one as without rigs, and the unknown sensor centres are then read from them
  (not metric: bundle adjustment refines the estimated calibration).
- position priors (:func:`rig_prior_stage`): after the prior stage solved a model's centres
  with its priors image by image (its frame rotation and outlier test), its frames are solved
  with the lines, the offsets and the kept priors together, each prior on its image's frame.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..core.rigs import RigCalibration, RigLayout
from ..core.status import Status
from ..core.view_graph import ViewGraph
from ..locations import LocationResult
from ..locations.line_fit import line_alignment
from ..locations.rig_frames import FramePriors, locate_frames
from ..locations.with_priors import PositionPriors, prior_weights
from ..motion.rig_rotations import (
    READING_AGREEMENT_DEG,
    estimate_sensor_rotations,
    frame_edges,
    image_rotations,
    pair_errors_deg,
)
from .conditioning import conditioned
from .options import MapperOptions
from .results import LineStage, LocatedModel, LocationStage, RigidityStage, RotationStage
from .stages import (
    graph_rotation_stage,
    induced_lines,
    location_stage,
    rigidity_stage,
    rotation_stage,
    sdr_skip_reason,
    select_rigid_models,
)

logger = logging.getLogger(__name__)


def uses_rigs(view_graph: ViewGraph, options: MapperOptions) -> bool:
    """Whether the mapper solves this view graph frame by frame."""
    return options.rigs.use_rigs and view_graph.rig.has_rigs


def rig_rotation_stage(view_graph: ViewGraph, options: MapperOptions) -> RotationStage:
    """Robust rotations of the frames (module docstring), as the images' rotations.

    An image pair between two frames is a rotation inlier when their frame edge is an inlier
    of the averaging and the pair's reading of it is one the robust mean kept (within
    READING_AGREEMENT_DEG; a frame pair of one image pair: that pair, as without rigs); a
    pair within a frame, when it agrees with the calibration within
    ``rotations.max_consistency_error_deg``."""
    layout = view_graph.rig
    if not layout.known.all():
        single = rotation_stage(view_graph, options)
        layout = dataclasses.replace(
            layout, sensor_rotations=estimate_sensor_rotations(layout, single.rotations))
        logger.info("rigs: %d sensor rotation(s) the database leaves unknown estimated from "
                    "the images", np.unique(layout.sensor_ids[~layout.known]).size)
    frames = frame_edges(layout, view_graph.edges, view_graph.relative_rotations,
                         view_graph.num_inliers)
    stage = graph_rotation_stage(layout.num_frames, frames.edges, frames.relative_rotations,
                                 options)
    rotations = image_rotations(layout, stage.rotations)
    frame_inlier = np.zeros(frames.edges.shape[0], dtype=bool)
    frame_inlier[stage.inlier_edges] = True
    within = frames.edge_of < 0
    errors = pair_errors_deg(layout, rotations, view_graph.edges, view_graph.relative_rotations)
    inlier = np.flatnonzero(np.where(
        within, errors <= options.rotations.max_consistency_error_deg,
        frame_inlier[np.maximum(frames.edge_of, 0)]
        & (frames.reading_errors_deg <= READING_AGREEMENT_DEG)))
    kept = np.flatnonzero(np.isin(layout.frames, stage.kept_nodes)
                          & (view_graph.duplicate_of < 0))
    rotations[np.setdiff1d(np.arange(view_graph.num_nodes), kept)] = np.nan
    logger.info("rigs: rotations of %d frames (%d frame pairs from %d image pairs), %d of "
                "%d image pairs inliers", stage.kept_nodes.size, frames.edges.shape[0],
                view_graph.num_edges, inlier.size, view_graph.num_edges)
    return RotationStage(
        rotations=rotations, kept_nodes=kept, inlier_edges=inlier,
        in_large_part=stage.in_large_part[layout.frames],
        num_outlier_edges=view_graph.num_edges - inlier.size, status=stage.status,
        stop_reason=stage.stop_reason, rig=layout)


def _frame_pairs(layout: RigLayout, pairs: np.ndarray) -> np.ndarray:
    """The distinct frame pairs (f < g) of image ``pairs`` between different frames."""
    frames = np.sort(layout.frames[pairs.reshape(-1, 2)], axis=1)
    return np.unique(frames[frames[:, 0] != frames[:, 1]], axis=0).reshape(-1, 2)


def rig_rigidity_stage(lines: LineStage, view_graph: ViewGraph, rotations: RotationStage,
                       options: MapperOptions) -> RigidityStage:
    """:func:`~.stages.rigidity_stage` on the frame graph of the lines (component sizes in
    frames); each model is the images with a rotation of its frames."""
    layout = rotations.rig
    frame_lines = _frame_pairs(layout, lines.edges)
    frame_stage = rigidity_stage(
        LineStage(edges=frame_lines, directions=np.zeros((frame_lines.shape[0], 3)),
                  num_lines=lines.num_lines, num_degenerate=lines.num_degenerate),
        layout.num_frames, options,
        pairs=_frame_pairs(layout, view_graph.edges[rotations.inlier_edges]))
    has = np.zeros(view_graph.num_nodes, dtype=bool)
    has[rotations.kept_nodes] = True
    models = tuple(np.flatnonzero(np.isin(layout.frames, frames) & has)
                   for frames in frame_stage.models)
    return dataclasses.replace(frame_stage, models=models)


@dataclass(frozen=True)
class _FrameLines:
    """A model's lines as constraints on its frames' centres (locations/rig_frames.py)."""

    num_frames: int  # the model's frames, numbered 0 .. num_frames - 1
    frame_of: np.ndarray  # (k,) that number of each of the model's nodes
    offsets: np.ndarray  # (k, 3) each node's offset R_f^T o_s
    pairs: np.ndarray  # (m, 2) the frames of the lines between two frames
    directions: np.ndarray  # (m, 3)
    deltas: np.ndarray  # (m, 3) d_i - d_j
    alignment: float  # of all the model's lines (locations.line_fit.line_alignment)


def _frame_lines(nodes: np.ndarray, lines: LineStage, layout: RigLayout,
                 rotations: np.ndarray, turn: np.ndarray | None = None) -> _FrameLines:
    """The lines of the images ``nodes`` between their frames, with the nodes' offsets from
    ``rotations``; offsets and lines turned by ``turn`` (the priors' frame) when given."""
    local, directions = induced_lines(lines, nodes)
    frames, frame_of = np.unique(layout.frames[nodes], return_inverse=True)
    pairs = frame_of[local]
    between = pairs[:, 0] != pairs[:, 1]
    offsets = layout.offsets(rotations)[nodes]
    alignment = line_alignment(directions)
    if turn is not None:
        offsets, directions = offsets @ turn.T, directions @ turn.T
    deltas = offsets[local[:, 0]] - offsets[local[:, 1]]
    return _FrameLines(frames.size, frame_of, offsets, pairs[between], directions[between],
                       deltas[between], alignment)


def _frame_model(nodes: np.ndarray, lines: LineStage, layout: RigLayout,
                 rotations: np.ndarray, options: MapperOptions, *,
                 estimated: np.ndarray | None = None) -> LocatedModel | None:
    """The model of ``nodes`` with its frames' centres from the rig relaxation; None when the
    offsets leave them undetermined. Metric unless some sensor's pose was ``estimated`` (per
    node; then in the scale of the centres it was read from)."""
    framed = _frame_lines(nodes, lines, layout, rotations)
    solved = locate_frames(framed.num_frames, framed.pairs, framed.directions, framed.deltas,
                           options.rigs)
    if solved.status is Status.NUMERICAL_ERROR:
        return None
    located = np.all(np.isfinite(solved.centres[framed.frame_of]), axis=1)
    centres = solved.centres[framed.frame_of] + framed.offsets
    residuals = solved.residuals_deg[np.isfinite(solved.residuals_deg)]
    result = LocationResult(
        locations=centres, status=solved.status, method="rig", solver="rig_frames",
        iterations=solved.iterations, seconds=0.0, objective=float("nan"),
        eigenvalues=np.zeros(0), spectral_gap=float("nan"), message=solved.message)
    return LocatedModel(
        nodes=nodes[located], centres=centres[located], unlocated=nodes[~located],
        result=result, line_alignment=framed.alignment,
        line_residual_p90_deg=float(np.percentile(residuals, 90)) if residuals.size
        else float("nan"),
        rig_calibration=RigCalibration.of_layout(
            layout, nodes[located], metric=estimated is None,
            estimated=None if estimated is None else estimated[nodes[located]]))


def estimate_sensor_centres(layout: RigLayout, nodes: np.ndarray, rotations: np.ndarray,
                            centres: np.ndarray) -> RigLayout:
    """``layout`` with the unknown sensors' centres o_s read from the located ``nodes``
    (centres (k, 3)): per sensor, the median over its frames of R_f (c_i - c_f), c_f from the
    frame's nodes of known sensors (c_k - R_f^T o_k); in the located centres' scale."""
    estimated = layout.sensor_centres.copy()
    frames, frame_of = np.unique(layout.frames[nodes], return_inverse=True)
    known = layout.known[nodes]
    # Each frame's centre, from its nodes of known sensors (NaN for a frame without one).
    sums = np.zeros((frames.size, 3))
    np.add.at(sums, frame_of[known], (centres - layout.offsets(rotations)[nodes])[known])
    with np.errstate(invalid="ignore", divide="ignore"):
        frame_centres = sums / np.bincount(frame_of[known], minlength=frames.size)[:, None]
    readings = np.einsum("kab,kb->ka", layout.frame_rotations(rotations)[nodes],
                         centres - frame_centres[frame_of])
    for sensor in np.unique(layout.sensor_ids[nodes][~known]):
        mine = (layout.sensor_ids[nodes] == sensor) & ~known
        mine &= np.all(np.isfinite(readings), axis=1)
        if mine.any():
            estimated[layout.sensor_ids == sensor] = np.median(readings[mine], axis=0)
    return dataclasses.replace(layout, sensor_centres=estimated)


def calibration_patch(nodes: np.ndarray, lines: LineStage, layout: RigLayout,
                      max_images: int, min_size: int) -> np.ndarray:
    """Whole frames of the model ``nodes``, about ``max_images`` images, to read an unknown
    calibration from: grown breadth first over the frames' lines from the frame with the
    most, then the largest parallel rigid component of their images' lines."""
    local, _ = induced_lines(lines, nodes)
    frames = layout.frames[nodes]
    pairs = frames[local]
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    degree = np.bincount(pairs.ravel(), minlength=layout.num_frames)
    neighbours: dict[int, set[int]] = {}
    for f, g in pairs.tolist():
        neighbours.setdefault(f, set()).add(g)
        neighbours.setdefault(g, set()).add(f)
    sizes = np.bincount(frames, minlength=layout.num_frames)
    chosen, queue, count = set(), collections.deque([int(np.argmax(degree))]), 0
    while queue and count < max_images:
        frame = queue.popleft()
        if frame in chosen:
            continue
        chosen.add(frame)
        count += int(sizes[frame])
        queue.extend(sorted(neighbours.get(frame, set()) - chosen))
    patch = nodes[np.isin(frames, sorted(chosen))]
    inside, _ = induced_lines(lines, patch)
    components, _ = select_rigid_models(patch.size, inside, min_size=min_size, max_models=1)
    return patch[components[0]] if components else patch


def _calibration_patches(rigidity: RigidityStage, rest: list[int], lines: LineStage,
                         layout: RigLayout, options: MapperOptions
                         ) -> tuple[RigidityStage, dict[int, np.ndarray]]:
    """The models ``rest`` of ``rigidity`` for the images' location solve, each of unknown
    calibration and more than one SDR's images replaced by its :func:`calibration_patch`
    (its frames are then solved all together: no image of a frame is located apart from the
    others); and per node of those, the whole model it stands for."""
    whole: dict[int, np.ndarray] = {}
    patches = []
    for k in rest:
        nodes = patch = rigidity.models[k]
        if (not layout.known[nodes].all() and options.locations.method == "sdr"
                and nodes.size > options.distributed.max_patch_size
                and not rigidity.why_not_by_lines(k)):
            patch = calibration_patch(nodes, lines, layout, options.distributed.max_patch_size,
                                      options.min_num_images)
        whole.update(dict.fromkeys(patch.tolist(), nodes))
        patches.append(patch)
    return dataclasses.replace(
        rigidity, models=tuple(patches),
        unlocated_by_lines=tuple(rigidity.why_not_by_lines(k) for k in rest)), whole


def rig_location_stage(view_graph: ViewGraph, lines: LineStage, rigidity: RigidityStage,
                       rotations: RotationStage, options: MapperOptions, *,
                       client: Any | None = None) -> LocationStage:
    """Every rigid model of frames located (module docstring) and conditioned as without rigs
    (:func:`.conditioning.conditioned`): a model whose frame solve is doubtful has its centres
    solved again from the points, by pycolmap's rig-aware global positioning (the sensors'
    offsets held, so the model stays metric)."""
    layout = rotations.rig
    located: list[LocatedModel] = []
    rest: list[int] = []
    for index, nodes in enumerate(rigidity.models):
        model = None
        # The lines that would not give an SDR its centres (nearly parallel, noisy) do not
        # give the frames theirs either: those models' centres come from the points.
        if (layout.known[nodes].all() and not rigidity.why_not_by_lines(index)
                and not sdr_skip_reason(*induced_lines(lines, nodes), nodes.size, options)):
            model = _frame_model(nodes, lines, layout, rotations.rotations, options)
        if model is None:
            rest.append(index)
        else:
            located.append(conditioned(model, options))
    patched, whole = _calibration_patches(rigidity, rest, lines, layout, options)
    stage = location_stage(view_graph, lines, patched, options, client=client)
    for model in stage.models:
        # The images located one by one give the unknown sensors' centres; the frames are
        # then solved with them, so that the start is one rig (in the images' scale).
        estimated = estimate_sensor_centres(layout, model.nodes, rotations.rotations,
                                            model.centres)
        framed = None
        if not layout.known[model.nodes].all() and not model.sdr_skipped:
            nodes = next((whole[int(node)] for node in model.nodes if int(node) in whole),
                         model.nodes)
            framed = _frame_model(nodes, lines, estimated, rotations.rotations, options,
                                  estimated=~layout.known)
        if framed is not None:
            located.append(conditioned(framed, options))
            continue
        # Known offsets off the rig's origin keep the model metric in bundle adjustment,
        # whatever located its frames (the points, when the lines did not).
        metric = bool(layout.known[model.nodes].all()
                      and np.any(layout.sensor_centres[model.nodes] != 0))
        located.append(dataclasses.replace(model, rig_calibration=RigCalibration.of_layout(
            estimated, model.nodes, metric=metric, estimated=~layout.known[model.nodes])))
    located.sort(key=lambda model: -model.nodes.size)
    kept = [m for m in located if m.nodes.size >= options.min_num_images]
    placed = {int(node) for model in kept for node in model.nodes}
    left_out = {node: why for node, why in stage.left_out.items() if node not in placed}
    for model in located:
        left_out.update(dict.fromkeys(model.unlocated.tolist(),
                                      "its frame is outside the rig model's located frames"))
        if model.nodes.size < options.min_num_images:
            left_out.update(dict.fromkeys(model.nodes.tolist(), f"its rig model kept fewer "
                                          f"than {options.min_num_images} cameras"))
    return LocationStage(
        models=tuple(kept),
        sdr_locations={**stage.sdr_locations, **{
            view_graph.image_names[node]: centre.copy()
            for model in located if model.rig_calibration.metric
            for node, centre in zip(model.nodes, model.centres)}},
        left_out=left_out)


def _with_frame_priors(model: LocatedModel, lines: LineStage, layout: RigLayout,
                       rotations: np.ndarray, options: MapperOptions) -> LocatedModel:
    """``model`` (centres solved with its priors image by image, in the priors' frame) with
    its frames' centres solved again from the lines, the sensors' offsets and the kept priors
    together (:func:`locate_frames` with :class:`FramePriors`: a prior belongs to its image's
    frame); as it was when that solve fails."""
    record, nodes = model.priors, model.nodes
    # Offsets and lines turned into the priors' frame.
    framed = _frame_lines(nodes, lines, layout, rotations, turn=model.frame_rotation)
    kept = record.kept
    index = np.searchsorted(nodes, record.nodes[kept])
    weights = prior_weights(PositionPriors(index, record.positions_m[kept],
                                           record.covariances_m2[kept]), options.priors)
    start = np.zeros((framed.num_frames, 3))
    np.add.at(start, framed.frame_of, model.centres - framed.offsets)
    start /= np.bincount(framed.frame_of, minlength=framed.num_frames)[:, None]
    solved = locate_frames(
        framed.num_frames, framed.pairs, framed.directions, framed.deltas, options.rigs,
        start=start, priors=FramePriors(framed.frame_of[index],
                                        record.positions_m[kept] - framed.offsets[index],
                                        weights))
    if solved.status is Status.NUMERICAL_ERROR or np.isnan(solved.centres).any():
        return model
    centres = solved.centres[framed.frame_of] + framed.offsets
    residuals = np.linalg.norm(centres[np.searchsorted(nodes, record.nodes)]
                               - record.positions_m, axis=1)
    logger.info("rigs: %d frames solved with %d position prior(s), median residual %.3g m",
                framed.num_frames, int(kept.sum()), float(np.median(residuals[kept])))
    return dataclasses.replace(model, centres=centres,
                               priors=dataclasses.replace(record, residuals_m=residuals))


def rig_prior_stage(locations: LocationStage, lines: LineStage, rotations: RotationStage,
                    options: MapperOptions) -> LocationStage:
    """After :func:`~.prior_stage.prior_stage`: each rig model of known calibration whose
    priors were used has its frames solved with them (:func:`_with_frame_priors`)."""
    layout = rotations.rig
    models = tuple(
        _with_frame_priors(model, lines, layout, rotations.rotations, options)
        if (model.rig_calibration is not None and model.rig_calibration.metric
            and model.priors is not None and model.priors.used) else model
        for model in locations.models)
    return dataclasses.replace(locations, models=models)
