"""The distributed SDR of seed section 3 (Table 1, step 9')."""

from .estimate import (
    DistributedOptions,
    DistributedResult,
    StitchResult,
    estimate_locations_distributed,
    pairwise_patch_signs,
    partition_graph,
    patch_graph,
    patch_overlaps,
    rigid_patches,
    solve_patches,
    stitch_patches,
    synchronize_signs,
)

__all__ = [
    "DistributedOptions",
    "DistributedResult",
    "StitchResult",
    "estimate_locations_distributed",
    "pairwise_patch_signs",
    "partition_graph",
    "patch_graph",
    "patch_overlaps",
    "rigid_patches",
    "solve_patches",
    "stitch_patches",
    "synchronize_signs",
]
