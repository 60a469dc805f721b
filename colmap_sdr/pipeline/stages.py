"""The mapper's numerical stages (seed Table 1, rotations to locations) on typed results.

Each stage takes the view graph and the results before it and returns its own small frozen
dataclass, so each can be run and tested alone on arrays; none touches pycolmap.
:func:`colmap_sdr.pipeline.mapper.run_mapper` calls them in order.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np

from ..core.graph import connected_components, induced_edge_mask
from ..core.status import Status
from ..core.view_graph import ViewGraph
from ..errors import ReconstructionError
from ..locations import LocationResult, estimate_locations
from ..locations.distributed import DistributedResult, estimate_locations_distributed
from ..locations.line_fit import line_alignment, line_residuals_deg, orient_by_lines
from ..locations.softness import firm_nodes
from ..motion.lines import estimate_lines
from ..motion.lines.triangles import triangle_residuals_deg
from ..motion.rigidity import maximal_rigid_components
from ..motion.rotations import estimate_rotations
from .conditioning import conditioned
from .options import MapperOptions
from .results import LineStage, LocatedModel, LocationStage, RigidityStage, RotationStage

logger = logging.getLogger(__name__)

OUTSIDE_PATCHES = "outside every usable patch of the distributed SDR (seed section 3)"
LOOSE = ("its centre is only loosely fixed by the lines (a nearly collinear chain or a branch "
         "attached through one): left to resection")


# ------------------------------------------------------------------------------------------
# rotations (section 4.1)


def rotation_stage(view_graph: ViewGraph, options: MapperOptions) -> RotationStage:
    """Robust rotations (section 4.1, then IRLS) on each connected part with enough images:
    :func:`graph_rotation_stage` of the view graph's edges."""
    return graph_rotation_stage(view_graph.num_nodes, view_graph.edges,
                                view_graph.relative_rotations, options)


def graph_rotation_stage(n: int, edges: np.ndarray, relative_rotations: np.ndarray,
                         options: MapperOptions) -> RotationStage:
    """Robust rotations (section 4.1, then IRLS) on each connected part of the graph of ``n``
    nodes and ``edges`` (m, 2) with their ``relative_rotations`` that has enough nodes.

    :func:`estimate_rotations` with ``options.rotations``: by default the iterative EVM with
    the "robust" outlier rule (which keeps each part connected) and the Geman-McClure IRLS
    refinement; ``inlier_edges`` are the edges whose final residual is within the robust
    threshold, which the lines stage reads. The EVM needs a connected graph; parts the view
    graph falls into are separate models (each with its own gauge), as COLMAP's mappers
    return them.
    """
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
            n, edges[rows], relative_rotations[rows], options.rotations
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


def rigidity_stage(lines: LineStage, num_nodes: int, options: MapperOptions, *,
                   pairs: np.ndarray | None = None) -> RigidityStage:
    """The models of :func:`select_rigid_models`; raises when none has min_num_images cameras.

    With ``pairs`` (the rotation-inlier node pairs, which make the tracks), a connected part
    of them whose largest rigid component holds fewer than ``options.min_rigid_share`` of its
    cameras becomes one model instead, to be located from the points alone: the lines of a
    sparse capture (templeSparseRing's 27 pairs) split it into rigid pieces of a few cameras,
    which separate models and resection cannot join, where the tracks tie them all.
    """
    models, sizes = select_rigid_models(
        num_nodes, lines.edges, min_size=options.min_num_images, max_models=options.max_num_models
    )
    if not models:
        largest = sizes[0] if sizes else 0
        if lines.num_lines and lines.num_degenerate == lines.num_lines:
            raise ReconstructionError(
                f"none of the {lines.num_lines} verified pairs has a baseline (each a pure "
                "rotation, or too little parallax for a line): the images were taken from one "
                "place (a panorama, or copies of one picture), which gives no 3D model"
            )
        raise ReconstructionError(
            f"the largest parallel rigid component of the view graph has {largest} cameras but "
            f"{options.min_num_images} are needed; match more image pairs (e.g. exhaustive "
            "matching) or relax the line degeneracy thresholds"
        )
    reasons = [""] * len(models)
    if pairs is not None and options.location_fallback == "points" and pairs.size:
        nodes = np.unique(pairs)
        _, labels = connected_components(num_nodes, pairs)
        part_labels, part_sizes = np.unique(labels[nodes], return_counts=True)
        part = np.flatnonzero(labels == part_labels[np.argmax(part_sizes)])
        part = np.intersect1d(part, nodes)
        if models[0].size < options.min_rigid_share * part.size:
            logger.warning(
                "the lines split a %d-camera part of the view graph into rigid components of "
                "at most %d cameras; its centres are solved from the points alone",
                part.size, models[0].size)
            rest = [m for m in models if not np.isin(m, part).any()]
            models = [part, *rest]
            reasons = [f"the lines split its cameras into rigid components of at most "
                       f"{sizes[0]}"] + [""] * len(rest)
    return RigidityStage(models=tuple(models), component_sizes=tuple(sizes),
                         unlocated_by_lines=tuple(reasons))


# ------------------------------------------------------------------------------------------
# locations (section 2, and section 3 for large models)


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


def induced_lines(lines: LineStage, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The lines between the sorted ``nodes``: edges renumbered 0 .. len(nodes) - 1, and their
    directions."""
    inside = induced_edge_mask(lines.edges, nodes)
    return np.searchsorted(nodes, lines.edges[inside]), lines.directions[inside]


def sdr_skip_reason(local: np.ndarray, directions: np.ndarray, num_nodes: int,
                    options: MapperOptions) -> str:
    """Why a model's lines will not be its centres, read before any solve ("" if the SDR
    should run; with ``location_fallback`` "points" the centres then come from the points):
    nearly parallel lines (forward motion, the spacing along them free: on kitti/clip_1 the
    SDR ran minutes to its iteration limit), or lines whose triangles leave their planes by
    more than ``line_triangle_p90_max_deg`` at the 90th percentile (noisy lines:
    :func:`~colmap_sdr.motion.lines.triangles.triangle_residuals_deg`)."""
    if options.location_fallback != "points":
        return ""
    alignment = line_alignment(directions)
    if alignment >= options.parallel_lines_min:
        return (f"its lines are nearly parallel ({alignment:.4f} of their scatter on one "
                "axis)")
    if options.locations.method != "sdr":
        return ""
    residuals = triangle_residuals_deg(num_nodes, local, directions,
                                       random_seed=max(options.random_seed, 0))
    if residuals.size and np.percentile(residuals, 90) > options.line_triangle_p90_max_deg:
        return (f"its lines are noisy (a tenth of their triangles more than "
                f"{np.percentile(residuals, 90):.2f} deg off coplanar)")
    return ""


def _start_without_sdr(local: np.ndarray, directions: np.ndarray, num_nodes: int,
                       options: MapperOptions) -> LocationResult:
    """The LS centres (2.2), kept for a positioning that fails; zeros (method "none") when
    the lines do not connect the model."""
    try:
        return estimate_locations(local, directions, num_nodes,
                                  dataclasses.replace(options.locations, method="ls"))
    except ValueError:
        return LocationResult(
            locations=np.zeros((num_nodes, 3)), status=Status.SOLVED, method="none",
            solver="none", iterations=0, seconds=0.0, objective=float("nan"),
            eigenvalues=np.zeros(0), spectral_gap=float("nan"))


def locate_rigid_model(
    nodes: np.ndarray, lines: LineStage, options: MapperOptions, *, client: Any | None = None,
    unlocated_by_lines: str = "",
) -> list[LocatedModel]:
    """The centres of the rigid model ``nodes`` from its lines, the sign fixed by them: one
    located model, or one per component of a distributed run's patch graph that stayed
    disconnected (each in its own frame; the first lists the cameras left unlocated, and the
    ``loose`` ones :func:`firm_cameras` took out before the solve).

    When the lines will not be the centres (``unlocated_by_lines``, or
    :func:`sdr_skip_reason`), no SDR is solved: one model with an LS start, ``sdr_skipped``
    saying why, whose centres the refinement solves from the points."""
    local, directions = induced_lines(lines, nodes)
    alignment = line_alignment(directions)
    skipped = unlocated_by_lines or sdr_skip_reason(local, directions, nodes.size, options)
    if skipped:
        logger.warning("a %d-camera model: %s; no SDR, its centres are solved from the points",
                       nodes.size, skipped)
        result = _start_without_sdr(local, directions, nodes.size, options)
        centres = orient_by_lines(result.locations, local, directions)
        return [LocatedModel(nodes=nodes, centres=centres, unlocated=nodes[:0], result=result,
                             line_alignment=alignment, sdr_skipped=skipped)]
    loose = nodes[:0]
    if options.locations.method == "sdr":
        firm = firm_cameras(local, directions, nodes.size, options)
        if not firm.all():
            loose, nodes = nodes[~firm], nodes[firm]
            local, directions = induced_lines(lines, nodes)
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
    """:func:`~colmap_sdr.locations.softness.firm_nodes` with the mapper's
    ``loose_camera_ratio_max``, ``loose_cameras_max_fraction`` and ``min_num_images``."""
    return firm_nodes(edges, directions, num_nodes, ratio_max=options.loose_camera_ratio_max,
                      max_fraction=options.loose_cameras_max_fraction,
                      min_size=options.min_num_images)


def location_stage(
    view_graph: ViewGraph, lines: LineStage, rigidity: RigidityStage, options: MapperOptions,
    *, client: Any | None = None,
) -> LocationStage:
    """Every rigid model located and conditioned (:func:`.conditioning.conditioned`: whether the
    refinement solves its centres again from the points); a model the distributed SDR shrank
    below min_num_images is left out with its cameras."""
    located = [
        model for index, nodes in enumerate(rigidity.models)
        for model in locate_rigid_model(nodes, lines, options, client=client,
                                        unlocated_by_lines=rigidity.why_not_by_lines(index))
    ]
    located = [conditioned(model, options) for model in located]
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
