"""Frame centres of multi-camera rigs from the lines: the SDR (2.6) with the rig's known sensor
offsets, in metres of the rig's calibration.

Problem. Image i of frame f stands at t_i = c_f + d_i, with d_i = R_f^T o_s its sensor's
offset in world coordinates (:mod:`colmap_sdr.core.rigs`; known once the rotations are). A
line gamma_ij between images i (frame f) and j (frame g != f) asks t_i - t_j to lie along it:

    Q_ij (c_f - c_g + delta_ij) = 0,    Q_ij = I - gamma_ij gamma_ij^T,  delta_ij = d_i - d_j,

an affine constraint on the frame centres. The estimate is

    min_c  sum_ij w_ij |Q_ij (c_f - c_g + delta_ij)|^2,

with w_ij = omega_ij / (sigma^2 b_ij^2) as in :mod:`.with_priors` (the squared angle of the
line in units of ``line_stddev_deg``; b_ij the current baseline |t_i - t_j|, omega Cauchy
weights of the IRLS). Lines within one frame are constants (the calibration's own baseline)
and are left out.

The relaxation. Lift c to X = [c; 1][c; 1]^T, as the position priors lift t: the cost is
<C, X> with C = [[L_w, b], [b^T, e]], L_w the weighted L of (2.4) on the frames, b the
frames' sums of +-w_ij Q_ij delta_ij and e = sum_ij w_ij |Q_ij delta_ij|^2, and the SDR is

    min <C, X>  subject to  X >= 0 (PSD),  X_{3F+1, 3F+1} = 1,  X_aa = 0,

with X_aa the 3 x 3 diagonal block of one frame a, held at the origin (the translation the
lines leave free; PSD makes its rows and columns zero too). Position priors p_k on images k
(of frame f(k), offset d_k; :class:`FramePriors`) add sum_k (c_f(k) + d_k - p_k)^T W_k (...)
to the cost, as in :mod:`.with_priors`: W_k on C's diagonal blocks, W_k (p_k - d_k) in b; they
fix the translation, and no frame is held.

The offsets fix the scale that (2.6) fixes by Tr(L_ij G) >= 1: shrinking the frames' centres
together leaves the residuals Q_ij delta_ij, which the lines between different sensors of two
frames measure; so that constraint goes, and the output is metric. C is PSD, and as for the
priors the relaxation is tight (X minus the lift of its last column is PSD with zero last row,
and zero anchor rows; on that subspace C is definite once the centres are determined): its
minimiser has rank one and is the solution of the sparse system L_w c = -b with c_a = 0, which
is solved instead of the SDP (``tests/test_rigs.py`` checks the two against Clarabel). The
solution is then moved so that frame a sits at its start. It is determined when the frame
graph of the lines is parallel rigid and some line joins different sensors at an angle to
their frames' baseline (a rig of one sensor, or pairs of the reference sensor only, leaves the
scale free: the system is then singular).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..core.graph import connected_components
from ..core.linalg import solve_nonsingular
from ..core.options import Options, check_bool, check_number, check_positive
from ..core.status import Status
from .with_priors import (LINE_CAUCHY_SCALE, STOP_CHANGE, add_prior_entries,
                          line_matrix_entries)

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class RigLocationOptions(Options):
    """The frame solve of rigs with known sensor offsets (``[mapper.rigs]``)."""

    # Solve the frames of rigs as frames, metric from the calibration (False: each image is
    # located on its own, as without rigs, and the model is not metric).
    use_rigs: bool = True
    # The lines' angular standard deviation (the unit of the squared-angle cost).
    line_stddev_deg: float = 1.0
    max_iterations: int = 50
    robust: bool = True

    def __post_init__(self) -> None:
        check_bool(self, "use_rigs", "robust")
        check_positive(self, "line_stddev_deg")
        check_number(self, "max_iterations", integer=True, low=1)


@dataclass(frozen=True)
class FramePriors:
    """Position priors on frames: per prior, its image's frame, p_k - d_k (the prior
    position less the image's offset, in the lines' frame) and its weight W_k (3, 3)."""

    frames: np.ndarray  # (k,) int64
    targets: np.ndarray  # (k, 3)
    weights: np.ndarray  # (k, 3, 3)


@dataclass
class RigLocationResult:
    """Frame centres (num_frames, 3), NaN for frames outside the anchor's part of the line
    graph; the line residuals (degrees) of the last solve, NaN for lines within a frame."""

    centres: np.ndarray
    status: Status
    residuals_deg: np.ndarray
    iterations: int
    message: str = ""


def _system(num_frames: int, pairs: np.ndarray, directions: np.ndarray, offsets: np.ndarray,
            weights: np.ndarray, priors: FramePriors | None = None
            ) -> tuple[sp.csc_matrix, np.ndarray]:
    """L_w (+ W) and -b of L_w c = -b (module docstring), c flattened frame-major (3F,)."""
    rows, cols, vals, blocks = line_matrix_entries(pairs, directions, weights)
    rhs = np.zeros((num_frames, 3))
    if priors is not None:
        add_prior_entries(rows, cols, vals, priors.frames, priors.weights)
        np.add.at(rhs, priors.frames, np.einsum("kab,kb->ka", priors.weights, priors.targets))
    dim = 3 * num_frames
    matrix = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(dim, dim))
    pulled = np.einsum("mab,mb->ma", blocks, offsets)
    np.add.at(rhs, pairs[:, 0], -pulled)
    np.add.at(rhs, pairs[:, 1], pulled)
    return matrix, rhs.reshape(-1)


def _solve_anchored(matrix: sp.csc_matrix, rhs: np.ndarray, free: np.ndarray,
                    anchor: np.ndarray) -> np.ndarray | None:
    """The free coordinates of A x = r with the others held at ``anchor`` (3F,)."""
    held = ~free
    reduced = matrix[free][:, free].tocsc()
    moved = rhs[free] - matrix[free][:, held] @ anchor[held]
    return solve_nonsingular(reduced, moved)


def _angles_deg(pairs: np.ndarray, directions: np.ndarray, offsets: np.ndarray,
                centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each line's angle (degrees, sign ignored) to t_i - t_j, and |t_i - t_j|."""
    d = centres[pairs[:, 0]] - centres[pairs[:, 1]] + offsets
    norms = np.maximum(np.linalg.norm(d, axis=1), 1e-300)
    cos = np.abs(np.einsum("ma,ma->m", d, directions)) / norms
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))), norms


def _irls(num_frames: int, pairs: np.ndarray, directions: np.ndarray, offsets: np.ndarray,
          baselines: np.ndarray, free: np.ndarray, held: np.ndarray, inside: np.ndarray,
          options: RigLocationOptions, priors: FramePriors | None
          ) -> tuple[np.ndarray, np.ndarray, int, bool] | None:
    """The IRLS of the frame solve from the first ``baselines``: the centres, the lines'
    angles (degrees), the solves and whether they settled; None when L_w is singular."""
    sigma = math.radians(options.line_stddev_deg)
    omega = np.ones(pairs.shape[0])
    current = None
    for iterations in range(1, options.max_iterations + 1):
        floor = max(float(np.median(baselines)) * 1e-2, 1e-9)
        weights = omega / (sigma ** 2 * np.maximum(baselines, floor) ** 2)
        matrix, rhs = _system(num_frames, pairs, directions, offsets, weights, priors)
        solved = _solve_anchored(matrix, rhs, free, held.reshape(-1))
        if solved is None:
            return None
        new = held.copy().reshape(-1)
        new[free] = solved
        new = new.reshape(num_frames, 3)
        change = (np.inf if current is None else np.abs(new - current)[inside].max()
                  / max(np.abs(new[inside]).max(), 1e-300))
        current = new
        angles, baselines = _angles_deg(pairs, directions, offsets, current)
        if options.robust:
            omega = 1.0 / (1.0 + (np.radians(angles) / sigma) ** 2 / LINE_CAUCHY_SCALE)
        if change < STOP_CHANGE and iterations > 1:
            return current, angles, iterations, True
    return current, angles, iterations, False


def locate_frames(num_frames: int, pairs: np.ndarray, directions: np.ndarray,
                  offsets: np.ndarray, options: RigLocationOptions, *,
                  start: np.ndarray | None = None,
                  priors: FramePriors | None = None) -> RigLocationResult:
    """Metric frame centres from the lines between frames (module docstring).

    Parameters
    ----------
    num_frames : int
    pairs : ndarray, shape (m, 2)
        The frames (f, g) of each line's images i and j, f != g.
    directions : ndarray, shape (m, 3)
        Unit lines along t_i - t_j (either sign).
    offsets : ndarray, shape (m, 3)
        delta_ij = d_i - d_j, the images' sensor offsets in world coordinates.
    start : ndarray, optional
        Frame centres (num_frames, 3) in metres to take the first baselines from, and the
        anchor frame's centre; without, the first solve weighs every line alike and the anchor
        is at the origin.
    priors : FramePriors, optional
        Position priors of the frames (module docstring), in the lines' frame: they fix the
        translation, so no frame is held.

    Returns
    -------
    RigLocationResult
        SOLVED; MAX_ITERATIONS when the IRLS had not settled; NUMERICAL_ERROR (centres NaN)
        when the lines leave the frames' centres undetermined (module docstring).
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    offsets = np.asarray(offsets, dtype=np.float64).reshape(-1, 3)
    centres = np.full((num_frames, 3), np.nan)
    if not pairs.shape[0]:
        return RigLocationResult(centres, Status.NUMERICAL_ERROR, np.zeros(0), 0,
                                 "no line joins two frames")
    # The anchor's part of the frame graph (the frame with the most lines).
    _, labels = connected_components(num_frames, pairs)
    anchor = int(np.argmax(np.bincount(pairs.ravel(), minlength=num_frames)))
    inside = labels == labels[anchor]
    used = inside[pairs[:, 0]]
    pairs_in, directions_in, offsets_in = pairs[used], directions[used], offsets[used]
    held = np.zeros((num_frames, 3))
    if start is not None and np.all(np.isfinite(start[anchor])):
        held[anchor] = start[anchor]
    free = np.repeat(inside, 3)
    if priors is None:
        free[3 * anchor:3 * anchor + 3] = False
    else:
        keep = inside[priors.frames]
        priors = FramePriors(priors.frames[keep], priors.targets[keep], priors.weights[keep])
    if start is not None and np.all(np.isfinite(start[inside])):
        _, baselines = _angles_deg(pairs_in, directions_in, offsets_in, start)
    else:
        baselines = np.ones(pairs_in.shape[0])
    solved = _irls(num_frames, pairs_in, directions_in, offsets_in, baselines, free, held,
                   inside, options, priors)
    if solved is None:
        message = ("the lines leave the frames' centres undetermined (no line between "
                   "different sensors fixes the scale, or the frame graph is not rigid)")
        logger.warning("rig frame locations: %s", message)
        return RigLocationResult(centres, Status.NUMERICAL_ERROR,
                                 np.full(pairs.shape[0], np.nan), 0, message)
    current, angles, iterations, settled = solved
    centres[inside] = current[inside]
    residuals = np.full(pairs.shape[0], np.nan)
    residuals[used] = angles
    status = Status.SOLVED if settled else Status.MAX_ITERATIONS
    logger.info("rig frame locations: %d of %d frames, %d lines, median line residual %.3f "
                "deg after %d iteration(s): %s", int(inside.sum()), num_frames,
                pairs_in.shape[0], float(np.median(angles)), iterations, status.value)
    return RigLocationResult(centres, status, residuals, iterations)
