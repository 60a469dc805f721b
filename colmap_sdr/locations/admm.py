"""The alternating direction augmented Lagrangian method (ADM) for the SDR (2.6).

Algorithm 1 of the seed with the simplifications of Appendix C, organised so that no dense
dn x dn or m x m matrix is needed on large problems:

* T^k is kept as a factor W (dn x r), T^k = W W^T: the update (C.18d) T = -mu V_- D_- V_-^T
  only involves the negative eigenpairs of F, and T* is observed to be of low rank.
* F = L - T/mu - B*(z) is sparse minus low rank, B*(z) being the z-weighted graph Laplacian
  Kronecker I_d, so its negative eigenpairs come from LOBPCG on that operator, warm-started from
  the previous iteration's eigenvectors (dense eigh on small problems).
* R^k is never formed: the z-step needs only B(R^k), and R^k = F^k + T^k/mu gives it from B(T),
  B(T_previous) and B B*(z) (C.18b).
* (B B* + I)^-1 is Lemma C.1: B B^T = d M^T M + 2d I with M the unsigned incidence matrix, whose
  nonzero spectrum is that of the n x n signless Laplacian M M^T; the inverse is applied through
  one sparse factorisation of (2d + 1)/d I_n + M M^T (the Woodbury form of (C.20b)).
* Tr(HT) = 0 holds at every iterate by (C.19); the eigenvectors are also projected off the
  translations explicitly so that round-off cannot break it.

Stopping and the penalty update follow Wen, Goldfarb & Yin (2010, the seed's [62]): relative
primal infeasibility, dual infeasibility and duality gap below a tolerance; mu is rescaled when
one infeasibility dominates the other for a while.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.graph import degrees, weighted_laplacian
from .ls import centroid_basis, solve_ls
from ..core.status import Status
from .problem import AdmmOptions, LocationProblem, SdrSolution

logger = logging.getLogger(__name__)


class _EdgeOperators:
    """The operators B~, B~* and (B~ B~* + I)^-1 of Appendix C on one graph."""

    def __init__(self, problem: LocationProblem) -> None:
        self.n, self.d, self.m = problem.num_nodes, problem.dim, problem.num_edges
        self.edges = problem.edges
        self.i, self.j = problem.edges[:, 0], problem.edges[:, 1]
        n, d = self.n, self.d
        # (2d + 1) I_m + d M^T M; Woodbury turns its inverse into one n x n solve (Lemma C.1).
        self.c = 2.0 * d + 1.0
        adjacency = sp.coo_matrix((np.ones(self.m), (self.i, self.j)), shape=(n, n))
        signless = sp.diags(degrees(n, problem.edges).astype(float)) + adjacency + adjacency.T
        kernel = (sp.identity(n) * (self.c / d) + signless).tocsc()
        self._solve_kernel = spla.factorized(kernel)

    def node_sums(self, z: np.ndarray) -> np.ndarray:
        """M z: the sum of edge values at every node."""
        return np.bincount(self.i, z, self.n) + np.bincount(self.j, z, self.n)

    def bbstar(self, z: np.ndarray) -> np.ndarray:
        """B~ B~*(z) = (d M^T M + 2d I) z, from (C.21)."""
        s = self.node_sums(z)
        return self.d * (s[self.i] + s[self.j]) + 2.0 * self.d * z

    def solve_bbstar_plus_identity(self, v: np.ndarray) -> np.ndarray:
        """(B~ B~* + I)^-1 v by Lemma C.1 in Woodbury form."""
        y = self._solve_kernel(self.node_sums(v))
        return (v - (y[self.i] + y[self.j])) / self.c

    def b_of_factor(self, w: np.ndarray) -> np.ndarray:
        """B~(W W^T) = [Tr(C^l W W^T)]_l = ||W_i - W_j||_F^2 for every edge (2.5)."""
        w3 = w.reshape(self.n, self.d, -1)
        diff = w3[self.i] - w3[self.j]
        return np.einsum("mdr,mdr->m", diff, diff)

    def bstar(self, z: np.ndarray) -> sp.csr_matrix:
        """B~*(z) = sum_l z_l C^l = (z-weighted graph Laplacian) Kronecker I_d."""
        lap = weighted_laplacian(self.n, self.edges, z)
        return sp.kron(lap, sp.identity(self.d), format="csr")


def _gram_distance_sq(a: np.ndarray, b: np.ndarray) -> float:
    """||A A^T - B B^T||_F^2 through r x r products only."""
    aa, bb, ab = a.T @ a, b.T @ b, a.T @ b
    return float(max(np.sum(aa * aa) + np.sum(bb * bb) - 2.0 * np.sum(ab * ab), 0.0))


class _NegativeEigenpairs:
    """Negative eigenpairs of F = S - W W^T / mu on the centred subspace (S sparse).

    Dense eigh for small dn; LOBPCG warm-started from the last call's eigenvectors otherwise,
    growing the block until its largest Ritz value is nonnegative, so that every negative
    eigenpair (the whole of (C.18d)) is captured.
    """

    def __init__(self, dim: int, translations: np.ndarray, options: AdmmOptions, seed: int = 0):
        self.dim = dim
        self.u = translations
        self.options = options
        self.rng = np.random.default_rng(seed)
        self.previous: np.ndarray | None = None

    def __call__(self, s: sp.csr_matrix, w: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
        if self.dim <= self.options.dense_max_dim:
            return self._dense(s, w, mu)
        return self._lobpcg(s, w, mu)

    def _dense(self, s: sp.csr_matrix, w: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
        f = s.toarray() - (w @ w.T) / mu
        vals, vecs = sla.eigh(f, driver="evr", subset_by_value=(-np.inf, 0.0))
        return vals, vecs

    def _lobpcg(self, s: sp.csr_matrix, w: np.ndarray, mu: float) -> tuple[np.ndarray, np.ndarray]:
        u = self.u

        def matvec(x: np.ndarray) -> np.ndarray:
            return s @ x - w @ (w.T @ x) / mu

        op = spla.LinearOperator((self.dim, self.dim), matvec=matvec, matmat=matvec, dtype=float)
        k = max(w.shape[1], 1) + self.options.eig_buffer
        while True:
            if 5 * k > self.dim:
                # LOBPCG itself falls back to a dense solver here, without constraint support.
                return self._dense(s, w, mu)
            # Warm start: the last negative eigenvectors, then the range of the current T (where
            # F's negative part lives), then random directions; orthonormal and centred.
            seeds = [] if self.previous is None else [self.previous]
            seeds += [w, self.rng.standard_normal((self.dim, k))]
            x0 = np.concatenate(seeds, axis=1)
            x0 -= u @ (u.T @ x0)
            x0 = np.linalg.qr(x0)[0][:, :k]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                vals, vecs = spla.lobpcg(op, x0, Y=u, largest=False, tol=1e-9, maxiter=200)
            order = np.argsort(vals)
            vals, vecs = vals[order], vecs[:, order]
            if vals[-1] >= 0:
                break
            k *= 2
        self.previous = vecs
        negative = vals < 0
        return vals[negative], vecs[:, negative]


def _initial_factor(problem: LocationProblem, ops: _EdgeOperators, warm_start: bool) -> np.ndarray:
    """T^0 = s^2 t t^T from the LS solution, scaled so the median constraint value is 1."""
    if not warm_start:
        return np.zeros((problem.num_nodes * problem.dim, 0))
    locations, _ = solve_ls(problem)
    w = locations.reshape(-1, 1)
    median = float(np.median(ops.b_of_factor(w)))
    return w / np.sqrt(median) if median > 0 else w


def solve_sdr_admm(
    problem: LocationProblem,
    options: AdmmOptions | None = None,
    *,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> SdrSolution:
    """Solve the SDR (2.6) by the ADM of Algorithm 1.

    Parameters
    ----------
    problem : LocationProblem
    options : AdmmOptions, optional
    callback : callable, optional
        Called after every iteration with the iteration number and a dict of the relative
        primal/dual infeasibilities, gap, objective and penalty.

    Returns
    -------
    SdrSolution
        T* as a factor (T* = factor @ factor.T) with status and residuals.
    """
    options = options or AdmmOptions()
    n, d, m = problem.num_nodes, problem.dim, problem.num_edges
    ops = _EdgeOperators(problem)
    lap = problem.laplacian()
    lap_norm = float(sp.linalg.norm(lap))
    deg = degrees(n, problem.edges)
    # B~(L)_l = Tr(L_ii) + Tr(L_jj) - 2 Tr(L_ij) = (d - 1)(deg_i + deg_j + 2): each Q has trace d-1.
    b_lap = (d - 1.0) * (deg[ops.i] + deg[ops.j] + 2.0)
    translations = centroid_basis(n, d)
    eig = _NegativeEigenpairs(n * d, translations, options)
    projections = problem.projections()

    w = _initial_factor(problem, ops, options.warm_start_ls)
    trace0 = float(np.sum(w * w)) if w.shape[1] else float(n)
    mu = options.initial_penalty_scale * trace0 / max(lap_norm, 1e-12)
    b_t = ops.b_of_factor(w) if w.shape[1] else np.zeros(m)
    # R^0 = L (PSD, the dual slack of z = 0) and nu^0 = the slack of the scaled T^0.
    nu = np.maximum(b_t - 1.0, 0.0)
    eta = np.zeros(m)
    b_r_minus_b_l = np.zeros(m)
    status = Status.MAX_ITERATIONS
    z = np.zeros(m)
    pinf = dinf = gap = np.inf
    pobj = dobj = np.nan
    pinf_history: list[float] = []
    dinf_history: list[float] = []
    iteration = 0
    for iteration in range(1, options.max_iterations + 1):
        # (C.18a)
        z = -ops.solve_bbstar_plus_identity((b_t - nu - 1.0) / mu + b_r_minus_b_l - eta)
        s = lap - ops.bstar(z)
        try:
            vals, vecs = eig(s, w, mu)
        except (np.linalg.LinAlgError, ValueError) as exc:
            logger.warning("ADM eigendecomposition failed at iteration %d: %s", iteration, exc)
            status = Status.NUMERICAL_ERROR
            break
        # (C.18d) T = -mu V_- D_- V_-^T, kept as its factor; project off translations (C.19).
        vecs = vecs - translations @ (translations.T @ vecs)
        w_new = vecs * np.sqrt(-mu * vals)[None, :]
        # (C.18c), (C.18e)
        shifted = z - nu / mu
        eta = np.maximum(shifted, 0.0)
        nu_new = -mu * np.minimum(shifted, 0.0)
        b_t_new = ops.b_of_factor(w_new) if w_new.shape[1] else np.zeros(m)
        # B~(R^{k+1}) - B~(L) with R^{k+1} = F^{k+1} + T^{k+1}/mu (C.18b), without forming R.
        b_r_minus_b_l = -ops.bbstar(z) + (b_t_new - b_t) / mu

        # Residuals of the standard form (C.2)/(C.5): primal A(X) = b, dual A*(y) + S = W.
        pinf = float(np.linalg.norm(b_t_new - nu_new - 1.0) / (1.0 + np.sqrt(m)))
        change = _gram_distance_sq(w_new, w) + float(np.sum((nu_new - nu) ** 2))
        dinf = float(np.sqrt(change) / mu / (1.0 + lap_norm))
        w3 = w_new.reshape(n, d, -1)
        diff = w3[ops.i] - w3[ops.j]
        pobj = float(np.einsum("mar,mab,mbr->", diff, projections, diff))
        dobj = float(np.sum(z))
        gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
        w, b_t, nu = w_new, b_t_new, nu_new
        if callback is not None:
            callback(
                iteration,
                {"primal": pinf, "dual": dinf, "gap": gap, "objective": pobj, "mu": mu,
                 "rank": float(w.shape[1])},
            )
        if logger.isEnabledFor(logging.DEBUG) and iteration % 50 == 0:
            logger.debug(
                "ADM %5d: pinf %.2e dinf %.2e gap %.2e obj %.6e mu %.2e rank %d",
                iteration, pinf, dinf, gap, pobj, mu, w.shape[1],
            )
        if max(pinf, dinf, gap) < options.tolerance:
            status = Status.SOLVED
            break
        if options.adapt_penalty:
            pinf_history.append(pinf)
            dinf_history.append(dinf)
            if iteration % options.penalty_update_every == 0:
                ratio = np.median(pinf_history) / max(np.median(dinf_history), 1e-300)
                # mu weighs dual feasibility in (C.6): raise it when dual infeasibility lags.
                if ratio > options.penalty_balance_ratio:
                    mu /= options.penalty_factor
                elif ratio < 1.0 / options.penalty_balance_ratio:
                    mu *= options.penalty_factor
                pinf_history.clear()
                dinf_history.clear()
    return SdrSolution(
        factor=w,
        status=status,
        iterations=iteration,
        objective=pobj,
        dual_objective=dobj,
        primal_infeasibility=pinf,
        dual_infeasibility=dinf,
    )
