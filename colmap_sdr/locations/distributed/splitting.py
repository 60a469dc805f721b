"""Unfinished patch SDRs solved again as smaller patches.

A patch whose SDR (2.6) stops at its work limit is usually one where the relaxation is not
tight: its optimum has rank above one and costs less than the true configuration, and the
centres read from it can be wrong by pieces (a street segment reflected about a weak joint,
which unsigned lines cannot see). Measured on a 1000-frame synthetic street: one
patch of 90 cameras ended MAX_ITERATIONS with a relative gap bound of 1, its lines' median
error 0.1 deg; the true centres cost 4.94 in (2.6), its optimum 0.18 (leading eigenvalues
6.5e4, 5.7e3, 177); its centres disagreed with 30 % of their cheirality-signed lines and stayed
17 m off inside the patch after bundle adjustment. The same 90 cameras cut into 3 to 6
patches of 24 to 54 all solved and certified, agreeing with every signed line.

So before the stitching, the partition of section 3.1 is applied again inside every patch
whose SDR did not end SOLVED, at half its size, and those smaller patches are solved in its
place; they take part in the patch graph and the stitching (3.3) as any other patch.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ...core.graph import induced_edge_mask
from ...core.status import Status
from ..problem import LocationResult
from .options import MIN_OVERLAP
from .executors import PatchSolver, solve_patches
from .options import DistributedOptions
from .partition import partition_graph
from .patches import rigid_patch_components

logger = logging.getLogger(__name__)


def split_patch(patch: np.ndarray, edges: np.ndarray, options: DistributedOptions,
                rng: np.random.Generator, dim: int = 3) -> list[np.ndarray]:
    """The rigid patches (global node ids) of section 3.1's partition of ``patch``'s induced
    subgraph at half its size; empty when the patch is too small to cut."""
    max_size = patch.size // 2
    if max_size < max(2 * MIN_OVERLAP, options.min_patch_size):
        return []
    inside = edges[induced_edge_mask(edges, patch)]
    local = np.searchsorted(patch, inside)
    parts = partition_graph(patch.size, local, max_size, rng, core_fraction=options.core_fraction)
    components = rigid_patch_components(
        patch.size, local, parts, dim=dim, min_patch_size=options.min_patch_size,
        disconnected=options.disconnected_patch_graph,
        max_extension_rounds=options.max_extension_rounds,
    )
    return [patch[nodes] for patches, _ in components for nodes in patches]


def _unfinished(result: LocationResult | None) -> bool:
    return result is None or result.status is not Status.SOLVED


def split_unfinished(
    edges: np.ndarray, directions: np.ndarray, patches: list[np.ndarray],
    results: list[LocationResult | None], options: DistributedOptions, rng: np.random.Generator,
    *, client: Any | None = None, patch_solver: PatchSolver | None = None,
) -> tuple[list[np.ndarray], list[LocationResult | None], int]:
    """Every patch whose SDR did not end SOLVED replaced by :func:`split_patch`'s smaller
    patches, solved; ``options.max_split_depth`` times over, on what is still unfinished.

    Returns
    -------
    patches, results : lists
        The patches and their results, the replaced ones removed and the new ones appended.
    num_split : int
        How many patches were replaced.
    """
    patches, results = list(patches), list(results)
    known = {tuple(p.tolist()) for p in patches}
    num_split = 0
    dim = directions.shape[1]
    for _ in range(options.max_split_depth):
        replaced, added = [], []
        for index, (patch, result) in enumerate(zip(patches, results)):
            if not _unfinished(result):
                continue
            smaller = [p for p in split_patch(patch, edges, options, rng, dim)
                       if tuple(p.tolist()) not in known]
            if not smaller:
                continue
            logger.info("patch of %d nodes: SDR ended %s; solved again as %d patches of %s nodes",
                        patch.size, result.status.name if result is not None else "failed",
                        len(smaller), ", ".join(str(p.size) for p in smaller))
            known.update(tuple(p.tolist()) for p in smaller)
            replaced.append(index)
            added += smaller
        if not added:
            break
        solved = solve_patches(edges, directions, added, options, client=client,
                               patch_solver=patch_solver)
        gone = set(replaced)
        patches = [p for i, p in enumerate(patches) if i not in gone] + added
        results = [r for i, r in enumerate(results) if i not in gone] + solved
        num_split += len(replaced)
    return patches, results, num_split
