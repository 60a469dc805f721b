"""Pairwise lines from epipolar constraints and robust subspace estimation (seed section 4.2).

For an edge (i, j) with rotation estimates, every inlier correspondence gives a unit vector
nu_ij^k (4.3b) normal to its epipolar plane. All epipolar planes of the pair contain the baseline,
so in the noiseless case the nu_ij^k span a 2D subspace whose normal is the line Gamma_ij through
the camera centres (4.3a). The seed fits that subspace by S-REAPER (4.4), a convex relaxation of
least absolute deviations that ignores outlying samples, where PCA (least squares) does not.

Conventions. The seed's R_i is camera-to-world and t_i the camera centre; COLMAP's
``cam_from_world`` rotation is its transpose, so the world-frame viewing ray of a normalised
image point p is ``rotations[i].T @ [p, 1]``. The direction returned per edge is a unit vector
along ``c_i - c_j`` (world camera centres, ``c = -R^T t`` in COLMAP terms), oriented by
cheirality: the 3D points the correspondences triangulate to lie in front of both cameras.

The stage in the seed's order: :mod:`.samples` computes the samples (4.3b); :mod:`.reaper` fits
their plane by a solver of (4.4), ``"irls"`` (default, S-REAPER by batched IRLS), ``"clarabel"``
(S-REAPER exactly, the reference) or ``"pca"`` (least squares, the seed's baseline of Figure 6);
:mod:`.estimate` runs the stage over a view graph, with its degeneracy tests. :mod:`.segments`
holds the per-edge reductions over the flat sample arrays they share.
"""

from .estimate import LineOptions, LineResult, LineSolver, estimate_lines
from .reaper import PlaneFit, pca_planes, s_reaper_clarabel, s_reaper_irls
from .samples import SubspaceSamples, subspace_samples

__all__ = [
    "LineOptions",
    "LineResult",
    "LineSolver",
    "PlaneFit",
    "SubspaceSamples",
    "estimate_lines",
    "pca_planes",
    "s_reaper_clarabel",
    "s_reaper_irls",
    "subspace_samples",
]

# doctest.testmod(colmap_sdr.motion.lines) runs the examples of the solvers exported here.
__test__ = {"s_reaper_irls": s_reaper_irls, "s_reaper_clarabel": s_reaper_clarabel,
            "estimate_lines": estimate_lines}
