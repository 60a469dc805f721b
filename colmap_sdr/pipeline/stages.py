"""The mapper's numerical stages (seed Table 1, rotations to locations) on typed results.

Each stage takes the view graph and the results before it and returns its own small frozen
dataclass, so each can be run and tested alone on arrays; none touches pycolmap.
:func:`colmap_sdr.pipeline.mapper.run_mapper` calls them in order.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.graph import connected_components, induced_edge_mask
from ..core.status import Status
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from ..locations import LocationResult, estimate_locations
from ..locations.distributed import DistributedResult, estimate_locations_distributed
from ..locations.softness import line_softness
from ..motion.lines import estimate_lines
from ..motion.rigidity import maximal_rigid_components
from ..motion.rotations import RotationStop, estimate_rotations
from .options import MapperOptions

if TYPE_CHECKING:
    from .priors import ModelPriors

logger = logging.getLogger(__name__)

OUTSIDE_PATCHES = "outside every usable patch of the distributed SDR (seed section 3)"
LOOSE = ("its centre is only loosely fixed by the lines (a nearly collinear chain or a branch "
         "attached through one): left to resection")


# ------------------------------------------------------------------------------------------
# rotations (section 4.1)


@dataclass(frozen=True)
class RotationStage:
    """Rotation averaging over every large enough connected part of the view graph."""

    rotations: np.ndarray  # (n, 3, 3) cam_from_world, one gauge per part; NaN where dropped
    kept_nodes: np.ndarray  # (k,) int64 nodes with a rotation
    inlier_edges: np.ndarray  # (m_kept,) int64 rows of ViewGraph.edges kept
    in_large_part: np.ndarray  # (n,) bool, node in a part of at least min_num_images images
    num_outlier_edges: int  # edges of those parts removed as rotation outliers
    status: Status  # of the largest part (its EVM passes and refinement)
    stop_reason: RotationStop  # of the largest part's EVM passes


def rotation_stage(view_graph: ViewGraph, options: MapperOptions) -> RotationStage:
    """Robust rotations (section 4.1 and issue 12) on each connected part with enough images.

    :func:`estimate_rotations` with ``options.rotations``: by default the iterative EVM with
    the ROBUST outlier rule (which keeps each part connected) and the Geman-McClure IRLS
    refinement; ``inlier_edges`` are the edges whose final residual is within the robust
    threshold, which the lines stage reads. The EVM needs a connected graph; parts the view
    graph falls into are separate models (each with its own gauge), as COLMAP's mappers
    return them.
    """
    n = view_graph.num_nodes
    edges = view_graph.edges
    _, labels = connected_components(n, edges)
    sizes = np.bincount(labels, minlength=labels.max() + 1 if n else 0)
    rotations = np.full((n, 3, 3), np.nan)
    kept, inliers, results = [], [], []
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
        results.append(result)
        num_outliers += rows.size - result.inlier_edges.size
    if not results:
        raise ReconstructionError(
            f"the largest connected part of the view graph has {sizes.max()} images but "
            f"{options.min_num_images} are needed; match more image pairs"
        )
    return RotationStage(
        rotations=rotations,
        kept_nodes=np.sort(np.concatenate(kept)),
        inlier_edges=np.sort(np.concatenate(inliers)),
        in_large_part=in_large,
        num_outlier_edges=num_outliers,
        status=results[0].status,
        stop_reason=results[0].stop_reason,
    )


# ------------------------------------------------------------------------------------------
# lines (section 4.2)


@dataclass(frozen=True)
class LineStage:
    """The non-degenerate pairwise lines, which the rigidity and location stages use."""

    edges: np.ndarray  # (m, 2) int64 node pairs of the non-degenerate lines
    directions: np.ndarray  # (m, 3) unit vectors along c_i - c_j (cheirality-signed)
    num_lines: int  # lines estimated, on the rotation-inlier edges
    num_degenerate: int  # of those, dropped as degenerate


def line_stage(
    view_graph: ViewGraph, rotations: RotationStage, options: MapperOptions
) -> LineStage:
    """S-REAPER lines (4.4) of the rotation-inlier edges, the degenerate ones dropped."""
    lines = estimate_lines(
        view_graph, rotations.rotations, options.lines, edge_indices=rotations.inlier_edges
    )
    good = ~lines.degenerate
    return LineStage(
        edges=lines.edges[good],
        directions=lines.directions[good],
        num_lines=int(lines.edges.shape[0]),
        num_degenerate=int(lines.degenerate.sum()),
    )


# ------------------------------------------------------------------------------------------
# parallel rigidity (section 2.1)


@dataclass(frozen=True)
class RigidityStage:
    """The disjoint parallel rigid node sets to reconstruct, largest first."""

    models: tuple[np.ndarray, ...]  # sorted node ids of each model
    component_sizes: tuple[int, ...]  # all maximal rigid components of the line graph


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


def rigidity_stage(lines: LineStage, num_nodes: int, options: MapperOptions) -> RigidityStage:
    """The models of :func:`select_rigid_models`; raises when none has min_num_images cameras."""
    models, sizes = select_rigid_models(
        num_nodes, lines.edges, min_size=options.min_num_images, max_models=options.max_num_models
    )
    if not models:
        largest = sizes[0] if sizes else 0
        raise ReconstructionError(
            f"the largest parallel rigid component of the view graph has {largest} cameras but "
            f"{options.min_num_images} are needed; match more image pairs (e.g. exhaustive "
            "matching) or relax the line degeneracy thresholds"
        )
    return RigidityStage(models=tuple(models), component_sizes=tuple(sizes))


# ------------------------------------------------------------------------------------------
# locations (section 2, and section 3 for large models)


@dataclass(frozen=True)
class LocatedModel:
    """One rigid model's camera centres from the location stage."""

    nodes: np.ndarray  # (k,) sorted node ids located
    centres: np.ndarray  # (k, 3) their centres, sign fixed by the lines
    unlocated: np.ndarray  # node ids a distributed run left outside every usable patch
    result: LocationResult | DistributedResult
    # Share of the lines' scatter sum d d^T along its main axis: 1 when every line is parallel
    # (forward motion), about 1/2 or less for cameras around an object.
    line_alignment: float = float("nan")
    # Node ids of the rigid model left out before the solve as loosely fixed by the lines
    # (:func:`firm_cameras`), for resection.
    loose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    # 90th percentile of the angles (degrees) between the model's lines and its centres'
    # baselines (:func:`line_residuals_deg`): how well the located centres fit the lines.
    line_residual_p90_deg: float = float("nan")
    # The rotation from the rotations' frame to the centres' (identity, or the priors' frame
    # when position priors made the centres metric: :mod:`.priors`), and those priors.
    frame_rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    priors: ModelPriors | None = None


@dataclass(frozen=True)
class LocationStage:
    """The located models to refine, the raw centres, and the cameras the stage left out."""

    models: tuple[LocatedModel, ...]  # those with at least min_num_images located cameras
    sdr_locations: dict[str, np.ndarray]  # image name -> centre, of every located camera
    left_out: dict[int, str]  # node -> reason


def locate_model(
    edges: np.ndarray, directions: np.ndarray, num_nodes: int, options: MapperOptions,
    *, client: Any | None = None,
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
    client : dask.distributed.Client, optional
        Passed on to :func:`estimate_locations_distributed` for its patch SDRs.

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
        return estimate_locations_distributed(
            edges, directions, num_nodes, distributed, client=client
        )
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


def line_residuals_deg(centres: np.ndarray, edges: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Angle (degrees, 0 to 180) between each line ``directions[k]`` and the baseline
    ``centres[i] - centres[j]`` of its edge ``(i, j)``; NaN for coincident centres."""
    baselines = centres[edges[:, 0]] - centres[edges[:, 1]]
    # atan2 of the cross and dot products: accurate near 0, unlike the arccos of the cosine.
    sine = np.linalg.norm(np.cross(baselines, directions), axis=1)
    cosine = np.einsum("ij,ij->i", baselines, directions)
    angles = np.degrees(np.arctan2(sine, cosine))
    angles[np.linalg.norm(baselines, axis=1) == 0] = np.nan
    return angles


def induced_lines(lines: LineStage, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lines between the sorted ``nodes``: edges renumbered 0 .. len(nodes) - 1, and their
    directions."""
    inside = induced_edge_mask(lines.edges, nodes)
    return np.searchsorted(nodes, lines.edges[inside]), lines.directions[inside]


def locate_rigid_model(
    nodes: np.ndarray, lines: LineStage, options: MapperOptions, *, client: Any | None = None
) -> list[LocatedModel]:
    """The centres of the rigid model ``nodes`` from its lines, the sign fixed by them: one
    located model, or one per component of a distributed run's patch graph that stayed
    disconnected (each in its own frame; the first lists the cameras left unlocated, and the
    ``loose`` ones :func:`firm_cameras` took out before the solve)."""
    local, directions = induced_lines(lines, nodes)
    alignment = line_alignment(directions)
    forward = alignment >= options.parallel_lines_min and options.location_fallback == "points"
    loose = nodes[:0]
    if not forward and options.locations.method == "sdr":
        firm = firm_cameras(local, directions, nodes.size, options)
        if not firm.all():
            loose, nodes = nodes[~firm], nodes[firm]
            local, directions = induced_lines(lines, nodes)
    if forward:
        # Directions along one axis leave the spacing along it free: the SDR cannot recover
        # it (measured on kitti/clip_1: minutes to its iteration limit, uncertified) and the
        # centres are solved again from the points anyway; LS gives the start in milliseconds.
        logger.warning("a %d-camera model: its lines are nearly parallel (%.4f of their scatter "
                       "on one axis); LS start, centres from the points", nodes.size, alignment)
        options = dataclasses.replace(
            options, locations=dataclasses.replace(options.locations, method="ls"))
    result = locate_model(local, directions, nodes.size, options, client=client)
    if result.status is not Status.SOLVED:
        logger.warning("locations of a %d-camera model: %s", nodes.size, result.status.name)
    # A distributed run leaves NaN rows for cameras outside every usable patch; the sign vote
    # and the model use the located cameras only.
    located = ~np.isnan(result.locations).any(axis=1)
    components = (result.components if isinstance(result, DistributedResult) and result.components
                  else (np.flatnonzero(located),))
    models = []
    for k, members in enumerate(components):
        inside = np.zeros(nodes.size, dtype=bool)
        inside[members] = True
        voting = inside[local].all(axis=1)
        # Each component has a sign of its own.
        centres = orient_by_lines(result.locations, local[voting], directions[voting])
        residuals = line_residuals_deg(centres, local[voting], directions[voting])
        residuals = residuals[np.isfinite(residuals)]
        models.append(LocatedModel(
            nodes=nodes[inside], centres=centres[inside],
            unlocated=nodes[~located] if k == 0 else nodes[:0], result=result,
            line_alignment=alignment, loose=loose if k == 0 else nodes[:0],
            line_residual_p90_deg=float(np.percentile(residuals, 90)) if residuals.size
            else float("nan"),
        ))
    return models


def firm_cameras(edges: np.ndarray, directions: np.ndarray, num_nodes: int,
                 options: MapperOptions) -> np.ndarray:
    """The cameras of a rigid model that its lines fix firmly, as a mask: all of them, or the
    largest parallel rigid component left after removing those whose
    :func:`~colmap_sdr.locations.softness.line_softness` exceeds ``loose_camera_ratio_max``
    times the median (resection registers them from the points after bundle adjustment).

    Nothing is removed when the rule is off (0), when more than ``loose_cameras_max_fraction``
    of the cameras are loose (the whole model is soft, as on a straight road: the centres are
    solved again from the points instead), or when the rigid rest has fewer than
    ``min_num_images`` cameras.
    """
    firm = np.ones(num_nodes, dtype=bool)
    if options.loose_camera_ratio_max <= 0 or num_nodes < 2 * options.min_num_images:
        return firm
    softness = line_softness(edges, directions, num_nodes)
    loose = softness > options.loose_camera_ratio_max * np.median(softness)
    if not loose.any():
        return firm
    if loose.mean() > options.loose_cameras_max_fraction:
        logger.info("a %d-camera model: %d cameras loosely fixed by the lines, more than %.0f %%; "
                    "all kept", num_nodes, loose.sum(), 100 * options.loose_cameras_max_fraction)
        return firm
    rest = edges[~loose[edges].any(axis=1)]
    components = maximal_rigid_components(num_nodes, rest)
    if not components or components[0].size < options.min_num_images:
        return firm
    firm[:] = False
    firm[components[0]] = True
    logger.info("a %d-camera model: %d cameras loosely fixed by the lines (above %gx the median "
                "softness), %d more outside the rigid rest; left to resection", num_nodes,
                loose.sum(), options.loose_camera_ratio_max, num_nodes - firm.sum() - loose.sum())
    return firm


def line_alignment(directions: np.ndarray) -> float:
    """Largest eigenvalue of sum d d^T over its trace, for unit directions (m, 3); NaN for none."""
    if directions.shape[0] == 0:
        return float("nan")
    scatter = np.linalg.eigvalsh(directions.T @ directions)
    return float(scatter[-1] / scatter.sum())


def location_stage(
    view_graph: ViewGraph, lines: LineStage, rigidity: RigidityStage, options: MapperOptions,
    *, client: Any | None = None,
) -> LocationStage:
    """Every rigid model located; a model the distributed SDR shrank below min_num_images is
    left out with its cameras."""
    located = [
        model for nodes in rigidity.models
        for model in locate_rigid_model(nodes, lines, options, client=client)
    ]
    # Largest first, as the rigid models: a component a distributed run split off may be
    # smaller than the next model, and refinement merges smaller models into larger ones.
    located.sort(key=lambda model: -model.nodes.size)
    too_few = (
        f"its model kept fewer than {options.min_num_images} cameras in the distributed SDR's "
        "patches"
    )
    left_out: dict[int, str] = {}
    for model in located:
        left_out.update(dict.fromkeys(model.unlocated.tolist(), OUTSIDE_PATCHES))
        left_out.update(dict.fromkeys(model.loose.tolist(), LOOSE))
        if model.nodes.size < options.min_num_images:
            left_out.update(dict.fromkeys(model.nodes.tolist(), too_few))
    return LocationStage(
        models=tuple(m for m in located if m.nodes.size >= options.min_num_images),
        sdr_locations={
            view_graph.image_names[node]: centre.copy()
            for model in located for node, centre in zip(model.nodes, model.centres)
        },
        left_out=left_out,
    )
