"""The eigenvector method (EVM) of rotation synchronization, one pass (seed section 4.1).

The 3n x 3n matrix ``H`` with blocks ``H_ij = R_rel^T`` and ``H_ji = R_rel`` on the edges
satisfies ``H X = D X`` for the stacked ``cam_from_world`` rotations ``X = [R_1; ...; R_n]`` and
the block degree matrix ``D`` when the measurements are exact, so the three leading
eigenvectors of ``D^-1/2 H D^-1/2`` span ``D^1/2 X`` up to a global 3x3 orthogonal factor. The
conventions are those of :mod:`colmap_sdr.motion.rotations`, which runs the passes.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..core.so3 import project_to_so3

# Up to this matrix size (50 cameras) a dense symmetric eigensolver is as fast as ARPACK
# (measured; beyond it, multi-threaded dense BLAS loses badly on a busy machine) and always
# converges.
_DENSE_EIGEN_MAX_SIZE = 150


def _chordal_errors(rotations: np.ndarray, edges: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """Seed 4.1 consistency errors ``||R_j R_i^T - R_rel||_F`` per edge."""
    predicted = rotations[edges[:, 1]] @ np.swapaxes(rotations[edges[:, 0]], 1, 2)
    return np.linalg.norm((predicted - relative).reshape(-1, 9), axis=1)


def _local_edges(nodes: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Edges renumbered to positions in the sorted node array ``nodes``."""
    return np.searchsorted(nodes, edges)


def eigenvector_method(
    num_nodes: int, edges: np.ndarray, relative_rotations: np.ndarray, *, tolerance: float = 1e-10
) -> tuple[np.ndarray, np.ndarray]:
    """One pass of the eigenvector method on a connected graph.

    Parameters
    ----------
    num_nodes : int
    edges : ndarray of int64, shape (m, 2)
        Edge (i, j) carries ``relative_rotations[e] = R_j R_i^T`` (COLMAP's cam2_from_cam1).
    relative_rotations : ndarray, shape (m, 3, 3)
    tolerance : float
        Relative tolerance of the sparse eigensolver.

    Returns
    -------
    rotations : ndarray, shape (num_nodes, 3, 3)
        ``cam_from_world`` rotations, up to a global rotation of the world frame.
    eigenvalues : ndarray, shape (4,)
        Leading eigenvalues of ``D^-1/2 H D^-1/2`` (the first three are 1 for exact data).
    """
    i, j = edges[:, 0], edges[:, 1]
    # Block (i, j) of H is R_i R_j^T = R_rel^T; block (j, i) is R_rel.
    a, b = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    rows_ij = (3 * i[:, None, None] + a).ravel()
    cols_ij = (3 * j[:, None, None] + b).ravel()
    values_ij = np.swapaxes(relative_rotations, 1, 2).ravel()
    rows = np.concatenate([rows_ij, cols_ij])
    cols = np.concatenate([cols_ij, rows_ij])
    # H_ji = (H_ij)^T: the same values at transposed positions.
    values = np.concatenate([values_ij, values_ij])
    degree = np.bincount(edges.ravel(), minlength=num_nodes).astype(np.float64)
    scale = np.repeat(1.0 / np.sqrt(degree), 3)
    values = values * scale[rows] * scale[cols]
    size = 3 * num_nodes
    if size <= _DENSE_EIGEN_MAX_SIZE:
        dense = np.zeros((size, size))
        np.add.at(dense, (rows, cols), values)
        # Only the four largest eigenpairs are needed (the subset driver skips the rest).
        count = min(4, size)
        eigenvalues, vectors = sla.eigh(dense, subset_by_index=[size - count, size - 1])
        order = np.argsort(eigenvalues)[::-1]
    else:
        matrix = sp.csr_matrix((values, (rows, cols)), shape=(size, size))
        # A deterministic start keeps the result reproducible.
        start = np.cos(np.arange(size) * 0.7 + 0.3)
        eigenvalues, vectors = spla.eigsh(matrix, k=4, which="LA", tol=tolerance, v0=start,
                                          maxiter=max(1000, 20 * size))
        order = np.argsort(eigenvalues)[::-1]
    eigenvalues, vectors = eigenvalues[order], vectors[:, order[:3]]
    blocks = (vectors * scale[:, None]).reshape(num_nodes, 3, 3)
    # The eigenvectors fix X only up to O(3); a reflection would make every block improper.
    if np.sum(np.linalg.det(blocks)) < 0:
        blocks[:, :, 2] *= -1.0
    return project_to_so3(blocks), eigenvalues
