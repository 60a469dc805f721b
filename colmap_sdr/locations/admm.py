"""The alternating direction augmented Lagrangian method (ADM) for the SDR (2.6).

Algorithm 1 of the seed with the simplifications of Appendix C, organised so that no dense
dn x dn or m x m matrix is needed on large problems (the edge operators are in
:mod:`.admm_operators`):

* T^k is kept as a signed factor, T^k = W diag(s) W^T: the update (C.18d) T = -mu V_- D_- V_-^T
  only involves the negative eigenpairs of F, and T* is observed to be of low rank.
* F = L - T/mu - B*(z) is sparse minus low rank, B*(z) being the z-weighted graph Laplacian
  Kronecker I_d, so its negative eigenpairs come from LOBPCG on that operator, warm-started from
  the previous iteration's eigenvectors (dense eigh on small problems).
* R^k is never formed: the z-step needs only B(R^k), and R^k = F^k + T^k_hat/mu gives it from B(T),
  B(T_hat) and B B*(z) (C.18b).
* (B B* + I)^-1 is Lemma C.1: B B^T = d M^T M + 2d I with M the unsigned incidence matrix, whose
  nonzero spectrum is that of the n x n signless Laplacian M M^T; the inverse is applied through
  one sparse factorisation of (2d + 1)/d I_n + M M^T (the Woodbury form of (C.20b)).
* Tr(HT) = 0 holds at every iterate by (C.19); the eigenvectors are also projected off the
  translations explicitly so that round-off cannot break it.

Two of the practical details the seed leaves to Wen, Goldfarb & Yin (2010, the seed's [62]):

* The step size rho of the primal update, X^{k+1} = X^k + rho mu (A*(y) + S - W), i.e.
  T^{k+1} = (1 - rho) T^k + rho T_hat^{k+1} with T_hat^{k+1} = -mu V_- D_- V_-^T (and likewise
  for nu); any rho in (0, (1 + sqrt 5) / 2) converges. For rho > 1 the relaxed T^k is not PSD,
  hence the signed factor; the solution returned is T_hat, which is PSD by construction.
* The penalty mu, rescaled when the primal or the dual side of the duality gap dominates for a
  window of iterations (see the loop: each infeasibility weighted as it enters the gap).

Stopping: relative primal infeasibility, dual infeasibility and duality gap below a tolerance.

What limits the ADM (measured, scripts/bench_admm.py): the gap is about
||X*|| ||A*(y) + S - W|| with ||X*|| = ||(T*, nu*)|| of order 10^3 at n >= 50, so a relative
objective error of 1e-4 needs the relative dual infeasibility below 1e-4 p* / (||X*|| ||L||):
about 1e-9 at sigma = 0.01 without outliers (p* is tiny against ||X*|| ||L||), about 4e-7 with
5 % outliers. A first-order method reaches the second in a thousand or two iterations and the
first not in thousands.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.options import coerce_options
from ..core.status import Status
from .admm_operators import EdgeOperators
from .ls import centroid_basis, solve_ls
from .problem import AdmmOptions, LocationProblem, SdrSolution

logger = logging.getLogger(__name__)


def _signed_distance_sq(a: np.ndarray, sa: np.ndarray, b: np.ndarray, sb: np.ndarray) -> float:
    """||A diag(sa) A^T - B diag(sb) B^T||_F^2 through r x r products only."""
    aa, bb, ab = a.T @ a, b.T @ b, a.T @ b
    value = (
        np.einsum("i,ij,j,ij->", sa, aa, sa, aa)
        + np.einsum("i,ij,j,ij->", sb, bb, sb, bb)
        - 2.0 * np.einsum("i,ij,j,ij->", sa, ab, sb, ab)
    )
    return float(max(value, 0.0))


def _combine(
    w_hat: np.ndarray, w: np.ndarray, signs: np.ndarray, rho: float
) -> tuple[np.ndarray, np.ndarray]:
    """rho T_hat + (1 - rho) T as a compact signed factor (QR, then an r x r eigenproblem).

    Eigenvalues below 1e-12 of the largest are dropped: they are round-off of the combination.
    """
    if rho == 1.0 or w.shape[1] == 0:
        return w_hat, np.ones(w_hat.shape[1])
    if w_hat.shape[1] == 0:
        factor, weights = w, (1.0 - rho) * signs
    else:
        factor = np.concatenate([w_hat, w], axis=1)
        weights = np.concatenate([np.full(w_hat.shape[1], rho), (1.0 - rho) * signs])
    q, r = np.linalg.qr(factor)
    vals, vecs = np.linalg.eigh((r * weights) @ r.T)
    keep = np.abs(vals) > 1e-12 * max(float(np.abs(vals).max()), 1e-300)
    vals, vecs = vals[keep], vecs[:, keep]
    return (q @ vecs) * np.sqrt(np.abs(vals)), np.sign(vals)


class _NegativeEigenpairs:
    """Negative eigenpairs of F = S - W diag(s) W^T / mu on the centred subspace (S sparse).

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

    @property
    def dense(self) -> bool:
        return self.dim <= self.options.dense_max_dim

    def __call__(
        self, s: sp.csr_matrix | np.ndarray, w: np.ndarray, signs: np.ndarray, mu: float
    ) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(s, np.ndarray):
            return self._dense(s, w, signs, mu)
        return self._lobpcg(s, w, signs, mu)

    def _dense(
        self, s: sp.csr_matrix | np.ndarray, w: np.ndarray, signs: np.ndarray, mu: float
    ) -> tuple[np.ndarray, np.ndarray]:
        f = s if isinstance(s, np.ndarray) else s.toarray()
        f = f - (w * signs) @ w.T / mu
        vals, vecs = sla.eigh(f, driver="evr", subset_by_value=(-np.inf, 0.0))
        return vals, vecs

    def _lobpcg(
        self, s: sp.csr_matrix, w: np.ndarray, signs: np.ndarray, mu: float
    ) -> tuple[np.ndarray, np.ndarray]:
        u = self.u
        ws = w * signs / mu

        def matvec(x: np.ndarray) -> np.ndarray:
            return s @ x - ws @ (w.T @ x)

        op = spla.LinearOperator((self.dim, self.dim), matvec=matvec, matmat=matvec, dtype=float)
        k = max(w.shape[1], 1) + self.options.eig_buffer
        while True:
            if 5 * k > self.dim - u.shape[1]:
                # LOBPCG itself falls back to a dense solver here (its test counts the
                # constraints Y = u), without constraint support.
                return self._dense(s, w, signs, mu)
            # Warm start: the last negative eigenvectors, then the range of the current T (where
            # F's negative part lives), then random directions; orthonormal and centred.
            seeds = [] if self.previous is None else [self.previous]
            seeds += [w, self.rng.standard_normal((self.dim, k))]
            x0 = np.concatenate(seeds, axis=1)
            x0 -= u @ (u.T @ x0)
            x0 = np.linalg.qr(x0)[0][:, :k]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                vals, vecs = spla.lobpcg(
                    op, x0, Y=u, largest=False, tol=self.options.eig_tolerance,
                    maxiter=self.options.eig_max_iterations,
                )
            order = np.argsort(vals)
            vals, vecs = vals[order], vecs[:, order]
            if vals[-1] >= 0:
                break
            k *= 2
        self.previous = vecs
        negative = vals < 0
        return vals[negative], vecs[:, negative]


def _initial_factor(problem: LocationProblem, ops: EdgeOperators, warm_start: bool) -> np.ndarray:
    """T^0 = s^2 t t^T from the LS solution, scaled so the median constraint value is 1."""
    if not warm_start:
        return np.zeros((problem.num_nodes * problem.dim, 0))
    locations, _ = solve_ls(problem)
    w = locations.reshape(-1, 1)
    median = float(np.median(ops.b_of_factor(w)))
    return w / np.sqrt(median) if median > 0 else w


def _residuals(ops: EdgeOperators, projections: np.ndarray, lap_norm: float, w_hat: np.ndarray,
               nu_hat: np.ndarray, b_t_hat: np.ndarray, w: np.ndarray, signs: np.ndarray,
               nu: np.ndarray, z: np.ndarray, mu: float) -> tuple[float, float, float, float, float]:
    """Relative primal and dual infeasibility, primal and dual objective and relative gap of
    one ADM iteration: the residuals of the standard form (C.2)/(C.5) at the PSD iterate
    X_hat, primal A(X) = b, dual A*(y) + S - W = (X_hat - X^k) / mu."""
    m, n, d = ops.m, ops.n, ops.d
    pinf = float(np.linalg.norm(b_t_hat - nu_hat - 1.0) / (1.0 + np.sqrt(m)))
    change = _signed_distance_sq(w_hat, np.ones(w_hat.shape[1]), w, signs)
    change += float(np.sum((nu_hat - nu) ** 2))
    dinf = float(np.sqrt(change) / mu / (1.0 + lap_norm))
    w3 = w_hat.reshape(n, d, -1)
    diff = w3[ops.i] - w3[ops.j]
    pobj = float(np.einsum("mar,mab,mbr->", diff, projections, diff))
    dobj = float(np.sum(z))
    gap = abs(pobj - dobj) / (1.0 + abs(pobj) + abs(dobj))
    return pinf, dinf, pobj, dobj, gap


class _PenaltyBalance:
    """The adaptive penalty of the ADM (``AdmmOptions.adapt_penalty``): every
    ``penalty_update_every`` iterations, mu moves by ``penalty_factor`` towards balancing the
    primal-side and the dual-side errors, their medians over those iterations."""

    def __init__(self, options: AdmmOptions, num_edges: int, lap_norm: float) -> None:
        self.options, self.num_edges, self.lap_norm = options, num_edges, lap_norm
        self.primal: list[float] = []
        self.dual: list[float] = []

    def update(self, iteration: int, mu: float, pinf: float, dinf: float, pobj: float,
               dobj: float, w_hat: np.ndarray, nu_hat: np.ndarray, z: np.ndarray) -> float:
        """The penalty for the next iteration."""
        # The gap splits as Tr(L T) - sum(z) = -<X_hat, A*(y) + S - W> + z^T (A(X_hat) - b)
        # (X_hat S = 0): primal infeasibility enters it weighted by ||z||, dual
        # infeasibility by ||X_hat||. Balance the primal-side error max(pinf, its gap term)
        # against the dual-side one; a ratio of pinf to dinf alone ignores these weights.
        options = self.options
        scale = 1.0 + abs(pobj) + abs(dobj)
        x_norm = np.sqrt(float(np.sum((w_hat.T @ w_hat) ** 2)) + float(np.sum(nu_hat**2)))
        self.primal.append(max(pinf, pinf * (1.0 + np.sqrt(self.num_edges))
                               * float(np.linalg.norm(z)) / scale))
        self.dual.append(max(dinf, dinf * (1.0 + self.lap_norm) * x_norm / scale))
        if iteration % options.penalty_update_every == 0:
            ratio = np.median(self.primal) / max(np.median(self.dual), 1e-300)
            # mu weighs dual feasibility in (C.6): raise it when the dual side lags.
            if ratio > options.penalty_balance_ratio:
                mu /= options.penalty_factor
            elif ratio < 1.0 / options.penalty_balance_ratio:
                mu *= options.penalty_factor
            self.primal.clear()
            self.dual.clear()
        return mu


def solve_sdr_admm(
    problem: LocationProblem,
    options: AdmmOptions | Mapping[str, Any] | None = None,
    *,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> SdrSolution:
    """Solve the SDR (2.6) by the ADM of Algorithm 1.

    Parameters
    ----------
    problem : LocationProblem
    options : AdmmOptions or dict, optional
    callback : callable, optional
        Called after every iteration with the iteration number and a dict of the relative
        primal/dual infeasibilities, gap, primal and dual objective, penalty and rank.

    Returns
    -------
    SdrSolution
        T* as a factor (T* = factor @ factor.T) with status and residuals.

    Examples
    --------
    >>> import numpy as np
    >>> from colmap_sdr.locations.synthetic import noisy_directions, random_rigid_graph
    >>> rng = np.random.default_rng(0)
    >>> edges = random_rigid_graph(12, 6, 3, rng)
    >>> truth = rng.standard_normal((12, 3))
    >>> problem = LocationProblem(edges=edges, num_nodes=12,
    ...                           directions=noisy_directions(truth, edges, 0.05, 0.0, rng))
    >>> solve_sdr_admm(problem).status.name
    'SOLVED'
    """
    options = coerce_options(options, AdmmOptions)
    n, d, m = problem.num_nodes, problem.dim, problem.num_edges
    ops = EdgeOperators(problem)
    lap_norm = float(sp.linalg.norm(problem.laplacian()))
    translations = centroid_basis(n, d)
    eig = _NegativeEigenpairs(n * d, translations, options)
    projections = problem.projections()
    w, signs, b_t, nu, mu = _start(problem, ops, options, lap_norm)
    eta, b_r_minus_b_l, z = np.zeros(m), np.zeros(m), np.zeros(m)
    status = Status.MAX_ITERATIONS
    w_hat = w
    pinf = dinf = gap = np.inf
    pobj = dobj = np.nan
    balance = _PenaltyBalance(options, m, lap_norm)
    iteration = 0
    for iteration in range(1, options.max_iterations + 1):
        # (C.18a)
        z = -ops.solve_bbstar_plus_identity((b_t - nu - 1.0) / mu + b_r_minus_b_l - eta)
        s = ops.dense_slack(z) if eig.dense else ops.slack(z)
        try:
            vals, vecs = eig(s, w, signs, mu)
        except (np.linalg.LinAlgError, ValueError) as exc:
            logger.warning("ADM eigendecomposition failed at iteration %d: %s", iteration, exc)
            status = Status.NUMERICAL_ERROR
            break
        w_hat = _t_hat_factor(vals, vecs, mu, translations)
        eta, nu_hat, b_t_hat, b_r_minus_b_l = _multiplier_step(ops, z, nu, mu, w_hat, b_t)
        pinf, dinf, pobj, dobj, gap = _residuals(ops, projections, lap_norm, w_hat, nu_hat,
                                                 b_t_hat, w, signs, nu, z, mu)
        w, signs, b_t, nu = _relaxed_step(options.step_size, w_hat, b_t_hat, nu_hat, w, signs,
                                          b_t, nu)
        _report(callback, iteration, pinf, dinf, gap, pobj, dobj, mu, w_hat.shape[1])
        if max(pinf, dinf, gap) < options.tolerance:
            status = Status.SOLVED
            break
        if options.adapt_penalty:
            mu = balance.update(iteration, mu, pinf, dinf, pobj, dobj, w_hat, nu_hat, z)
    return SdrSolution(
        factor=w_hat,
        status=status,
        iterations=iteration,
        objective=pobj,
        dual_objective=dobj,
        primal_infeasibility=pinf,
        dual_infeasibility=dinf,
    )


def _start(
    problem: LocationProblem, ops: EdgeOperators, options: AdmmOptions, lap_norm: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The first iterate: the factor of T^0 with its signs, B~(T^0), nu^0 and the penalty mu."""
    w = _initial_factor(problem, ops, options.warm_start_ls)
    signs = np.ones(w.shape[1])
    trace0 = float(np.sum(w * w)) if w.shape[1] else float(problem.num_nodes)
    mu = options.initial_penalty_scale * trace0 / max(lap_norm, 1e-12)
    b_t = ops.b_of_factor(w) if w.shape[1] else np.zeros(problem.num_edges)
    # R^0 = L (PSD, the dual slack of z = 0) and nu^0 = the slack of the scaled T^0.
    nu = np.maximum(b_t - 1.0, 0.0)
    return w, signs, b_t, nu, mu


def _t_hat_factor(vals: np.ndarray, vecs: np.ndarray, mu: float,
                  translations: np.ndarray) -> np.ndarray:
    """(C.18d) T_hat = -mu V_- D_- V_-^T from the negative eigenpairs of F, kept as its factor;
    the eigenvectors are projected off the translations (C.19) so round-off cannot break it."""
    vecs = vecs - translations @ (translations.T @ vecs)
    return vecs * np.sqrt(-mu * vals)[None, :]


def _multiplier_step(
    ops: EdgeOperators, z: np.ndarray, nu: np.ndarray, mu: float, w_hat: np.ndarray,
    b_t: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(C.18c) and (C.18e): eta and nu_hat; then B~(T_hat) and B~(R^{k+1}) - B~(L)."""
    shifted = z - nu / mu
    eta = np.maximum(shifted, 0.0)
    nu_hat = -mu * np.minimum(shifted, 0.0)
    b_t_hat = ops.b_of_factor(w_hat) if w_hat.shape[1] else np.zeros(ops.m)
    # B~(R^{k+1}) - B~(L) with R^{k+1} = F^{k+1} + T_hat^{k+1}/mu (C.18b), without forming R.
    b_r_minus_b_l = -ops.bbstar(z) + (b_t_hat - b_t) / mu
    return eta, nu_hat, b_t_hat, b_r_minus_b_l


def _relaxed_step(
    rho: float, w_hat: np.ndarray, b_t_hat: np.ndarray, nu_hat: np.ndarray, w: np.ndarray,
    signs: np.ndarray, b_t: np.ndarray, nu: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The step of Wen et al.: X^{k+1} = (1 - rho) X^k + rho X_hat^{k+1}, as the signed factor
    of T with B~(T), and nu."""
    if rho == 1.0:
        return w_hat, np.ones(w_hat.shape[1]), b_t_hat, nu_hat
    w, signs = _combine(w_hat, w, signs, rho)
    b_t = rho * b_t_hat + (1.0 - rho) * b_t
    nu = rho * nu_hat + (1.0 - rho) * nu
    return w, signs, b_t, nu


def _report(callback: Callable[[int, dict[str, float]], None] | None, iteration: int,
            pinf: float, dinf: float, gap: float, pobj: float, dobj: float, mu: float,
            rank: int) -> None:
    """The caller's callback with this iteration's measures, and a debug line every 50."""
    if callback is not None:
        callback(
            iteration,
            {"primal": pinf, "dual": dinf, "gap": gap, "objective": pobj,
             "dual_objective": dobj, "mu": mu, "rank": float(rank)},
        )
    if logger.isEnabledFor(logging.DEBUG) and iteration % 50 == 0:
        logger.debug(
            "ADM %5d: pinf %.2e dinf %.2e gap %.2e obj %.6e mu %.2e rank %d",
            iteration, pinf, dinf, gap, pobj, mu, rank,
        )
