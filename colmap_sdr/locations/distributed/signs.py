"""The patches' unknown negations: section 3.2's pairwise registrations and EVM over Z2, or each
patch's own signed lines.

The SDR reads only the projectors d d^T, so every patch's solution has a sign of its own. The
seed recovers the signs from the overlaps (3.2) and synchronises them over the patch graph
(EVM). One wrong registration (a small or nearly degenerate overlap, a patch whose solve
stopped far from its optimum) then flips the whole part of the patch graph beyond it: measured
on a 2000-frame synthetic street, 9 of 32 patches ended opposite to the rest and
more than a tenth of the model's lines pointed backwards. Lines signed by cheirality (the
mapper's, along c_i - c_j) fix each patch's sign by its own lines' majority, with nothing
propagated.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ...core.graph import induced_edge_mask
from ...core.linalg import leading_eigenvectors
from .options import MIN_OVERLAP

# The lines are taken as signed when, in every patch, at least this share of them agree with
# the patch's solution up to its one sign (about 1/2 for unsigned or randomly signed lines).
SIGNED_LINES_MIN_AGREEMENT = 0.75


def pairwise_patch_signs(
    patches: list[np.ndarray],
    local_coordinates: list[np.ndarray],
    patch_edges: np.ndarray,
) -> np.ndarray:
    """Relative signs z^ij = sign(c^ij*) of the registrations (3.2), by their closed form.

    For the overlap K = P_i intersect P_j, (3.2) is least squares in (c^ij, t^ij); with both
    point sets centred over K, c^ij* = <t^i_K - mean, t^j_K - mean> / ||t^j_K - mean||^2.

    Parameters
    ----------
    patches : list of ndarray
        Sorted node ids of every patch.
    local_coordinates : list of ndarray, shape (|P_i|, d)
        Row r of ``local_coordinates[i]`` is node ``patches[i][r]`` in patch i's frame.
    patch_edges : ndarray, shape (q, 2)

    Returns
    -------
    ndarray, shape (q,)
        +1 or -1 per patch edge (+1 when c^ij* is exactly zero).
    """
    signs = np.ones(len(patch_edges))
    for e, (i, j) in enumerate(np.asarray(patch_edges, dtype=np.int64)):
        common, ri, rj = np.intersect1d(patches[i], patches[j], assume_unique=True, return_indices=True)
        if common.size < MIN_OVERLAP:
            raise ValueError(f"patches {i} and {j} share {common.size} node(s) but (3.2) needs >= 2")
        a = local_coordinates[i][ri]
        b = local_coordinates[j][rj]
        a = a - a.mean(axis=0)
        b = b - b.mean(axis=0)
        signs[e] = -1.0 if float(np.sum(a * b)) < 0 else 1.0
    return signs


def synchronize_signs(num_patches: int, patch_edges: np.ndarray, pairwise: np.ndarray) -> np.ndarray:
    """Patch signs z^i from relative signs z^ij by the eigenvector method over Z2.

    The signs of the leading eigenvector of the symmetric matrix with entries z^ij on the patch
    graph's edges maximise, in relaxation, the number of satisfied z^i z^j = z^ij; the global
    sign is fixed so that z^0 = +1.

    Parameters
    ----------
    num_patches : int
    patch_edges : ndarray, shape (q, 2)
    pairwise : ndarray, shape (q,)

    Returns
    -------
    ndarray, shape (num_patches,)
        +1 or -1 per patch.
    """
    patch_edges = np.asarray(patch_edges, dtype=np.int64).reshape(-1, 2)
    pairwise = np.asarray(pairwise, dtype=float)
    if pairwise.shape != (patch_edges.shape[0],):
        raise ValueError(f"{pairwise.shape=} but expected ({patch_edges.shape[0]},)")
    if num_patches == 1 or patch_edges.size == 0:
        return np.ones(num_patches)
    z = sp.coo_matrix((pairwise, (patch_edges[:, 0], patch_edges[:, 1])), shape=(num_patches,) * 2)
    z = (z + z.T).tocsr()
    lead = leading_eigenvectors(z, 1, np.ones)[:, 0]
    signs = np.where(lead >= 0, 1.0, -1.0)
    return signs * signs[0]


def line_patch_signs(
    patches: list[np.ndarray],
    local_coordinates: list[np.ndarray],
    edges: np.ndarray,
    directions: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each patch's sign from its own lines: +1 when most of its lines point along
    ``t_i - t_j`` of its solution, else -1.

    Parameters
    ----------
    patches : list of ndarray
        Sorted node ids of every patch.
    local_coordinates : list of ndarray, shape (|P_i|, d)
        Row r of ``local_coordinates[i]`` is node ``patches[i][r]`` in patch i's frame.
    edges : ndarray, shape (m, 2)
    directions : ndarray, shape (m, d)
        Lines signed along ``t_i - t_j``.

    Returns
    -------
    signs : ndarray, shape (P,)
        +1 or -1 per patch (+1 on a tie).
    agreement : ndarray, shape (P,)
        Share of each patch's lines that agree with its solution times its sign (1 for exact
        signed lines; NaN for a patch without a line of non-zero baseline).
    """
    signs = np.ones(len(patches))
    agreement = np.full(len(patches), np.nan)
    for i, (patch, coordinates) in enumerate(zip(patches, local_coordinates)):
        inside = induced_edge_mask(edges, patch)
        local = np.searchsorted(patch, edges[inside])
        baselines = coordinates[local[:, 0]] - coordinates[local[:, 1]]
        votes = np.sign(np.einsum("ij,ij->i", baselines, directions[inside]))
        votes = votes[votes != 0]
        if votes.size == 0:
            continue
        signs[i] = -1.0 if votes.sum() < 0 else 1.0
        agreement[i] = float(np.mean(votes == signs[i]))
    return signs, agreement
