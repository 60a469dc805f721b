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
6. :func:`refinement_stage` -> :class:`RefinementStage`: triangulation, rounds of robust
   bundle adjustment and resection by pycolmap (:mod:`.refinement_stage`), in a child process started
   before stage 1 so that Ctrl-C stops it at once and its start-up overlaps stages 1 to 5.

The input database is never written: everything reads private copies.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..colmap import refinement_job
from ..colmap.calibration import FocalCalibration, calibrated_database
from ..colmap.child import Child, started_child
from ..colmap.database import check_database, read_view_graph
from ..colmap.output import active_log_base, check_models_folder, write_models
from ..colmap.pose_priors import no_priors, read_position_priors
from ..colmap.refinement_job import RefinedModel
from ..core.options import check_bool, check_path, coerce_options
from ..core.timing import StageTimer
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from ..locations.distributed.executors import check_executor
from .mapper_report import mapper_report
from .options import MapperOptions
from .prior_stage import prior_stage
from .refinement_stage import refinement_stage
from .rig_stages import (
    rig_location_stage,
    rig_prior_stage,
    rig_rigidity_stage,
    rig_rotation_stage,
    uses_rigs,
)
from .results import (
    LineStage,
    LocatedModel,
    LocationStage,
    MapperReport,
    MapperResult,
    ModelReport,
    RefinementStage,
    RigidityStage,
    RotationStage,
)
from .stages import (
    line_stage,
    locate_model,
    locate_rigid_model,
    location_stage,
    rigidity_stage,
    rotation_stage,
    select_rigid_models,
)

if TYPE_CHECKING:
    import pycolmap

__all__ = [
    "LineStage", "LocatedModel", "LocationStage", "MapperReport", "MapperResult", "ModelReport",
    "RefinedModel", "RefinementStage", "RigidityStage", "RotationStage", "global_mapping",
    "line_stage", "locate_model", "locate_rigid_model", "location_stage", "refinement_stage",
    "rigidity_stage", "rotation_stage", "run_checked_mapper", "run_mapper", "select_rigid_models",
    "view_graph_stage",
]

logger = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------
# 1. view graph


def view_graph_stage(database_path: Path, options: MapperOptions, *,
                     check: bool = True) -> ViewGraph:
    """The database's verified view graph (``check``: the database checked first, as
    :func:`read_view_graph` does); raises when too few images have a pair."""
    view_graph = read_view_graph(database_path, options.view_graph, check=check)
    num_with_pairs = int(np.unique(view_graph.edges).size)
    if num_with_pairs < options.min_num_images:
        copies = int(np.count_nonzero(view_graph.duplicate_of >= 0))
        raise ReconstructionError(
            f"only {num_with_pairs} of {view_graph.num_nodes} images have verified pairs but "
            f"{options.min_num_images} are needed"
            + (f" ({copies} left out as copies of another image)" if copies else "")
            + "; check the matcher settings"
        )
    return view_graph


# ------------------------------------------------------------------------------------------
# the whole mapper


def _check_inputs(database_path: str | Path, image_path: str | Path,
                  options: MapperOptions) -> tuple[Path, Path]:
    """The database (:func:`check_database`, its records included) and the image folder, as
    paths; raises before any work."""
    check_path(database_path, "database_path")
    check_path(image_path, "image_path")
    database_path, image_path = Path(database_path), Path(image_path)
    check_database(database_path, min_num_images=options.min_num_images)
    if not image_path.is_dir():
        raise FileNotFoundError(f"image folder {image_path} does not exist")
    return database_path, image_path


def run_mapper(
    database_path: str | Path,
    image_path: str | Path,
    options: MapperOptions | Mapping[str, Any] | None = None,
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
    options : MapperOptions or dict, optional
        A dict holds MapperOptions fields (nested tables as dicts); an unknown key or a bad
        value raises before any work.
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
    TypeError
        A path that is no path, or options of another class.
    ValueError
        Not a COLMAP database pycolmap reads, a record it cannot use, fewer images than
        ``min_num_images``, or a bad option.
    ReconstructionError
        No verified pair, too few images with pairs, or no rigid component of
        ``min_num_images`` cameras.
    """
    options = coerce_options(options, MapperOptions)
    # A client that is none, or a cluster the run cannot use (no address, no dask, no
    # scheduler answering there), is refused before any work, even though only models above
    # max_patch_size would use it.
    check_executor(options.distributed, client)
    database_path, image_path = _check_inputs(database_path, image_path, options)
    return run_checked_mapper(database_path, image_path, options, client=client)


def run_checked_mapper(database_path: Path, image_path: Path, options: MapperOptions, *,
                       client: Any | None = None) -> MapperResult:
    """:func:`run_mapper` on arguments its caller has checked as it does (``reconstruct`` and
    ``map_database`` check more, before they write anything)."""
    # One child process calibrates and refines; started first, its start-up overlaps the
    # database checks and the numerical stages.
    with started_child(active_log_base(), preload=(refinement_job.__name__,)) as refiner:
        # Cameras without a focal prior are calibrated on a private copy, which the whole run
        # reads.
        with calibrated_database(database_path, enabled=options.calibrate_unknown_focal,
                                 random_seed=options.random_seed, child=refiner) as calibration:
            return _run_stages(calibration, image_path, options, client, refiner)


def _run_stages(calibration: FocalCalibration, image_path: Path, options: MapperOptions,
                client: Any | None, refiner: Child) -> MapperResult:
    database_path = calibration.database_path
    start = time.perf_counter() - calibration.seconds
    stage = StageTimer()
    if calibration.seconds:
        stage.seconds["focal_calibration"] = calibration.seconds
    with stage("view_graph"):
        # run_mapper and map_database checked the user's database before any work; this is
        # it, or its calibrated private copy.
        view_graph = view_graph_stage(database_path, options, check=False)
        # Read first: a bad prior is refused before the numerical stages run.
        priors = (read_position_priors(database_path) if options.priors.use_priors
                  else no_priors())
    rigs = uses_rigs(view_graph, options)
    with stage("rotations"):
        rotations = (rig_rotation_stage if rigs else rotation_stage)(view_graph, options)
    with stage("lines"):
        lines = line_stage(view_graph, rotations, options)
    with stage("rigidity"):
        rigidity = (rig_rigidity_stage(lines, view_graph, rotations, options) if rigs else
                    rigidity_stage(lines, view_graph.num_nodes, options,
                                   pairs=view_graph.edges[rotations.inlier_edges]))
    with stage("locations"):
        locations = (rig_location_stage(view_graph, lines, rigidity, rotations, options,
                                        client=client) if rigs else
                     location_stage(view_graph, lines, rigidity, options, client=client))
    if priors.num_priors:
        with stage("priors"):
            locations = prior_stage(locations, lines, view_graph, priors, options)
            if rigs:
                locations = rig_prior_stage(locations, lines, rotations, options)
    refined = refinement_stage(database_path, image_path, view_graph, rotations, locations,
                               options, timer=stage, child=refiner)
    report = mapper_report(
        view_graph, rotations, lines, rigidity, locations, refined, options.min_num_images,
        timings_s={**stage.seconds, "total": time.perf_counter() - start},
        focal_calibration=calibration.to_dict(), priors=priors,
        refine_sensor_from_rig=options.refinement.ba_refine_sensor_from_rig,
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
    options: MapperOptions | Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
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
    options : MapperOptions or dict, optional
        A dict holds MapperOptions fields (nested tables as dicts), as for
        :func:`~colmap_sdr.pipeline.reconstruct.map_database`.
    overwrite : bool
        Replace the COLMAP models ``output_path`` holds already (``pycolmap.global_mapping``
        writes over them; here a model is never replaced unless asked).

    Returns
    -------
    dict of int to pycolmap.Reconstruction
        Models largest first, as ``pycolmap.global_mapping`` returns them.

    Raises
    ------
    FileNotFoundError, TypeError, ValueError, ReconstructionError
        As :func:`run_mapper`; ``output_path`` is checked first, before any work: a file or a
        dangling link, or a folder holding a COLMAP model without ``overwrite``, is refused.
    """
    check_path(output_path, "output_path")
    check_bool({"overwrite": overwrite}, "overwrite")
    check_models_folder(output_path, overwrite=overwrite)
    result = run_mapper(database_path, image_path, options)
    write_models(result.reconstructions, output_path)
    return result.reconstructions
