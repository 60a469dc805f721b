"""The edge operators of the ADM (seed Appendix C) on one graph, none of them a dense dn x dn
or m x m matrix: B~ of a signed low-rank factor, B~ B~*, (B~ B~* + I)^-1 by Lemma C.1 (one
sparse n x n factorisation of the signless Laplacian, in Woodbury form) and the dual slack
L - B~*(z), sparse with the pattern of L. :mod:`.admm` runs the iterations on them.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.graph import degrees
from .problem import LocationProblem

__all__ = ["EdgeOperators"]


class EdgeOperators:
    """The operators B~, B~* and (B~ B~* + I)^-1 of Appendix C on one graph, and L - B~*(z)."""

    def __init__(self, problem: LocationProblem) -> None:
        self.n, self.d, self.m = problem.num_nodes, problem.dim, problem.num_edges
        self.edges = problem.edges
        self.i, self.j = problem.edges[:, 0], problem.edges[:, 1]
        n, d, m = self.n, self.d, self.m
        # (2d + 1) I_m + d M^T M; Woodbury turns its inverse into one n x n solve (Lemma C.1).
        self.c = 2.0 * d + 1.0
        adjacency = sp.coo_matrix((np.ones(m), (self.i, self.j)), shape=(n, n))
        signless = sp.diags(degrees(n, problem.edges).astype(float)) + adjacency + adjacency.T
        kernel = (sp.identity(n) * (self.c / d) + signless).tocsc()
        self._solve_kernel = spla.factorized(kernel)
        # L - B~*(z) keeps the sparsity of L (both are edge-block Laplacians), so it is formed as
        # L.data - P z with a fixed (nnz, m) map P instead of a new sparse matrix per iteration.
        lap = problem.laplacian()
        pattern = (lap + sp.kron(_laplacian_pattern(n, problem.edges), sp.identity(d))).tocsr()
        pattern.sum_duplicates()
        pattern.sort_indices()
        rows = np.repeat(np.arange(n * d), np.diff(pattern.indptr))
        keys = rows * (n * d) + pattern.indices
        a = np.arange(d)
        ii, jj = (self.i[:, None] * d + a).ravel(), (self.j[:, None] * d + a).ravel()
        edge = np.repeat(np.arange(m), d)
        r = np.concatenate([ii, jj, ii, jj])
        c = np.concatenate([ii, jj, jj, ii])
        sign = np.concatenate([np.ones(2 * d * m), -np.ones(2 * d * m)])
        position = np.searchsorted(keys, r * (n * d) + c)
        self._bstar_map = sp.csr_matrix(
            (sign, (position, np.tile(edge, 4))), shape=(keys.size, m)
        )
        self._lap_data = np.asarray(lap.tocsr()[rows, pattern.indices]).ravel()
        self._indices, self._indptr = pattern.indices, pattern.indptr
        self._rows = rows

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

    def b_of_factor(self, w: np.ndarray, signs: np.ndarray | None = None) -> np.ndarray:
        """B~(W diag(s) W^T) = [sum_c s_c ||W_i^c - W_j^c||^2]_l for every edge (2.5)."""
        w3 = w.reshape(self.n, self.d, -1)
        diff = w3[self.i] - w3[self.j]
        if signs is None:
            return np.einsum("mdr,mdr->m", diff, diff)
        return np.einsum("mdr,mdr,r->m", diff, diff, signs)

    def slack(self, z: np.ndarray) -> sp.csr_matrix:
        """L - B~*(z), B~*(z) = sum_l z_l C^l = (z-weighted graph Laplacian) Kronecker I_d."""
        data = self._lap_data - self._bstar_map @ z
        dim = self.n * self.d
        return sp.csr_matrix((data, self._indices, self._indptr), shape=(dim, dim))

    def dense_slack(self, z: np.ndarray) -> np.ndarray:
        """L - B~*(z) as a dense array."""
        dim = self.n * self.d
        out = np.zeros((dim, dim))
        out[self._rows, self._indices] = self._lap_data - self._bstar_map @ z
        return out


def _laplacian_pattern(n: int, edges: np.ndarray) -> sp.csr_matrix:
    """The graph Laplacian with unit weights (its pattern is that of every B~*(z))."""
    adjacency = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adjacency = adjacency + adjacency.T
    return (sp.diags(np.asarray(adjacency.sum(axis=1)).ravel()) - adjacency).tocsr()
