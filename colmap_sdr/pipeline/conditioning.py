"""Is a located model's location problem well posed and solved, and are its centres therefore
solved again from the points before bundle adjustment?

Directions alone fix camera centres up to one scale only when the line graph is parallel rigid
and the centres are in general position. Nearly collinear centres (forward motion, corridors,
drone strips) make the spacing along the line unobservable in practice: every line is nearly
parallel to the path, and the SDR's T* gains a near-degenerate direction. The same caution holds
for a solve that ended at its iteration limit, PARTIAL (distributed: patches lost) or with a
failed certificate, and for centres that fit their lines poorly even at a certified optimum
(noisy or outlier lines, as on untextured dino: the optimum of (2.6) is then too rough a start
for bundle adjustment, which converged to a wrong model from it). Such a model's centres are solved again from the points before bundle
adjustment (:func:`colmap_sdr.colmap.positioning.position_with_points`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..core.status import Status
from .options import MapperOptions
from .results import Conditioning, LocatedModel


def solve_problems(status: Status, certified: bool | None) -> list[str]:
    """What makes a location solve's result doubtful, the one rule the conditioning and the
    report's verdict share: it did not end SOLVED, or its optimality certificate failed (None:
    a solver without one, nothing to fail)."""
    problems = []
    if status is not Status.SOLVED:
        problems.append(f"the location solve ended {status.name}")
    if certified is False:
        problems.append("the SDR optimum is not certified")
    return problems


def collinearity(centres: np.ndarray) -> float:
    """Second over first singular value of the centred ``centres`` (k, 3)."""
    if centres.shape[0] < 3:
        return float("nan")
    singular = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
    return float(singular[1] / singular[0]) if singular[0] > 0 else float("nan")


def assess_location(model: LocatedModel, collinear_ratio_max: float,
                    line_residual_p90_max_deg: float = float("inf")) -> Conditioning:
    """The problems of ``model``'s location result, each as a short phrase; a model whose SDR
    was skipped (``LocatedModel.sdr_skipped``) has that one.

    Parameters
    ----------
    model : LocatedModel
    collinear_ratio_max : float
        Centres whose :func:`collinearity` is below this count as nearly collinear.
    line_residual_p90_max_deg : float
        Centres whose lines' 90th-percentile residual angle (``LocatedModel.line_residual_p90_deg``)
        is above this fit them poorly.
    """
    ratio = collinearity(model.centres)
    if model.sdr_skipped:
        # Decided before any solve (stages.sdr_skip_reason): the centres come from the points,
        # from a random start; the LS start is no location result to judge.
        return Conditioning(collinearity=ratio,
                            problems=(f"{model.sdr_skipped}: the SDR was skipped",),
                            general_position=False)
    problems = []
    if np.isfinite(ratio) and ratio < collinear_ratio_max:
        problems.append(f"nearly collinear centres (singular value ratio {ratio:.3g})")
    general_position = not problems
    problems += solve_problems(model.result.status, model.result.certified)
    if model.line_residual_p90_deg > line_residual_p90_max_deg:
        problems.append(f"the centres fit their lines poorly (a tenth of the lines more than "
                        f"{model.line_residual_p90_deg:.2f} deg off)")
    return Conditioning(collinearity=ratio, problems=tuple(problems),
                        general_position=general_position)


def conditioned(model: LocatedModel, options: MapperOptions) -> LocatedModel:
    """``model`` with its :class:`Conditioning` (:func:`assess_location`) and the decision it
    makes: with ``location_fallback`` "points", an ill-posed model's centres are solved again
    from the points, unless position priors made them metric (the priors fix what an
    ill-posed problem leaves free, such as the spacing along a road)."""
    conditioning = assess_location(model, options.collinear_ratio_max,
                                   options.line_residual_p90_max_deg)
    metric = model.priors is not None and model.priors.used
    reposition = (conditioning.ill_posed and options.location_fallback == "points"
                  and not metric)
    return dataclasses.replace(model, conditioning=conditioning, reposition=reposition)
