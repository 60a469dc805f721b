"""Section 3.3: global locations from sign-corrected patches by a second-order cone program."""

from __future__ import annotations

from dataclasses import dataclass

import clarabel
import numpy as np
import scipy.sparse as sp

from ...core.conic import conic_status, solve_linear_conic
from ...core.status import Status


@dataclass(frozen=True)
class StitchResult:
    """The solution of the stitching program (3.3)."""

    locations: np.ndarray  # (N, d) global locations of the covered nodes, in ``nodes`` order
    nodes: np.ndarray  # node ids, sorted
    scales: np.ndarray  # (P,) c^i >= 1 of the sign-corrected patches
    translations: np.ndarray  # (P, d) t^i
    objective: float  # sum of the unsquared residual norms (3.3a)
    status: Status
    iterations: int


def stitch_patches(
    patches: list[np.ndarray],
    local_coordinates: list[np.ndarray],
    signs: np.ndarray,
    *,
    tolerance: float = 1e-8,
) -> StitchResult:
    """Global locations from sign-corrected patches by the convex program (3.3) with Clarabel.

    min sum_i sum_{k in P_i} || t_k - (c^i z^i t^i_k + t^i) ||_2  subject to  c^i >= 1.

    Variables x = [t_k (N d), c^i (P), t^i (P d)]; every residual is a second-order cone
    (u_ik, r_ik) with the epigraph u_ik >= ||r_ik|| appended to x. The global translation is
    fixed by t^0 = 0, which changes no minimiser's shape (the cost is translation invariant).

    Parameters
    ----------
    patches : list of ndarray
        Sorted node ids of every patch.
    local_coordinates : list of ndarray, shape (|P_i|, d)
    signs : ndarray, shape (P,)
        z^i from :func:`~.signs.synchronize_signs`.
    tolerance : float
        Clarabel's gap and feasibility tolerances.

    Returns
    -------
    StitchResult
    """
    num_patches = len(patches)
    if num_patches == 0 or len(local_coordinates) != num_patches or np.shape(signs) != (num_patches,):
        raise ValueError(
            f"{num_patches} patches, {len(local_coordinates)} local coordinate sets and "
            f"{np.shape(signs)=}: expected one of each per patch, at least one patch"
        )
    nodes = np.unique(np.concatenate(patches))
    dim = local_coordinates[0].shape[1]
    columns = _Columns.of(nodes.size, num_patches, sum(p.size for p in patches), dim)
    a_mat, b, q, cones = _program(patches, local_coordinates, signs, nodes, dim, columns)
    sol = solve_linear_conic(q, a_mat, b, cones, tolerance)
    status = conic_status(sol)
    x = np.asarray(sol.x)
    translations = np.zeros((num_patches, dim))
    translations[1:] = x[columns.t:columns.u].reshape(num_patches - 1, dim)
    return StitchResult(
        locations=x[:columns.c].reshape(nodes.size, dim),
        nodes=nodes,
        scales=x[columns.c:columns.t].copy(),
        translations=translations,
        objective=float(np.sum(x[columns.u:])),
        status=status,
        iterations=int(sol.iterations),
    )


@dataclass(frozen=True)
class _Columns:
    """Where the variables of (3.3) sit in x: the t_k (N d) from 0, the c^i (P) from ``c``, the
    t^i for i >= 1 ((P - 1) d) from ``t``, one epigraph variable per residual from ``u``;
    ``total`` columns in all."""

    c: int
    t: int
    u: int
    total: int

    @classmethod
    def of(cls, num_nodes: int, num_patches: int, num_terms: int, dim: int) -> _Columns:
        """The layout for N = ``num_nodes``, P = ``num_patches`` and ``num_terms`` residuals."""
        col_c = num_nodes * dim  # c^i columns follow the t_k columns
        col_t = col_c + num_patches  # then t^i for i >= 1
        col_u = col_t + (num_patches - 1) * dim  # then one epigraph variable per residual
        return cls(col_c, col_t, col_u, col_u + num_terms)


def _program(
    patches: list[np.ndarray], local_coordinates: list[np.ndarray], signs: np.ndarray,
    nodes: np.ndarray, dim: int, columns: _Columns,
) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray, list]:
    """A, b, q and the cones of (3.3) in Clarabel's form: min q^T x, s = b - A x in the cones."""
    num_patches = len(patches)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    vals: list[np.ndarray] = []
    term = 0
    offsets = np.arange(dim)
    for i, (patch, coords) in enumerate(zip(patches, local_coordinates)):
        k = np.searchsorted(nodes, patch)
        size = patch.size
        cone_base = (term + np.arange(size)) * (dim + 1)  # first row of each cone
        # Cone rows s = b - A x with s = (u_ik, t_k - c^i z^i that_k - t^i), b = 0.
        rows.append(cone_base)
        cols.append(columns.u + term + np.arange(size))
        vals.append(-np.ones(size))
        r = (cone_base[:, None] + 1 + offsets[None, :]).ravel()
        rows.append(r)
        cols.append((k[:, None] * dim + offsets[None, :]).ravel())
        vals.append(-np.ones(size * dim))
        rows.append(r)
        cols.append(np.full(size * dim, columns.c + i))
        vals.append((signs[i] * coords).ravel())
        if i > 0:
            rows.append(r)
            cols.append(np.tile(columns.t + (i - 1) * dim + offsets, size))
            vals.append(np.ones(size * dim))
        term += size
    soc_rows = term * (dim + 1)
    # (3.3b) c^i >= 1 as s = c^i - 1 >= 0, i.e. A = -e_c, b = -1.
    rows.append(soc_rows + np.arange(num_patches))
    cols.append(columns.c + np.arange(num_patches))
    vals.append(-np.ones(num_patches))
    a_mat = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(soc_rows + num_patches, columns.total),
    )
    b = np.concatenate([np.zeros(soc_rows), -np.ones(num_patches)])
    q = np.zeros(columns.total)
    q[columns.u:] = 1.0  # (3.3a)
    cones = [clarabel.SecondOrderConeT(dim + 1)] * term + [clarabel.NonnegativeConeT(num_patches)]
    return a_mat, b, q, cones
