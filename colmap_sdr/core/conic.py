"""Linear cone programs by Clarabel: the one place that sets its tolerances and reads its status.

Every cone program of the project goes through :func:`solve_linear_conic`: the SDR (2.6) of the
reference solver, the S-REAPER program (4.4) of the line stage and the stitching SOCP (3.3) of
the distributed solver.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from .status import Status

CLARABEL_STATUS = {  # Clarabel status names, mapped once for every cone program
    "Solved": Status.SOLVED,
    "AlmostSolved": Status.SOLVED,
    "MaxIterations": Status.MAX_ITERATIONS,
    "MaxTime": Status.MAX_ITERATIONS,
}


def solve_linear_conic(
    q: np.ndarray, a_mat: sp.csc_matrix, b: np.ndarray, cones: list, tolerance: float
) -> "clarabel.DefaultSolution":
    """Minimise q^T x subject to A x + s = b, s in cones, with Clarabel, silently.

    ``tolerance`` is Clarabel's absolute and relative gap and its feasibility tolerance.
    """
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = tolerance
    settings.tol_gap_rel = tolerance
    settings.tol_feas = tolerance
    nvar = q.shape[0]
    return clarabel.DefaultSolver(sp.csc_matrix((nvar, nvar)), q, a_mat, b, cones, settings).solve()


def conic_status(solution: "clarabel.DefaultSolution") -> Status:
    """The :class:`Status` of a Clarabel solution (NUMERICAL_ERROR for every failure)."""
    return CLARABEL_STATUS.get(str(solution.status), Status.NUMERICAL_ERROR)
