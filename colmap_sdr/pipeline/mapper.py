"""The global mapper end to end: a COLMAP database in, pycolmap reconstructions out (seed Table 1).

:func:`run_mapper` is a sequence of stage functions, each taking the results before it and
returning its own small frozen dataclass; each is logged as "stage ... done in N s". Stages 2
to 5 are numerical (:mod:`.stages`); 1 and 6 go through pycolmap (:mod:`colmap_sdr.colmap`).

1. :func:`view_graph_stage`: verified pairs with relative poses and inlier points
   (:mod:`colmap_sdr.colmap.database`).
2. :func:`rotation_stage` -> :class:`RotationStage`: robust rotation averaging, the iterative EVM
   of section 4.1, on each connected part of the view graph with enough images.
3. :func:`line_stage` -> :class:`LineStage`: one signed line per rotation-inlier edge by
   S-REAPER (4.4); degenerate edges (little parallax, no clear epipolar plane) are dropped.
4. :func:`rigidity_stage` -> :class:`RigidityStage`: the largest maximal parallel rigid
   component of the line graph (section 2.1, Theorem 2.1) gives the main model; the rest of the
   graph, with that component's cameras removed, gives further models, largest first, as
   COLMAP's mappers return several.
5. :func:`location_stage` -> :class:`LocationStage`: the SDR (2.6) per model (or the LS baseline
   (2.2)); its solution is defined up to scale and sign, the sign fixed by the lines'
   cheirality-oriented directions. A model with more cameras than
   ``distributed.max_patch_size`` is located by the distributed SDR (seed section 3, Table 1
   step 9'); cameras outside every usable patch leave the model.
6. :func:`refinement_stage` -> :class:`RefinementStage`: triangulation and rounds of robust
   bundle adjustment by pycolmap (:mod:`colmap_sdr.colmap.refine`).

The input database is never written: everything reads private copies.
"""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator

import numpy as np

from ..colmap.calibration import FocalCalibration, calibrated_database
from ..colmap.database import read_view_graph
from ..colmap.output import write_models
from ..colmap.refine import (
    Timer,
    extract_colors,
    load_database_cache,
    pose_graph,
    posed_reconstruction,
    triangulate_and_refine,
)
from ..core.graph import induced_edge_mask
from ..core.view_graph import ViewGraph
from ..locations.distributed.executors import check_executor
from ..errors import ReconstructionError
from .conditioning import Conditioning, assess_location
from .options import MapperOptions
from .report import MapperReport, ModelReport, mapper_report
from .stages import (
    LineStage,
    LocatedModel,
    LocationStage,
    RigidityStage,
    RotationStage,
    line_stage,
    locate_model,
    locate_rigid_model,
    location_stage,
    orient_by_lines,
    rigidity_stage,
    rotation_stage,
    select_rigid_models,
)

if TYPE_CHECKING:
    import pycolmap

__all__ = [
    "LineStage", "LocatedModel", "LocationStage", "MapperReport", "MapperResult", "ModelReport",
    "RefinedModel", "RefinementStage", "RigidityStage", "RotationStage", "global_mapping",
    "line_stage", "locate_model", "locate_rigid_model", "location_stage", "orient_by_lines",
    "refinement_stage", "rigidity_stage", "rotation_stage", "run_mapper", "select_rigid_models",
    "view_graph_stage",
]

logger = logging.getLogger(__name__)


@dataclass
class MapperResult:
    """The models, the report and the raw SDR camera centres."""

    reconstructions: dict[int, pycolmap.Reconstruction]  # model index -> reconstruction
    report: MapperReport
    # Image name -> camera centre from the location stage before bundle adjustment (its own
    # scale and frame per model, sign fixed by cheirality).
    sdr_locations: dict[str, np.ndarray]


class _StageTimer:
    """``with timer("name"):`` adds the block's seconds to ``timer.seconds["name"]`` and logs."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        seconds = time.perf_counter() - start
        self.seconds[name] = self.seconds.get(name, 0.0) + seconds
        logger.info("stage %s ... done in %.2f s", name, seconds)


# ------------------------------------------------------------------------------------------
# 1. view graph


def view_graph_stage(database_path: Path, options: MapperOptions) -> ViewGraph:
    """The database's verified view graph; raises when too few images have a pair."""
    view_graph = read_view_graph(database_path, options.view_graph)
    num_with_pairs = int(np.unique(view_graph.edges).size)
    if num_with_pairs < options.min_num_images:
        raise ReconstructionError(
            f"only {num_with_pairs} of {view_graph.num_nodes} images have verified pairs but "
            f"{options.min_num_images} are needed; check the matcher settings"
        )
    return view_graph


# ------------------------------------------------------------------------------------------
# 6. triangulation and bundle adjustment


@dataclass(frozen=True)
class RefinedModel:
    """One output model: the refined reconstruction and the located model it came from."""

    reconstruction: pycolmap.Reconstruction
    located: LocatedModel
    # Nodes posed by the location stage (the located ones a larger model had not registered),
    # and nodes registered by resection, both as the refined model holds them.
    located_nodes: np.ndarray
    resected_nodes: np.ndarray
    conditioning: Conditioning  # of the location result
    repositioned: bool = False  # centres solved again from the points (location_fallback)


@dataclass(frozen=True)
class RefinementStage:
    """The output models, largest first, and the cameras bundle adjustment deregistered."""

    models: tuple[RefinedModel, ...]
    left_out: dict[int, str]  # node -> reason, of located nodes no model holds
    registered: np.ndarray  # (k,) nodes registered in some model, sorted
    resection_tried: bool = False  # left-out images were offered to resection


def refinement_stage(
    database_path: Path,
    image_path: Path,
    view_graph: ViewGraph,
    rotations: RotationStage,
    locations: LocationStage,
    options: MapperOptions,
    *,
    timer: Timer | None = None,
) -> RefinementStage:
    """Posed, triangulated and bundle-adjusted reconstructions of the located models, largest
    first; a model left with fewer than min_num_images registered images is dropped.

    With ``options.register_left_out``, each model then registers by resection every image with
    verified pairs that no larger model holds: the images the global stages left out and those
    of smaller models. A smaller model keeps only its images no larger model registered, and
    is merged (dropped) when fewer than ``min_num_images`` remain.

    ``timer(name)``, a context manager factory, times "database_cache", "triangulation",
    "bundle_adjustment", "resection" and "colors".
    """
    timer = timer or _StageTimer()
    ids = view_graph.image_ids
    in_model = np.zeros(view_graph.num_nodes, dtype=bool)
    for model in locations.models:
        in_model[model.nodes] = True
    outside = ~in_model
    # Tracks come from the rotation-inlier pairs, plus every pair of an image outside the
    # located models: all such an image has, and what resection needs to see the points.
    touching = np.flatnonzero(outside[view_graph.edges].any(axis=1)) if options.register_left_out \
        else np.zeros(0, dtype=np.int64)
    pairs = np.union1d(rotations.inlier_edges, touching).astype(np.int64)
    has_pair = np.zeros(view_graph.num_nodes, dtype=bool)
    has_pair[view_graph.edges[pairs].ravel()] = True
    names = {view_graph.image_names[k] for k in np.flatnonzero(has_pair | in_model)}
    with timer("database_cache"):
        cache = load_database_cache(database_path, ids[view_graph.edges[pairs]], names)
    node_of = {int(image_id): k for k, image_id in enumerate(ids)}
    registered = np.zeros(view_graph.num_nodes, dtype=bool)  # in an earlier (larger) model
    merged: list[int] = []  # nodes of models merged into larger ones that those did not take
    refined = []
    for model in locations.models:
        keep = ~registered[model.nodes]
        nodes = model.nodes[keep]
        if nodes.size < options.min_num_images:
            logger.info("a %d-camera model joined the larger models by resection (%d of its "
                        "cameras left); merged", model.nodes.size, nodes.size)
            merged += nodes.tolist()
            continue
        reconstruction = posed_reconstruction(
            cache, ids[nodes], rotations.rotations[nodes], model.centres[keep],
        )
        conditioning = assess_location(model, options.collinear_ratio_max,
                                       options.parallel_lines_min)
        reposition = None
        if conditioning.ill_posed and options.location_fallback == "points":
            logger.warning("a %d-camera model: %s; its centres are solved again from the points",
                           nodes.size, "; ".join(conditioning.problems))
            inside = induced_edge_mask(view_graph.edges[rotations.inlier_edges], nodes)
            edges = rotations.inlier_edges[inside]
            reposition = pose_graph(ids[view_graph.edges[edges]],
                                    view_graph.relative_rotations[edges],
                                    view_graph.relative_translations[edges],
                                    view_graph.num_inliers[edges])
        candidates = ()
        if options.register_left_out:
            free = has_pair & ~registered
            free[nodes] = False
            candidates = ids[free]
        resected = triangulate_and_refine(
            cache, reconstruction, options, candidates=candidates, reposition=reposition,
            timer=timer)
        if reconstruction.num_reg_images() < options.min_num_images:
            logger.warning(
                "a %d-camera model kept only %d images after bundle adjustment; dropped",
                nodes.size, reconstruction.num_reg_images(),
            )
            continue
        if options.extract_colors:
            extract_colors(reconstruction, image_path, timer=timer)
        held = np.array(sorted(node_of[i] for i in reconstruction.reg_image_ids()), dtype=np.int64)
        registered[held] = True
        resected_nodes = np.array(sorted(node_of[i] for i in resected), dtype=np.int64)
        refined.append(RefinedModel(
            reconstruction=reconstruction, located=model,
            located_nodes=np.setdiff1d(np.intersect1d(held, nodes), resected_nodes),
            resected_nodes=resected_nodes, conditioning=conditioning,
            repositioned=reposition is not None,
        ))
    if not refined:
        raise ReconstructionError(
            f"bundle adjustment left no model with {options.min_num_images} registered images; "
            "check the matches (too few well-triangulated points)"
        )
    return RefinementStage(
        models=tuple(refined),
        left_out={
            **{int(node): "deregistered after bundle adjustment: too few well-triangulated points"
               for model in locations.models for node in model.nodes if not registered[node]},
            **{int(node): "its rigid model merged into a larger one by resection, which this "
                          "camera sees too few points of to join"
               for node in merged if not registered[node]},
        },
        registered=np.flatnonzero(registered),
        resection_tried=options.register_left_out,
    )


# ------------------------------------------------------------------------------------------
# the whole mapper


def _check_inputs(database_path: str | Path, image_path: str | Path) -> tuple[Path, Path]:
    database_path, image_path = Path(database_path), Path(image_path)
    if not database_path.is_file():
        raise FileNotFoundError(f"no COLMAP database at {database_path}")
    if not image_path.is_dir():
        raise FileNotFoundError(f"image folder {image_path} does not exist")
    return database_path, image_path


def run_mapper(
    database_path: str | Path,
    image_path: str | Path,
    options: MapperOptions | None = None,
    *,
    client: Any | None = None,
) -> MapperResult:
    """Run the whole mapper on a COLMAP database without writing anything.

    Parameters
    ----------
    database_path : str or Path
        A COLMAP database with features and verified matches (never modified).
    image_path : str or Path
        The image folder, read only for point colours.
    options : MapperOptions, optional
    client : dask.distributed.Client, optional
        Solves the patch SDRs of models that go to the distributed SDR (``executor="dask"``).

    Returns
    -------
    MapperResult
        ``reconstructions`` maps 0, 1, ... (largest first) to pycolmap reconstructions;
        ``report`` holds the per-stage counts, timings and left-out images.

    Raises
    ------
    FileNotFoundError
        The database or the image folder does not exist.
    ReconstructionError
        No verified pair, too few images, or no rigid component of ``min_num_images`` cameras.
    """
    options = options if options is not None else MapperOptions()
    database_path, image_path = _check_inputs(database_path, image_path)
    # A cluster the run cannot reach (no address, no dask) is refused before any work, even
    # though only models above max_patch_size would use it.
    check_executor(options.distributed, client if options.distributed.executor == "dask" else None)
    # Cameras without a focal prior are calibrated on a private copy, which the whole run reads.
    with calibrated_database(database_path, enabled=options.calibrate_unknown_focal,
                             random_seed=options.random_seed) as calibration:
        return _run_stages(calibration, image_path, options, client)


def _run_stages(calibration: FocalCalibration, image_path: Path, options: MapperOptions,
                client: Any | None) -> MapperResult:
    database_path = calibration.database_path
    start = time.perf_counter() - calibration.seconds
    stage = _StageTimer()
    if calibration.seconds:
        stage.seconds["focal_calibration"] = calibration.seconds
    with stage("view_graph"):
        view_graph = view_graph_stage(database_path, options)
    with stage("rotations"):
        rotations = rotation_stage(view_graph, options)
    with stage("lines"):
        lines = line_stage(view_graph, rotations, options)
    with stage("rigidity"):
        rigidity = rigidity_stage(lines, view_graph.num_nodes, options)
    with stage("locations"):
        locations = location_stage(view_graph, lines, rigidity, options, client=client)
    refined = refinement_stage(
        database_path, image_path, view_graph, rotations, locations, options, timer=stage
    )
    report = mapper_report(
        view_graph, rotations, lines, rigidity, locations, refined, options.min_num_images,
        timings_s={**stage.seconds, "total": time.perf_counter() - start},
        focal_calibration=calibration.to_dict(),
    )
    logger.info(
        "mapper: %d model(s), %d of %d images registered ... done in %.2f s",
        report.num_models, report.num_reg_images, view_graph.num_nodes, report.timings_s["total"],
    )
    return MapperResult(
        reconstructions={index: model.reconstruction for index, model in enumerate(refined.models)},
        report=report,
        sdr_locations=locations.sdr_locations,
    )


def global_mapping(
    database_path: str | Path,
    image_path: str | Path,
    output_path: str | Path,
    options: MapperOptions | None = None,
) -> dict[int, pycolmap.Reconstruction]:
    """The drop-in for ``pycolmap.global_mapping``: map a database and write every model.

    Parameters
    ----------
    database_path : str or Path
        A COLMAP database with features and verified matches; it is never modified.
    image_path : str or Path
        The image folder (for point colours).
    output_path : str or Path
        Model ``k`` is written to ``output_path/k/`` in COLMAP's binary format (created if
        missing).
    options : MapperOptions, optional

    Returns
    -------
    dict of int to pycolmap.Reconstruction
        Models largest first, as ``pycolmap.global_mapping`` returns them.

    Raises
    ------
    FileNotFoundError, ReconstructionError
        As :func:`run_mapper`.
    """
    result = run_mapper(database_path, image_path, options)
    write_models(result.reconstructions, output_path)
    return result.reconstructions
