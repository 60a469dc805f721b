"""The distributed SDR of seed section 3 (Table 1, step 9').

:mod:`.partition` and :mod:`.patches` (3.1), :mod:`.executors` (the patch SDRs), :mod:`.splitting`
(unfinished patches solved again smaller), :mod:`.signs`
(the patches' signs: 3.2 and EVM over Z2, or the signed lines), :mod:`.stitching` (3.3); :mod:`.estimate` chains them.
"""

from .estimate import DistributedOptions, DistributedResult, estimate_locations_distributed
from .executors import PatchSolver, solve_patches
from .partition import partition_graph
from .patches import patch_graph, patch_overlaps, rigid_patches
from .signs import line_patch_signs, pairwise_patch_signs, synchronize_signs
from .stitching import StitchResult, stitch_patches

__all__ = [
    "DistributedOptions",
    "DistributedResult",
    "PatchSolver",
    "StitchResult",
    "estimate_locations_distributed",
    "line_patch_signs",
    "pairwise_patch_signs",
    "partition_graph",
    "patch_graph",
    "patch_overlaps",
    "rigid_patches",
    "solve_patches",
    "stitch_patches",
    "synchronize_signs",
]
