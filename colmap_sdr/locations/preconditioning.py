"""Preconditioned inner solves of the low-rank SDR (:mod:`.lowrank`): the augmented
Lagrangian minimised by L-BFGS at fixed multipliers and penalty, in X = R Y."""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..core.graph import weighted_laplacian
from .ls import centroid_basis, lift_translations
from .problem import LocationProblem

# Largest dn preconditioned (see Preconditioner): 200 cameras, above the distributed SDR's
# patches (max_patch_size 150). On well-mixed random graphs the preconditioner does not pay,
# and its dense triangular solves grow as dn^2 per evaluation: measured at n = 200 / 500
# (average degree 40, sigma 0.01), 14.1 / 34.4 s against 7.8 / 15.8 s without it.
PRECONDITION_MAX_DIM = 600


def laplacian_condition(problem: LocationProblem, lap: sp.csr_matrix) -> float:
    """lambda_max / lambda_2 of the location Laplacian L on the centred subspace (dense; for dn
    up to ``PRECONDITION_MAX_DIM``): whether the inner solves need the preconditioner.

    lambda_1 is the LS cost (near zero whatever the graph: the true centres nearly annihilate
    L), so the shape beyond the scale is fixed as firmly as lambda_2 says; lambda_max is
    bounded by Gershgorin (the largest absolute row sum of L is an upper bound, so the ratio
    errs towards preconditioning). Barely rigid patches (streets, chains) reach 1e6 to
    1e8, well-mixed random graphs stay below 1e2.
    """
    dense = lap.toarray()
    lifted = lift_translations(dense, centroid_basis(problem.num_nodes, problem.dim))
    values = sla.eigh(lifted, eigvals_only=True, subset_by_index=[0, 1], check_finite=False)
    top = float(np.abs(dense).sum(axis=1).max())
    return top / values[1] if values[1] > 0 else float("inf")


class Objective(Protocol):
    """The augmented Lagrangian of :mod:`.lowrank`: value and gradient, and the edge blocks."""

    def __call__(self, yflat: np.ndarray, z: np.ndarray, rho: float, r: int) -> tuple[float, np.ndarray]: ...

    def differences(self, y: np.ndarray) -> np.ndarray: ...


class Preconditioner:
    """The change of variables Y = R^-1 X that conditions the inner L-BFGS solves.

    The augmented Lagrangian's Hessian in the block D_l = Y_i - Y_j of edge l is
    2 Q_l + 4 rho vec(D_l) vec(D_l)^T - 2 a_l I with a_l = max(z_l - rho (||D_l||^2 - 1), 0):
    L-like off the constraints, plus a stiff rank-one term on every active edge (a_l > 0).
    Near a solution Y is close to rank one, so in the basis of its right singular vectors
    (the cost is invariant under Y -> Y V, V orthogonal) that term sits in the leading column
    alone, along gamma_l. The leading column is therefore preconditioned by
    M_1 = L + 4 rho sum_{a_l > 0} (gamma_l^T D_l v_1)^2 (e_i - e_j)(e_i - e_j)^T (x) gamma_l
    gamma_l^T and the other columns by M_0 = L; both get a small multiple of the graph
    Laplacian (definite off the translations for any connected graph) and of the identity (for
    the translations, which the cost never sees). X = R Y column by column, M = R^T R.

    Why: L alone is 0 on the along-line directions and near-singular wherever a patch is barely
    rigid. Measured on a 110-camera patch of a synthetic street collection (cond(L) ~ 8e7 off
    the translations), every unpreconditioned inner solve hit its 500-iteration cap and 100
    multiplier updates missed the feasibility tolerance (66 s); preconditioned, it certified in
    33 updates (7.5 s). Weighting every column by rho instead (M ⊗ I_r) over-stiffens the
    directions the rank-one term does not touch and stalls L-BFGS once rho grows.

    Dense Cholesky (LAPACK) up to ``PRECONDITION_MAX_DIM`` rows; larger problems run
    unpreconditioned.
    """

    def __init__(self, problem: LocationProblem, lap: sp.csr_matrix) -> None:
        n, d = problem.num_nodes, problem.dim
        self.problem = problem
        graph = weighted_laplacian(n, problem.edges, np.ones(problem.num_edges)).toarray()
        shift = 1e-2 * float(np.mean(np.diag(graph))) / n
        self.base = lap.toarray() + 1e-3 * np.kron(graph, np.eye(d))
        self.base[np.diag_indices_from(self.base)] += shift
        self.rest = sla.cholesky(self.base, lower=False, check_finite=False)  # R_0
        self.lead = self.rest  # R_1, refactorised by update()

    def update(self, objective: Objective, y: np.ndarray, z: np.ndarray, rho: float) -> np.ndarray:
        """Refactorise M_1 at ``y``; returns y in the basis of its right singular vectors."""
        _, _, vt = np.linalg.svd(y, full_matrices=False)
        y = y @ vt.T
        diff = objective.differences(y)
        norms = np.einsum("mdr,mdr->m", diff, diff)
        active = np.maximum(z - rho * (norms - 1.0), 0.0) > 0
        along = np.einsum("md,md->m", self.problem.directions, diff[:, :, 0])[active]
        gamma = self.problem.directions[active]
        weights = 4.0 * rho * along**2
        stiff = self.problem.edge_block_laplacian(
            weights[:, None, None] * gamma[:, :, None] * gamma[:, None, :], active
        )
        self.lead = sla.cholesky(self.base + stiff.toarray(), lower=False, check_finite=False)
        return y

    def to_y(self, x: np.ndarray) -> np.ndarray:
        """Y = R^-1 X (X of shape (dn, r))."""
        return self._columns(x, lambda f, c: sla.solve_triangular(f, c, check_finite=False))

    def to_x(self, y: np.ndarray) -> np.ndarray:
        """X = R Y."""
        return self._columns(y, lambda f, c: f @ c)

    def gradient_to_x(self, grad_y: np.ndarray) -> np.ndarray:
        """dF/dX = R^-T dF/dY."""
        return self._columns(
            grad_y, lambda f, c: sla.solve_triangular(f, c, trans="T", check_finite=False)
        )

    def _columns(self, a: np.ndarray, apply: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        out = np.empty_like(a)
        out[:, :1] = apply(self.lead, a[:, :1])
        if a.shape[1] > 1:
            out[:, 1:] = apply(self.rest, a[:, 1:])
        return out


def inner_solve(
    objective: Objective, preconditioner: Preconditioner | None, y: np.ndarray, z: np.ndarray,
    rho: float, max_iterations: int, gradient_drop: float = 0.0,
) -> np.ndarray:
    """One L-BFGS solve of the augmented Lagrangian at fixed (z, rho), in X = R Y when
    preconditioned.

    With ``gradient_drop`` (unpreconditioned solves only) it stops once the gradient's largest
    entry fell to that fraction of its value at the start: an inexact inner solve, as the
    augmented Lagrangian method allows while the multipliers are still far off. Otherwise it
    runs to a gradient of 1e-12 or ``max_iterations``.
    """
    # Imported here: half a second, which the refinement's child process would pay for nothing.
    import scipy.optimize as so

    size, r = y.shape
    settings = {"maxiter": max_iterations, "gtol": 1e-12, "ftol": 1e-15}
    if preconditioner is None and gradient_drop > 0:
        start = float(np.abs(objective(y.ravel(), z, rho, r)[1]).max())
        settings["gtol"] = max(1e-12, gradient_drop * start)
    if preconditioner is None:
        res = so.minimize(objective, y.ravel(), args=(z, rho, r), jac=True, method="L-BFGS-B",
                          options=settings)
        return res.x.reshape(size, r)
    y = preconditioner.update(objective, y, z, rho)

    def in_x(xflat: np.ndarray) -> tuple[float, np.ndarray]:
        value, grad = objective(preconditioner.to_y(xflat.reshape(size, r)).ravel(), z, rho, r)
        return value, preconditioner.gradient_to_x(grad.reshape(size, r)).ravel()

    res = so.minimize(in_x, preconditioner.to_x(y).ravel(), jac=True, method="L-BFGS-B",
                      options=settings)
    return preconditioner.to_y(res.x.reshape(size, r))
