"""The global mapper end to end: a COLMAP database in, pycolmap reconstructions out (seed Table 1).

Stages, each logged as "stage ... done in N s":

1. ``view_graph``: verified pairs with relative poses and inlier points (:mod:`.database`).
2. ``rotations``: robust rotation averaging, the iterative EVM of section 4.1.
3. ``lines``: one signed line per rotation-inlier edge by S-REAPER (4.4); degenerate edges
   (little parallax, no clear epipolar plane) are dropped.
4. ``rigidity``: the largest maximal parallel rigid component of the line graph (section 2.1,
   Theorem 2.1) gives the main model; the rest of the graph, with that component's cameras
   removed, gives further models, largest first, as COLMAP's mappers return several.
5. ``locations``: the SDR (2.6) per model (or the LS baseline (2.2)); its solution is defined up
   to scale and sign, the sign fixed by the lines' cheirality-oriented directions. A model with
   more cameras than ``distributed.max_patch_size`` is located by the distributed SDR (seed
   section 3, Table 1 step 9'): overlapping rigid patches solved in parallel, then stitched;
   cameras outside every usable patch leave the model.
6. ``triangulation`` and ``bundle_adjustment``: poses cam_from_world = [R | -R c] go into a
   ``pycolmap.Reconstruction`` built from the database; pycolmap's triangulator makes tracks
   from the database's inlier matches of the rotation-inlier pairs; rounds of robust bundle
   adjustment, filtering of high-error observations and retriangulation follow; the model is
   normalised.

The input database is never written: everything reads private copies.
"""

from __future__ import annotations

import dataclasses
import logging
import sqlite3
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import pycolmap
from tqdm import tqdm

from ..colmap.database import copy_database, read_view_graph
from ..colmap.output import write_models
from ..core.graph import connected_components
from ..core.status import Status
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from ..locations import LocationResult, estimate_locations
from ..locations.distributed import DistributedResult, estimate_locations_distributed
from ..motion.lines import estimate_lines
from ..motion.rigidity import maximal_rigid_components
from ..motion.rotations import RotationStop, estimate_rotations
from .options import MapperOptions

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelReport:
    """What the mapper did for one output model (one rigid component)."""

    index: int  # key of the model in MapperResult.reconstructions
    num_cameras_rigid: int  # cameras of the rigid component given to the SDR
    num_reg_images: int  # images registered in the final model
    num_points3D: int
    num_observations: int
    mean_reprojection_error_px: float
    location_method: str  # "sdr", "ls" or "sdr-distributed"
    # Status name of the location solver (of the whole distributed SDR when distributed).
    location_status: str
    # (lambda_1 - lambda_2) / lambda_1 of T*: 1 means a tight relaxation (distributed: the
    # smallest over the patch SDRs).
    spectral_gap: float
    # Whether the low-rank SDR's optimality certificate held (distributed: for every patch).
    certified: bool | None
    num_lines: int  # pairwise lines inside the component
    # Patches of the distributed SDR (section 3); 0 when one SDR located the whole model.
    num_patches: int = 0


@dataclass(frozen=True)
class MapperReport:
    """Counts per stage, diagnostics and timings of one mapper run (JSON-ready via to_dict)."""

    num_images: int  # images in the database
    num_verified_pairs: int  # view-graph edges read
    num_images_with_pairs: int
    num_rotation_nodes: int  # cameras kept by rotation averaging
    num_rotation_edges: int  # edges kept by rotation averaging
    rotation_outlier_edges: int  # edges removed as rotation outliers
    rotation_status: str  # Status name of the largest part's rotation averaging
    rotation_stop_reason: str  # why its outlier loop stopped (RotationStop name)
    num_lines: int  # lines estimated (on the rotation-inlier edges)
    num_degenerate_lines: int
    rigid_component_sizes: list[int]  # all maximal parallel rigid components, largest first
    num_models: int
    num_reg_images: int  # registered images over all models
    spectral_gap: float  # of the main model's SDR (NaN without a model)
    certified: bool | None  # of the main model's SDR
    mean_reprojection_error_px: float  # of the main model
    models: list[ModelReport]
    timings_s: dict[str, float]  # seconds per stage, and "total"
    left_out_images: list[dict[str, str]]  # {"image_name", "reason"} of images in no model

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (json.dump-able)."""
        return dataclasses.asdict(self)


@dataclass
class MapperResult:
    """The models, the report and the raw SDR camera centres."""

    reconstructions: dict[int, pycolmap.Reconstruction]  # model index -> reconstruction
    report: MapperReport
    # Image name -> camera centre from the location stage before bundle adjustment (its own
    # scale and frame per model, sign fixed by cheirality).
    sdr_locations: dict[str, np.ndarray]


@contextmanager
def _stage(name: str, timings: dict[str, float]) -> Iterator[None]:
    start = time.perf_counter()
    yield
    seconds = time.perf_counter() - start
    timings[name] = timings.get(name, 0.0) + seconds
    logger.info("stage %s ... done in %.2f s", name, seconds)


def _progress(iterable, **kwargs):
    """A tqdm bar when INFO logging is on and stderr is a terminal (tqdm's disable=None)."""
    return tqdm(iterable, disable=None if logger.isEnabledFor(logging.INFO) else True, **kwargs)


def _induced(edges: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Boolean mask of the edges with both ends in ``nodes``."""
    return np.isin(edges[:, 0], nodes) & np.isin(edges[:, 1], nodes)


def select_rigid_models(
    num_nodes: int, edges: np.ndarray, *, min_size: int, max_models: int
) -> tuple[list[np.ndarray], list[int]]:
    """Disjoint parallel rigid node sets to reconstruct, largest first.

    The largest maximal rigid component (section 2.1) is taken, its cameras are removed with
    their edges, and the rest is searched again: maximal components may share a node, and a
    camera belongs to one model only.

    Parameters
    ----------
    num_nodes : int
    edges : ndarray, shape (m, 2)
        The non-degenerate line edges.
    min_size : int
        Smallest component to keep.
    max_models : int

    Returns
    -------
    models : list of ndarray of int64
        Sorted node ids of each model.
    component_sizes : list of int
        Sizes of all maximal rigid components of the whole graph, largest first.
    """
    models: list[np.ndarray] = []
    component_sizes: list[int] = []
    remaining = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    while len(models) < max_models and remaining.shape[0]:
        components = maximal_rigid_components(num_nodes, remaining)
        if not models:
            component_sizes = [int(c.size) for c in components]
        if not components or components[0].size < min_size:
            break
        models.append(components[0])
        touches = np.isin(remaining[:, 0], components[0]) | np.isin(remaining[:, 1], components[0])
        remaining = remaining[~touches]
    return models, component_sizes


def locate_model(
    edges: np.ndarray, directions: np.ndarray, num_nodes: int, options: MapperOptions
) -> LocationResult | DistributedResult:
    """Camera locations of one rigid model: one SDR (2.6), or the distributed SDR of section 3
    (Table 1 step 9') when the model has more than ``options.distributed.max_patch_size``
    cameras and the method is the SDR (the LS baseline (2.2) is never split).

    Parameters
    ----------
    edges : ndarray, shape (m, 2)
        The model's lines, nodes numbered 0 .. num_nodes - 1.
    directions : ndarray, shape (m, 3)
    num_nodes : int
    options : MapperOptions

    Returns
    -------
    LocationResult or DistributedResult
        ``locations`` (num_nodes, 3), up to scale and sign; NaN rows for the cameras a
        distributed run left outside every usable patch.
    """
    if options.locations.method == "sdr" and num_nodes > options.distributed.max_patch_size:
        logger.info(
            "locations: %d cameras > max_patch_size %d, distributed SDR", num_nodes,
            options.distributed.max_patch_size,
        )
        distributed = dataclasses.replace(options.distributed, local=options.locations)
        return estimate_locations_distributed(edges, directions, num_nodes, distributed)
    return estimate_locations(edges, directions, num_nodes, options.locations)


def orient_by_lines(locations: np.ndarray, edges: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Fix the global sign the SDR leaves free: most lines should point along t_i - t_j.

    The directions come from the lines stage, signed by cheirality along c_i - c_j; the
    location solvers read only the projectors d d^T (2.6), so their solution's sign is
    arbitrary. Returns ``locations`` or ``-locations``.
    """
    baselines = locations[edges[:, 0]] - locations[edges[:, 1]]
    votes = np.sign(np.einsum("ij,ij->i", baselines, directions))
    return locations if votes.sum() >= 0 else -locations


@dataclass(frozen=True)
class _Rotations:
    """Rotation averaging over every large enough connected part of the view graph."""

    rotations: np.ndarray  # (n, 3, 3) cam_from_world, one gauge per part; NaN where dropped
    kept_nodes: np.ndarray  # (k,) int64 nodes with a rotation
    inlier_edges: np.ndarray  # (m_kept,) int64 rows of ViewGraph.edges kept
    in_large_part: np.ndarray  # (n,) bool, node in a part of at least min_num_images images
    num_outlier_edges: int  # edges of those parts removed as rotation outliers
    status: Status  # of the largest part
    stop_reason: RotationStop  # of the largest part


def _rotations_per_component(view_graph: ViewGraph, options: MapperOptions) -> _Rotations:
    """The iterative EVM (section 4.1) on each connected part with enough images.

    The EVM needs a connected graph; parts the view graph falls into are separate models
    (each with its own gauge), as COLMAP's mappers return them.
    """
    n = view_graph.num_nodes
    edges = view_graph.edges
    _, labels = connected_components(n, edges)
    sizes = np.bincount(labels, minlength=labels.max() + 1 if n else 0)
    rotations = np.full((n, 3, 3), np.nan)
    kept, inliers, statuses = [], [], []
    in_large = np.zeros(n, dtype=bool)
    num_outliers = 0
    for label in np.argsort(-sizes, kind="stable"):
        if sizes[label] < options.min_num_images:
            break
        in_large[labels == label] = True
        rows = np.flatnonzero(labels[edges[:, 0]] == label)
        result = estimate_rotations(
            n, edges[rows], view_graph.relative_rotations[rows], options.rotations
        )
        rotations[result.kept_nodes] = result.rotations[result.kept_nodes]
        kept.append(result.kept_nodes)
        inliers.append(rows[result.inlier_edges])
        statuses.append(result)
        num_outliers += rows.size - result.inlier_edges.size
    if not statuses:
        raise ReconstructionError(
            f"the largest connected part of the view graph has {sizes.max()} images but "
            f"{options.min_num_images} are needed; match more image pairs"
        )
    return _Rotations(
        rotations=rotations,
        kept_nodes=np.sort(np.concatenate(kept)),
        inlier_edges=np.sort(np.concatenate(inliers)),
        in_large_part=in_large,
        num_outlier_edges=num_outliers,
        status=statuses[0].status,
        stop_reason=statuses[0].stop_reason,
    )


def _left_out_reasons(
    view_graph: ViewGraph,
    rotation: _Rotations,
    line_edges: np.ndarray,
    models: list[np.ndarray],
    min_num_images: int,
) -> dict[int, str]:
    """Why each node outside every model was left out, by the first stage that dropped it."""
    n = view_graph.num_nodes
    has_pair = np.zeros(n, dtype=bool)
    has_pair[view_graph.edges.ravel()] = True
    kept = np.zeros(n, dtype=bool)
    kept[rotation.kept_nodes] = True
    with_line = np.zeros(n, dtype=bool)
    with_line[line_edges.ravel()] = True
    in_model = np.zeros(n, dtype=bool)
    for nodes in models:
        in_model[nodes] = True
    reasons = {}
    for node in np.flatnonzero(~in_model):
        if not has_pair[node]:
            reasons[node] = "no verified image pair with enough inlier matches"
        elif not rotation.in_large_part[node]:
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


def _restrict_pairs(database_path: Path, keep_image_pairs: np.ndarray) -> None:
    """Delete every two-view geometry but ``keep_image_pairs`` (COLMAP image id pairs).

    Works on the private copy only: pycolmap builds its correspondence graph, hence the tracks,
    from the ``two_view_geometries`` table, and the rotation-outlier pairs must not feed it.
    """
    pair_ids = [
        (int(pycolmap.image_pair_to_pair_id(int(a), int(b))),) for a, b in keep_image_pairs
    ]
    with sqlite3.connect(database_path) as connection:
        connection.execute("CREATE TEMP TABLE keep (pair_id INTEGER PRIMARY KEY)")
        connection.executemany("INSERT OR IGNORE INTO keep VALUES (?)", pair_ids)
        connection.execute(
            "DELETE FROM two_view_geometries WHERE pair_id NOT IN (SELECT pair_id FROM keep)"
        )
    connection.close()


def _bundle_adjustment_options(options: MapperOptions) -> pycolmap.BundleAdjustmentOptions:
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
    ba.ceres.solver_options.num_threads = options.num_threads
    return ba


def _mapper_options(options: MapperOptions) -> pycolmap.IncrementalMapperOptions:
    mapper_options = pycolmap.IncrementalMapperOptions()
    mapper_options.filter_max_reproj_error = options.filter_max_reproj_error_px
    mapper_options.filter_min_tri_angle = options.filter_min_tri_angle_deg
    mapper_options.num_threads = options.num_threads
    return mapper_options


def _posed_reconstruction(
    cache: pycolmap.DatabaseCache, view_graph: ViewGraph, nodes: np.ndarray,
    rotations: np.ndarray, centres: np.ndarray,
) -> pycolmap.Reconstruction:
    """All of the database's rigs, cameras, frames and images, the model's frames posed and
    registered with cam_from_world = [R | -R c]."""
    reconstruction = pycolmap.Reconstruction()
    reconstruction.load(cache)
    frame_ids = set()
    for node, centre in zip(nodes, centres):
        rotation = rotations[node]
        image = reconstruction.image(int(view_graph.image_ids[node]))
        if image.frame_id in frame_ids:
            # A rig frame is posed by its first image; the rig calibration places the others.
            continue
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        reconstruction.frame(image.frame_id).set_cam_from_world(image.camera_id, cam_from_world)
        frame_ids.add(image.frame_id)
    for frame_id in sorted(frame_ids):
        reconstruction.register_frame(frame_id)
    return reconstruction


def _triangulate_and_refine(
    cache: pycolmap.DatabaseCache,
    reconstruction: pycolmap.Reconstruction,
    options: MapperOptions,
    timings: dict[str, float],
) -> None:
    """Tracks, triangulation and rounds of robust bundle adjustment, in place."""
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(reconstruction)
    mapper_options = _mapper_options(options)
    ba_options = _bundle_adjustment_options(options)
    triangulator = options.triangulator_options()
    # The SDR poses are not yet refined: accept rays a few degrees off for the first tracks.
    loose = max(options.initial_max_angle_error_deg, triangulator.create_max_angle_error)
    first = options.triangulator_options(
        create_max_angle_error=loose, continue_max_angle_error=loose
    )
    with _stage("triangulation", timings):
        for image_id in _progress(sorted(reconstruction.reg_image_ids()), desc="triangulate"):
            mapper.triangulate_image(first, image_id)
        mapper.complete_and_merge_tracks(first)
        logger.info("triangulation: %d points, %d observations", reconstruction.num_points3D(),
                    reconstruction.compute_num_observations())
    with _stage("bundle_adjustment", timings):
        for round_index in _progress(range(options.ba_refinements), desc="bundle adjustment"):
            before = reconstruction.compute_num_observations()
            if not mapper.adjust_global_bundle(mapper_options, ba_options):
                logger.warning("bundle adjustment round %d did not converge", round_index + 1)
            reconstruction.normalize()
            changed = mapper.complete_and_merge_tracks(triangulator)
            changed += mapper.retriangulate(triangulator)
            changed += mapper.filter_points(mapper_options)
            logger.info(
                "bundle adjustment round %d: %d points, %d observations (%d changed), "
                "mean error %.3f px", round_index + 1, reconstruction.num_points3D(),
                reconstruction.compute_num_observations(), changed,
                reconstruction.compute_mean_reprojection_error(),
            )
            if before and changed / before < options.ba_max_refinement_change:
                break
        else:
            if options.ba_refinements:
                # The last round's filtering and new tracks moved the minimum: polish, so that
                # the reported errors are of a bundle-adjusted model.
                mapper.adjust_global_bundle(mapper_options, ba_options)
                mapper.filter_points(mapper_options)
        mapper.filter_frames(mapper_options)
        reconstruction.normalize()
    mapper.end_reconstruction(False)


def _model_report(
    index: int, reconstruction: pycolmap.Reconstruction, nodes: np.ndarray,
    result: LocationResult | DistributedResult, line_edges: np.ndarray,
) -> ModelReport:
    if isinstance(result, DistributedResult):
        gaps = [r.spectral_gap for r in result.patch_results]
        certificates = result.certified
        method, gap, num_patches = "sdr-distributed", min(gaps, default=np.nan), len(gaps)
        certified = None if None in certificates else all(certificates)
    else:
        method, gap, num_patches = result.method, result.spectral_gap, 0
        certified = result.certified
    return ModelReport(
        index=index,
        num_cameras_rigid=int(nodes.size),
        num_reg_images=int(reconstruction.num_reg_images()),
        num_points3D=int(reconstruction.num_points3D()),
        num_observations=int(reconstruction.compute_num_observations()),
        mean_reprojection_error_px=float(reconstruction.compute_mean_reprojection_error()),
        location_method=method,
        location_status=result.status.name,
        spectral_gap=float(gap),
        certified=certified,
        num_lines=int(_induced(line_edges, nodes).sum()),
        num_patches=num_patches,
    )


def _build_models(
    database_path: Path,
    image_path: Path,
    view_graph: ViewGraph,
    rotations: np.ndarray,
    inlier_pairs: np.ndarray,
    models: list[np.ndarray],
    centres_of: list[np.ndarray],
    options: MapperOptions,
    timings: dict[str, float],
) -> list[tuple[pycolmap.Reconstruction, int]]:
    """Posed, triangulated and bundle-adjusted reconstructions of the models, with the index
    of the model each came from; models left with fewer than min_num_images registered images
    are dropped."""
    built = []
    with tempfile.TemporaryDirectory(prefix="colmap_sdr_mapper_") as folder:
        copy = copy_database(database_path, Path(folder))
        _restrict_pairs(copy, inlier_pairs)
        with _stage("database_cache", timings), pycolmap.Database.open(copy) as database:
            cache_options = pycolmap.DatabaseCacheOptions()
            cache_options.ignore_watermarks = True
            cache_options.image_names = {
                view_graph.image_names[k] for nodes in models for k in nodes
            }
            cache = pycolmap.DatabaseCache.create(database, cache_options)
        for k, (nodes, centres) in enumerate(zip(models, centres_of)):
            reconstruction = _posed_reconstruction(cache, view_graph, nodes, rotations, centres)
            _triangulate_and_refine(cache, reconstruction, options, timings)
            # Drop the database's unregistered frames and images, and unused cameras.
            reconstruction.tear_down()
            if reconstruction.num_reg_images() < options.min_num_images:
                logger.warning(
                    "a %d-camera model kept only %d images after bundle adjustment; dropped",
                    nodes.size, reconstruction.num_reg_images(),
                )
                continue
            if options.extract_colors and _has_image_files(reconstruction, image_path):
                with _stage("colors", timings):
                    reconstruction.extract_colors_for_all_images(str(image_path))
            built.append((reconstruction, k))
    return built


def _has_image_files(reconstruction: pycolmap.Reconstruction, image_path: Path) -> bool:
    """Whether the image folder holds the model's images (pycolmap warns once per missing one)."""
    return any((image_path / image.name).is_file() for image in reconstruction.images.values())


def _check_inputs(database_path: str | Path, image_path: str | Path) -> tuple[Path, Path]:
    database_path, image_path = Path(database_path), Path(image_path)
    if not database_path.is_file():
        raise FileNotFoundError(f"no COLMAP database at {database_path}")
    if not image_path.is_dir():
        raise FileNotFoundError(f"image folder {image_path} does not exist")
    return database_path, image_path


def run_mapper(
    database_path: str | Path, image_path: str | Path, options: MapperOptions | None = None
) -> MapperResult:
    """Run the whole mapper on a COLMAP database without writing anything.

    Parameters
    ----------
    database_path : str or Path
        A COLMAP database with features and verified matches (never modified).
    image_path : str or Path
        The image folder, read only for point colours.
    options : MapperOptions, optional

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
    start = time.perf_counter()
    timings: dict[str, float] = {}
    with _stage("view_graph", timings):
        view_graph = read_view_graph(database_path, options.view_graph)
    n = view_graph.num_nodes
    num_with_pairs = int(np.unique(view_graph.edges).size)
    if num_with_pairs < options.min_num_images:
        raise ReconstructionError(
            f"only {num_with_pairs} of {n} images have verified pairs but "
            f"{options.min_num_images} are needed; check the matcher settings"
        )

    with _stage("rotations", timings):
        rotation = _rotations_per_component(view_graph, options)

    with _stage("lines", timings):
        lines = estimate_lines(
            view_graph, rotation.rotations, options.lines, edge_indices=rotation.inlier_edges
        )
    good = ~lines.degenerate
    line_edges, directions = lines.edges[good], lines.directions[good]

    with _stage("rigidity", timings):
        models, component_sizes = select_rigid_models(
            n, line_edges, min_size=options.min_num_images, max_models=options.max_num_models
        )
    if not models:
        largest = component_sizes[0] if component_sizes else 0
        raise ReconstructionError(
            f"the largest parallel rigid component of the view graph has {largest} cameras but "
            f"{options.min_num_images} are needed; match more image pairs (e.g. exhaustive "
            "matching) or relax the line degeneracy thresholds"
        )

    location_results: list[LocationResult | DistributedResult] = []
    centres_of: list[np.ndarray] = []
    sdr_locations: dict[str, np.ndarray] = {}
    outside_patches: dict[int, str] = {}
    with _stage("locations", timings):
        for k, nodes in enumerate(models):
            inside = _induced(line_edges, nodes)
            local = np.searchsorted(nodes, line_edges[inside])
            result = locate_model(local, directions[inside], nodes.size, options)
            if result.status is not Status.SOLVED:
                logger.warning("locations of a %d-camera model: %s", nodes.size, result.status.name)
            # A distributed run leaves NaN rows for cameras outside every usable patch; the
            # sign vote and the model use the located cameras only.
            located = ~np.isnan(result.locations).any(axis=1)
            voting = located[local].all(axis=1)
            centres = orient_by_lines(result.locations, local[voting], directions[inside][voting])
            for node in nodes[~located]:
                outside_patches[int(node)] = (
                    "outside every usable patch of the distributed SDR (seed section 3)"
                )
            models[k], centres = nodes[located], centres[located]
            location_results.append(result)
            centres_of.append(centres)
            for node, centre in zip(models[k], centres):
                sdr_locations[view_graph.image_names[node]] = centre.copy()
    # A model the distributed SDR shrank below min_num_images is not built.
    usable = [k for k, nodes in enumerate(models) if nodes.size >= options.min_num_images]
    for nodes in (models[k] for k in set(range(len(models))) - set(usable)):
        for node in nodes:
            outside_patches[int(node)] = (
                f"its model kept fewer than {options.min_num_images} cameras in the "
                "distributed SDR's patches"
            )
    models = [models[k] for k in usable]
    location_results = [location_results[k] for k in usable]
    centres_of = [centres_of[k] for k in usable]

    inlier_pairs = view_graph.image_ids[view_graph.edges[rotation.inlier_edges]]
    built = _build_models(
        database_path, image_path, view_graph, rotation.rotations, inlier_pairs, models,
        centres_of, options, timings,
    )
    if not built:
        raise ReconstructionError(
            f"bundle adjustment left no model with {options.min_num_images} registered images; "
            "check the matches (too few well-triangulated points)"
        )
    reconstructions = {index: reconstruction for index, (reconstruction, _) in enumerate(built)}
    model_reports = [
        _model_report(index, reconstruction, models[k], location_results[k], line_edges)
        for index, (reconstruction, k) in enumerate(built)
    ]
    registered = {image_id for r in reconstructions.values() for image_id in r.reg_image_ids()}
    dropped_after_ba = {
        int(node): "deregistered after bundle adjustment: too few well-triangulated points"
        for nodes in models for node in nodes if int(view_graph.image_ids[node]) not in registered
    }

    reasons = _left_out_reasons(view_graph, rotation, line_edges, models, options.min_num_images)
    reasons.update(outside_patches)
    reasons.update(dropped_after_ba)
    left_out = [
        {"image_name": view_graph.image_names[k], "reason": reasons[k]} for k in sorted(reasons)
    ]
    for entry in left_out:
        logger.info("left out %s: %s", entry["image_name"], entry["reason"])
    timings["total"] = time.perf_counter() - start
    main = model_reports[0]
    report = MapperReport(
        num_images=n,
        num_verified_pairs=view_graph.num_edges,
        num_images_with_pairs=num_with_pairs,
        num_rotation_nodes=int(rotation.kept_nodes.size),
        num_rotation_edges=int(rotation.inlier_edges.size),
        rotation_outlier_edges=rotation.num_outlier_edges,
        rotation_status=rotation.status.name,
        rotation_stop_reason=rotation.stop_reason.name,
        num_lines=int(lines.edges.shape[0]),
        num_degenerate_lines=int(lines.degenerate.sum()),
        rigid_component_sizes=component_sizes,
        num_models=len(reconstructions),
        num_reg_images=sum(m.num_reg_images for m in model_reports),
        spectral_gap=main.spectral_gap,
        certified=main.certified,
        mean_reprojection_error_px=main.mean_reprojection_error_px,
        models=model_reports,
        timings_s=timings,
        left_out_images=left_out,
    )
    logger.info(
        "mapper: %d model(s), %d of %d images registered ... done in %.2f s",
        report.num_models, report.num_reg_images, n, timings["total"],
    )
    return MapperResult(reconstructions=reconstructions, report=report, sdr_locations=sdr_locations)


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
