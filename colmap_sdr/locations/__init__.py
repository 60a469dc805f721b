"""Camera locations from pairwise lines (seed section 2; Table 1, steps 9 and 9').

The problem and result types (:mod:`.problem`), the least-squares baseline (2.2) (:mod:`.ls`),
the SDR (2.6) by the certified low-rank solver (:mod:`.lowrank`, its exact certificate and gap
bound in :mod:`.certificate`), the ADM of Algorithm 1
(:mod:`.admm`) and Clarabel's interior point (:mod:`.clarabel`), the dispatcher
(:mod:`.estimate`), and the distributed SDR of section 3 (:mod:`.distributed`). Imports numpy,
scipy and clarabel only.
"""

from ..core.status import Status
from .estimate import estimate_locations, round_solution
from .problem import (
    AdmmOptions,
    LocationOptions,
    LocationProblem,
    LocationResult,
    LowRankOptions,
    SdrSolution,
)

__all__ = [
    "AdmmOptions",
    "LocationOptions",
    "LocationProblem",
    "LocationResult",
    "LowRankOptions",
    "SdrSolution",
    "Status",
    "estimate_locations",
    "round_solution",
]
