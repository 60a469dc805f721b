"""Is a located model's location problem well posed and solved? (issue 12)

Directions alone fix camera centres up to one scale only when the line graph is parallel rigid
and the centres are in general position. Nearly collinear centres (forward motion, corridors,
drone strips) make the spacing along the line unobservable in practice: every line is nearly
parallel to the path, and the SDR's T* gains a near-degenerate direction. The same caution holds
for a solve that ended at its iteration limit (unless its proven gap bound is within
:data:`NEAR_OPTIMAL_GAP` of the optimum), PARTIAL (distributed: patches lost) or with a failed
certificate. Such a model's centres are solved again from the points before bundle
adjustment (:func:`colmap_sdr.colmap.refine.position_with_points`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.status import Status
from ..locations import LocationResult
from ..locations.distributed import DistributedResult
from .stages import LocatedModel


@dataclass(frozen=True)
class Conditioning:
    """How far one model's location result can be trusted."""

    # Second over first singular value of the centred centres: 0 on a line, 1 for a round
    # cloud (NaN with fewer than three cameras).
    collinearity: float
    problems: tuple[str, ...]  # empty when the centres are in general position and certified
    # The centres are in general position (not collinear, the lines not all parallel): a
    # problem, if any, is only that the solve did not finish or certify, so the centres are a
    # good start for solving them again.
    general_position: bool = True

    @property
    def ill_posed(self) -> bool:
        return bool(self.problems)


def collinearity(centres: np.ndarray) -> float:
    """Second over first singular value of the centred ``centres`` (k, 3)."""
    if centres.shape[0] < 3:
        return float("nan")
    singular = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
    return float(singular[1] / singular[0]) if singular[0] > 0 else float("nan")


# A solve stopped short (the low-rank solver's stall rule) whose proven optimality gap bound is
# at most this fraction of its objective counts as solved: its centres are the optimum's for
# every purpose here. Measured on a 1000-frame street collection: patches stalled at 4e-6 to
# 1e-5, and global positioning from such centres made them worse (median 6.96 -> 8.29 m) in
# 188 s; a patch that needs repositioning has a bound near its whole objective.
NEAR_OPTIMAL_GAP = 1e-3


def _near_optimal(result: LocationResult) -> bool:
    if result.status is Status.SOLVED:
        return result.certified is not False
    bound = result.optimality_gap_bound
    return (result.status is Status.MAX_ITERATIONS and bool(np.isfinite(bound))
            and bound <= NEAR_OPTIMAL_GAP * max(abs(result.objective), 1e-300))


def near_optimal(result: LocationResult | DistributedResult) -> bool:
    """Whether a location solve that did not end SOLVED and certified is within
    :data:`NEAR_OPTIMAL_GAP` of its optimum by its proven bound (every patch of a distributed
    run, whose stitching succeeded)."""
    if isinstance(result, DistributedResult):
        return (result.stitch_status is Status.SOLVED and result.status is Status.MAX_ITERATIONS
                and all(_near_optimal(patch) for patch in result.patch_results))
    return _near_optimal(result)


def assess_location(model: LocatedModel, collinear_ratio_max: float,
                    parallel_lines_min: float = 1.0) -> Conditioning:
    """The problems of ``model``'s location result, each as a short phrase.

    Parameters
    ----------
    model : LocatedModel
    collinear_ratio_max : float
        Centres whose :func:`collinearity` is below this count as nearly collinear.
    parallel_lines_min : float
        An LS result on lines at least this aligned (``LocatedModel.line_alignment``) was
        chosen for them instead of the SDR, and says so.
    """
    ratio = collinearity(model.centres)
    problems = []
    if getattr(model.result, "method", "") == "ls" and model.line_alignment >= parallel_lines_min:
        problems.append(f"nearly parallel lines ({model.line_alignment:.4f} of their scatter on "
                        "one axis): the SDR was skipped for an LS start")
    if np.isfinite(ratio) and ratio < collinear_ratio_max:
        problems.append(f"nearly collinear centres (singular value ratio {ratio:.3g})")
    general_position = not problems
    result = model.result
    if near_optimal(result):
        return Conditioning(collinearity=ratio, problems=tuple(problems),
                            general_position=general_position)
    if result.status is not Status.SOLVED:
        problems.append(f"the location solve ended {result.status.name}")
    certified = result.certified
    if isinstance(result, DistributedResult):
        certified = None if None in certified else all(certified)
    if certified is False:
        problems.append("the SDR optimum is not certified")
    return Conditioning(collinearity=ratio, problems=tuple(problems),
                        general_position=general_position)
