"""Distributed SDR for large view graphs: seed section 3 and Table 1, step 9'.

The parallel rigid graph is cut into overlapping rigid patches (section 3.1,
:mod:`.partition` and :mod:`.patches`), the SDR (2.6) is solved on every patch independently
(in a process pool or on a Dask cluster, :mod:`.executors`), a patch whose SDR did not end
SOLVED is cut at half its size and solved again as smaller patches (:mod:`.splitting`), the
patches' unknown negations
are fixed by each patch's own cheirality-signed lines, or by the seed's pairwise registrations
(3.2) and the eigenvector method over Z2 when the lines are not signed (:mod:`.signs`), and
the sign-corrected patches are stitched by the second-order cone program (3.3)
(:mod:`.stitching`). Proposition 3.1: on noiseless local coordinates and a connected
patch graph whose edges are the overlaps of at least two nodes, the stitched locations are
congruent to the truth.

This package takes numpy arrays only and never imports pycolmap.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ...core.options import coerce_options
from ...core.status import Status
from ...core.timing import StageTimer
from ..estimate import undetermined_reason
from ..problem import LocationProblem, LocationResult, location_arguments
from .executors import PatchSolver, check_executor, solve_patches
from .options import DistributedOptions
from .partition import partition_graph
from .patches import patch_graph, patch_graph_components, rigid_patch_components, rigid_patches
from .signs import (SIGNED_LINES_MIN_AGREEMENT, line_patch_signs, pairwise_patch_signs,
                    synchronize_signs)
from .splitting import split_unfinished
from .stitching import StitchResult, stitch_patches

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistributedResult:
    """Estimated locations of the distributed SDR and how they were obtained."""

    locations: np.ndarray  # (n, d), centred over the located nodes; NaN rows for ``dropped``
    dropped: np.ndarray  # node ids outside every usable patch (all of them when (3.3) failed)
    patches: list[np.ndarray]  # node ids of every patch that entered the stitching
    patch_signs: np.ndarray  # (P,) z^i, from the lines or the EVM (DistributedOptions.patch_signs)
    patch_scales: np.ndarray  # (P,) c^i of (3.3), signed: z^i c^i; NaN when (3.3) failed
    patch_results: list[LocationResult]  # the local SDR of every stitched patch
    # SOLVED: every patch and the stitching solved, every node located; MAX_ITERATIONS: every
    # node located, but some patch SDR stopped at its work limit; PARTIAL: some patches failed
    # or some nodes are NaN (listed in ``dropped``); NUMERICAL_ERROR: the stitching program
    # (3.3) did not solve, and every location is NaN; UNDETERMINED: nothing located because the
    # lines do not fix the locations (``message`` says why, as estimate_locations does).
    status: Status
    stitch_status: Status
    timings: dict[str, float]  # seconds per stage: partition, rigid_patches, patch_sdrs, signs, stitching
    # Patches left out: their SDR raised on every try, ended NUMERICAL_ERROR or gave non-finite
    # locations.
    num_failed_patches: int = 0
    # Node ids of every stitched component of the patch graph (disjoint, the main one first):
    # each one's rows of ``locations`` are in a frame of its own (translation, scale and sign).
    components: tuple[np.ndarray, ...] = ()
    message: str = ""  # why no node was located ("" when some were)

    @property
    def patch_certified(self) -> list[bool | None]:
        """The optimality certificate of every patch SDR (low-rank solver only)."""
        return [r.certified for r in self.patch_results]

    @property
    def certified(self) -> bool | None:
        """Whether every patch SDR's certificate held, as ``LocationResult.certified`` says it
        of one SDR: None when some patch has no certificate (a solver other than the low-rank
        one) or there is no patch."""
        certificates = self.patch_certified
        if not certificates or None in certificates:
            return None
        return all(certificates)


# ------------------------------------------------------------------------------------------
# the pipeline


def _usable_patch(index: int, result: LocationResult | None) -> bool:
    """Whether a patch SDR can be stitched: it returned finite locations, SOLVED or stopped by
    its work limit (MAX_ITERATIONS: the iterate, as the undistributed SDR returns it too)."""
    if result is None:
        return False  # raised on every try; executors.run_with_retries logged it
    usable = result.status in (Status.SOLVED, Status.MAX_ITERATIONS)
    if not usable or not np.all(np.isfinite(result.locations)):
        logger.warning("patch %d: SDR ended %s; patch dropped", index, result.status.name)
        return False
    if result.status is Status.MAX_ITERATIONS:
        # One still unfinished after max_split_depth cuts (or too small to cut): dropping it
        # would lose every camera no other patch covers (measured: a 500-frame synthetic
        # street, 477 of 500 cameras, when five patches stopped at the cap).
        logger.warning(
            "patch %d (%d nodes): SDR stopped at its work limit, relative optimality gap at most "
            "%.1e; stitched as it is", index, result.locations.shape[0],
            result.optimality_gap_bound / max(abs(result.objective), 1e-300),
        )
    return True


def _unit_rms(locations: np.ndarray) -> np.ndarray:
    """Centred and scaled to unit RMS radius: patches enter (3.3) on a common scale."""
    centred = locations - locations.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
    return centred / rms if rms > 0 else centred


def estimate_locations_distributed(
    edges: np.ndarray,
    directions: np.ndarray,
    num_nodes: int | None = None,
    options: DistributedOptions | Mapping[str, Any] | None = None,
    *,
    client: Any | None = None,
    patch_solver: PatchSolver | None = None,
) -> DistributedResult:
    """Estimate locations from pairwise lines by the distributed SDR of seed section 3.

    Parameters
    ----------
    edges : array_like, shape (m, 2)
        Node pairs of a connected (ideally parallel rigid) graph.
    directions : array_like, shape (m, d)
        Vectors along ``t_i - t_j`` per edge; normalised here. The patch SDRs ignore their
        sign; the patches' signs use it when the lines are signed (``options.patch_signs``).
    num_nodes : int, optional
        Defaults to ``edges.max() + 1``.
    options : DistributedOptions or dict, optional
    client : dask.distributed.Client, optional
        Runs the patch SDRs when ``options.executor`` is "dask"; takes precedence over
        ``options.scheduler_address``.
    patch_solver : callable, optional
        Replaces :func:`~colmap_sdr.locations.estimate_locations` for the patch SDRs (same
        signature), e.g. to test failing workers; picklable for the process and Dask executors.

    Returns
    -------
    DistributedResult
        ``locations`` up to a global translation, scale and sign; rows of nodes outside every
        usable patch (one whose SDR returned finite locations, SOLVED or MAX_ITERATIONS) are
        NaN and listed in ``dropped``, and every row is NaN when the stitching (3.3) of the
        main component did not solve. With ``options.separate_components``, each component of
        a patch graph that stays disconnected is stitched on its own: its nodes are one entry
        of ``components``, their rows in a frame of their own (the status is then PARTIAL).

    Examples
    --------
    >>> import numpy as np
    >>> from colmap_sdr import estimate_locations_distributed, DistributedOptions, nrmse
    >>> from colmap_sdr.locations.synthetic import erdos_renyi_edges
    >>> rng = np.random.default_rng(0)
    >>> t = rng.normal(size=(60, 3))
    >>> edges = erdos_renyi_edges(60, 20, rng)
    >>> opts = DistributedOptions(max_patch_size=30, executor="serial", show_progress=False)
    >>> result = estimate_locations_distributed(edges, t[edges[:, 0]] - t[edges[:, 1]], 60, opts)
    >>> bool(nrmse(result.locations, t) < 1e-4)
    True
    """
    options = coerce_options(options, DistributedOptions)
    edges, directions, num_nodes = location_arguments(edges, directions, num_nodes)
    check_executor(options, client)  # before the partition: a missing scheduler fails at once
    problem = LocationProblem(edges=edges, directions=directions, num_nodes=num_nodes)
    edges, directions, n = problem.edges, problem.directions, problem.num_nodes
    rng = np.random.default_rng(options.random_seed)
    timer = StageTimer(log=False)
    timer.seconds.update(signs=0.0, stitching=0.0)
    with timer("partition"):
        parts = partition_graph(n, edges, options.max_patch_size, rng,
                                core_fraction=options.core_fraction)
    logger.info("partition: %d parts of %d nodes", len(parts), n)
    with timer("rigid_patches"):
        chosen = rigid_patch_components if options.separate_components else _main_component
        components = chosen(
            n, edges, parts, dim=problem.dim, min_patch_size=options.min_patch_size,
            disconnected=options.disconnected_patch_graph,
            max_extension_rounds=options.max_extension_rounds,
        )
    logger.info("rigid patches: %d patches, %d patch-graph edges, %d component(s)",
                sum(len(c[0]) for c in components), sum(len(c[1]) for c in components),
                len(components))
    with timer("patch_sdrs"):
        components, results = _solve(edges, directions, n, components, options, rng, client,
                                     patch_solver)
    logger.info("patch SDRs ... done in %.2f s", timer.seconds["patch_sdrs"])
    return _said_why(problem, _stitch(problem, components, results, options, timer))


def _said_why(problem: LocationProblem, result: DistributedResult) -> DistributedResult:
    """``result``, with why nothing was located when nothing was, as estimate_locations says
    it (the lines may not fix the locations at all, which every patch then met)."""
    if result.dropped.size < problem.num_nodes:
        return result
    _, reason = undetermined_reason(problem)
    if reason:
        return dataclasses.replace(result, status=Status.UNDETERMINED, message=reason)
    return dataclasses.replace(result, message=(
        f"no patch could be stitched (the stitching program (3.3) ended "
        f"{result.stitch_status.name}; {result.num_failed_patches} patch(es) failed)"))


def _solve(edges: np.ndarray, directions: np.ndarray, num_nodes: int,
           components: list[tuple[list[np.ndarray], np.ndarray]], options: DistributedOptions,
           rng: np.random.Generator, client: Any | None, patch_solver: PatchSolver | None,
           ) -> tuple[list[tuple[list[np.ndarray], np.ndarray]],
                      dict[tuple[int, ...], LocationResult | None]]:
    """The patch SDRs, the unfinished ones solved again smaller (:mod:`.splitting`): the
    components of the patch graph over the final patches, and each patch's result by its
    nodes."""
    every_patch = [p for patches, _ in components for p in patches]
    solved = (solve_patches(edges, directions, every_patch, options, client=client,
                            patch_solver=patch_solver) if every_patch else [])
    every_patch, solved, num_split = split_unfinished(
        edges, directions, every_patch, solved, options, rng, client=client,
        patch_solver=patch_solver,
    )
    if num_split:
        # The smaller patches change the patch graph: its components again, as at the start.
        components = (patch_graph_components(every_patch, num_nodes)
                      if options.separate_components else [patch_graph(every_patch, num_nodes)])
    return components, {tuple(p.tolist()): r for p, r in zip(every_patch, solved)}


def _stitch(problem: LocationProblem, components: list[tuple[list[np.ndarray], np.ndarray]],
            results: dict[tuple[int, ...], LocationResult | None], options: DistributedOptions,
            timer: StageTimer) -> DistributedResult:
    """Signs and stitching (3.3) of every component of the patch graph, its usable patches
    only, and the result with its status."""
    edges, directions, n, dim = problem.edges, problem.directions, problem.num_nodes, problem.dim
    usable = {key: _usable_patch(i, r) for i, (key, r) in enumerate(results.items())}
    locations = np.full((n, dim), np.nan)
    kept_patches, kept_signs, kept_scales, kept_results, located = [], [], [], [], []
    stitch_status = Status.NUMERICAL_ERROR
    for index, (patches, patch_edges) in enumerate(components):
        if not all(usable[tuple(p.tolist())] for p in patches):
            # A failed patch leaves the patch graph; recompute its connected part without it
            # (the largest component: extending patches now would mean solving new SDRs).
            patches, patch_edges = patch_graph([p for p in patches if usable[tuple(p.tolist())]], n)
        if not patches:
            continue
        patch_results = [results[tuple(p.tolist())] for p in patches]
        stitched, component_signs = _stitch_component(patches, patch_edges, patch_results, edges,
                                                      directions, options, timer)
        if index == 0:
            stitch_status = stitched.status
        if stitched.status is not Status.SOLVED:
            # An unsolved (3.3) is no estimate: its iterate is not written as the locations.
            # The main component's failure is reported with the status below.
            if index == 0:
                break
            logger.warning("stitching program (3.3) of a %d-patch component ended with status %s",
                           len(patches), stitched.status.name)
            continue
        fresh = np.isnan(locations[stitched.nodes, 0])  # a node shared with an earlier component stays there
        nodes = stitched.nodes[fresh]
        if nodes.size:
            locations[nodes] = stitched.locations[fresh] - stitched.locations[fresh].mean(axis=0)
            located.append(np.sort(nodes))
        kept_patches += patches
        kept_signs.append(component_signs)
        kept_scales.append(stitched.scales * component_signs)
        kept_results += patch_results
    logger.info("stitching ... done in %.2f s: %s", timer.seconds["stitching"], stitch_status.name)
    if stitch_status is not Status.SOLVED:
        locations[:] = np.nan
        located = []
    if len(located) > 1:
        logger.warning("distributed SDR: the patch graph stays in %d components (%s nodes), each "
                       "located in a frame of its own", len(located),
                       ", ".join(str(c.size) for c in located))
    dropped = np.flatnonzero(np.isnan(locations[:, 0]))
    failed = list(usable.values()).count(False)
    status = _status(stitch_status, dropped, n, failed, len(located), kept_results)
    signs = np.concatenate(kept_signs) if kept_signs else np.zeros(0)
    scales = (np.concatenate(kept_scales) if kept_scales and stitch_status is Status.SOLVED
              else np.full(len(kept_patches), np.nan))
    return DistributedResult(
        locations=locations, dropped=dropped, patches=kept_patches, patch_signs=signs,
        patch_scales=scales, patch_results=kept_results, status=status,
        stitch_status=stitch_status, timings=dict(timer.seconds), num_failed_patches=failed,
        components=tuple(located),
    )


def _status(stitch_status: Status, dropped: np.ndarray, num_nodes: int, failed: int,
            num_components: int, results: list[LocationResult]) -> Status:
    """The distributed result's status (``DistributedResult.status`` says what each means)."""
    if stitch_status is not Status.SOLVED:
        logger.warning("stitching program (3.3) ended with status %s", stitch_status.name)
        return Status.NUMERICAL_ERROR
    if dropped.size or failed or num_components > 1:
        if dropped.size:
            logger.warning("distributed SDR: %d of %d nodes outside every usable patch",
                           dropped.size, num_nodes)
        return Status.PARTIAL
    if any(r.status is not Status.SOLVED for r in results):
        return Status.MAX_ITERATIONS
    return Status.SOLVED


def _stitch_component(patches: list[np.ndarray], patch_edges: np.ndarray,
                      results: list[LocationResult], edges: np.ndarray, directions: np.ndarray,
                      options: DistributedOptions,
                      timer: StageTimer) -> tuple[StitchResult, np.ndarray]:
    """Signs (``options.patch_signs``) and the stitching (3.3) of one connected patch graph:
    the stitching's result and the signs z^i of the patches."""
    with timer("signs"):
        coords = [_unit_rms(r.locations) for r in results]
        signs = _patch_signs(patches, patch_edges, coords, edges, directions, options.patch_signs)
    with timer("stitching"):
        stitched = stitch_patches(patches, coords, signs, tolerance=options.stitch_tolerance)
    return stitched, signs


def _patch_signs(patches: list[np.ndarray], patch_edges: np.ndarray, coords: list[np.ndarray],
                 edges: np.ndarray, directions: np.ndarray, method: str) -> np.ndarray:
    """The patches' signs z^i by ``method``; "lines" falls back to the EVM for unsigned lines."""
    evm = synchronize_signs(len(patches), patch_edges,
                            pairwise_patch_signs(patches, coords, patch_edges))
    if method == "evm":
        return evm
    signs, agreement = line_patch_signs(patches, coords, edges, directions)
    if not np.all(agreement >= SIGNED_LINES_MIN_AGREEMENT):
        logger.info("patch signs: the lines are not signed (a patch agrees with %.2f of its "
                    "lines); EVM signs of section 3.2", float(np.nanmin(agreement, initial=1.0)))
        return evm
    # Up to the one global sign the EVM leaves free.
    flipped = int(min(np.sum(evm != signs), np.sum(evm == signs)))
    if flipped:
        logger.warning("patch signs: the EVM of the pairwise registrations (3.2) disagrees with "
                       "the lines on %d of %d patches; the lines' signs are used", flipped,
                       len(patches))
    return signs


def _main_component(num_nodes: int, edges: np.ndarray, parts: list[np.ndarray], **kwargs: Any
                    ) -> list[tuple[list[np.ndarray], np.ndarray]]:
    """:func:`rigid_patches` as a one-component list (``separate_components=False``)."""
    patches, patch_edges = rigid_patches(num_nodes, edges, parts, **kwargs)
    return [(patches, patch_edges)] if patches else []
