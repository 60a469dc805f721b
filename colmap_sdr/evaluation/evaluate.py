"""Evaluation of a reconstruction against reference cameras (seed section 5.3, Table 4).

The estimated camera centres are aligned to the reference centres by the least-squares
similarity transform (Umeyama's closed form, :mod:`.alignment`), then each image matched by name
gets a centre error (in the reference's units: metres for the Strecha and Middlebury ground
truth) and, where the estimate has rotations, a rotation error in degrees measured in the
aligned frame. The seed's NRMSE (5.2)
is the same residual normalised by the spread of the reference centres.

References may be a COLMAP model folder, a Strecha scene folder (``gt_dense_cameras``) or a
Middlebury ``*_par.txt`` file, read by :mod:`.poses`; :mod:`.plots` draws the result.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import pycolmap

from ..core.metrics import nrmse
from ..core.so3 import rotation_angles_deg
from .alignment import Similarity, align_similarity
# The poses and their readers live beside this module and stay importable from here; the plots
# (:mod:`.plots`) read its results and are imported from there.
from .poses import CameraPoses, load_reconstruction, load_reference

logger = logging.getLogger(__name__)

__all__ = [
    "CameraPoses",
    "EvaluationResult",
    "Similarity",
    "align_similarity",
    "evaluate_reconstruction",
    "load_reconstruction",
    "load_reference",
]

@dataclass(frozen=True)
class EvaluationResult:
    """Errors of an estimate against a reference after the similarity alignment.

    Attributes
    ----------
    image_names : tuple of str
        Reference images registered in the estimate, in the order of the error arrays.
    unregistered_names : tuple of str
        Reference images the estimate does not have.
    num_reference_images : int
        Images in the reference.
    num_estimated_images : int
        Registered images in the estimate (including ones the reference lacks).
    centre_errors_m : ndarray, shape (k,)
        ``||aligned centre - reference centre||`` per image, in the reference's units.
    rotation_errors_deg : ndarray, shape (k,), or None
        Angle of ``R_ref^T R_est R_align^T`` per image; None when the estimate has no rotations.
    nrmse : float
        NRMSE (5.2) of the aligned centres.
    similarity : Similarity
        Estimate-to-reference map.
    aligned_centres, reference_centres : ndarray, shape (k, 3)
        Matched centres in the reference frame (for plotting).
    """

    image_names: tuple[str, ...]
    unregistered_names: tuple[str, ...]
    num_reference_images: int
    num_estimated_images: int
    centre_errors_m: np.ndarray
    rotation_errors_deg: np.ndarray | None
    nrmse: float
    similarity: Similarity
    aligned_centres: np.ndarray
    reference_centres: np.ndarray

    @property
    def num_registered(self) -> int:
        """Reference images registered in the estimate."""
        return len(self.image_names)

    @property
    def median_centre_error_m(self) -> float:
        """Median centre error."""
        return float(np.median(self.centre_errors_m))

    @property
    def mean_centre_error_m(self) -> float:
        """Mean centre error."""
        return float(np.mean(self.centre_errors_m))

    @property
    def max_centre_error_m(self) -> float:
        """Max centre error."""
        return float(np.max(self.centre_errors_m))

    def _rotation_stat(self, statistic) -> float:
        if self.rotation_errors_deg is None:
            return float("nan")
        return float(statistic(self.rotation_errors_deg))

    @property
    def median_rotation_error_deg(self) -> float:
        """Median rotation error (NaN without rotations)."""
        return self._rotation_stat(np.median)

    @property
    def mean_rotation_error_deg(self) -> float:
        """Mean rotation error (NaN without rotations)."""
        return self._rotation_stat(np.mean)

    @property
    def max_rotation_error_deg(self) -> float:
        """Max rotation error (NaN without rotations)."""
        return self._rotation_stat(np.max)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary with per-image errors (NaN rotation statistics become None)."""

        def number(value: float) -> float | None:
            return None if np.isnan(value) else value

        per_image = []
        for k, name in enumerate(self.image_names):
            entry: dict[str, Any] = {"image_name": name,
                                     "centre_error_m": float(self.centre_errors_m[k])}
            if self.rotation_errors_deg is not None:
                entry["rotation_error_deg"] = float(self.rotation_errors_deg[k])
            per_image.append(entry)
        return {
            "num_registered": self.num_registered,
            "num_reference_images": self.num_reference_images,
            "num_estimated_images": self.num_estimated_images,
            "unregistered_images": list(self.unregistered_names),
            "centre_error_m": {"median": self.median_centre_error_m,
                               "mean": self.mean_centre_error_m, "max": self.max_centre_error_m},
            "rotation_error_deg": {"median": number(self.median_rotation_error_deg),
                                   "mean": number(self.mean_rotation_error_deg),
                                   "max": number(self.max_rotation_error_deg)},
            "nrmse": self.nrmse,
            "alignment": {"scale": self.similarity.scale,
                          "rotation": self.similarity.rotation.tolist(),
                          "translation": self.similarity.translation.tolist()},
            "images": per_image,
        }

    def summary(self) -> str:
        """A few lines for a terminal."""
        lines = [
            f"registered: {self.num_registered} / {self.num_reference_images} reference images"
            f" ({self.num_estimated_images} in the estimate)",
            f"centre error (m): median {self.median_centre_error_m:.6g}, "
            f"mean {self.mean_centre_error_m:.6g}, max {self.max_centre_error_m:.6g}",
        ]
        if self.rotation_errors_deg is not None:
            lines.append(
                f"rotation error (deg): median {self.median_rotation_error_deg:.4g}, "
                f"mean {self.mean_rotation_error_deg:.4g}, max {self.max_rotation_error_deg:.4g}")
        lines.append(f"NRMSE (5.2): {self.nrmse:.6g}")
        if self.unregistered_names:
            lines.append("not registered: " + ", ".join(self.unregistered_names))
        return "\n".join(lines)


PosesLike = Union[CameraPoses, pycolmap.Reconstruction, str, os.PathLike]


def _as_poses(value: PosesLike, loader) -> CameraPoses:
    if isinstance(value, CameraPoses):
        return value
    if isinstance(value, pycolmap.Reconstruction):
        return CameraPoses.from_reconstruction(value)
    if isinstance(value, (str, os.PathLike)):
        return loader(value)
    raise TypeError(f"expected CameraPoses, pycolmap.Reconstruction or a path, got {type(value).__name__}")


def _match_names(estimate: CameraPoses, reference: CameraPoses) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the images both hold, by exact name, else by file name without folders."""
    common = sorted(set(estimate.names) & set(reference.names))
    est_keys, ref_keys = list(estimate.names), list(reference.names)
    if not common:
        # A model built from a parent folder names images "images/0000.jpg"; the reference
        # names them "0000.jpg". Fall back to base names when they stay unique on both sides.
        est_base = [Path(n).name for n in estimate.names]
        ref_base = [Path(n).name for n in reference.names]
        if len(set(est_base)) == len(est_base) and len(set(ref_base)) == len(ref_base):
            est_keys, ref_keys = est_base, ref_base
            common = sorted(set(est_base) & set(ref_base))
            if common:
                logger.info("matched %d images by file name without folders", len(common))
    est_index = {name: k for k, name in enumerate(est_keys)}
    ref_index = {name: k for k, name in enumerate(ref_keys)}
    return (np.array([est_index[n] for n in common], dtype=np.int64),
            np.array([ref_index[n] for n in common], dtype=np.int64))


def evaluate_reconstruction(reconstruction: PosesLike, reference: PosesLike) -> EvaluationResult:
    """Centre and rotation errors of ``reconstruction`` against ``reference`` (seed Table 4).

    The estimated centres of the images both hold are aligned to the reference centres by the
    least-squares similarity (:func:`align_similarity`); errors are measured after it. Rotation
    errors use the alignment's rotation, so they measure the cameras in the one aligned frame.

    Parameters
    ----------
    reconstruction : CameraPoses, pycolmap.Reconstruction or path
        The estimate; a path is read as a COLMAP model folder.
    reference : CameraPoses, pycolmap.Reconstruction or path
        The reference; a path is read by :func:`load_reference`.

    Returns
    -------
    EvaluationResult

    Raises
    ------
    FileNotFoundError
        A path does not exist.
    ValueError
        Fewer than 3 images in common, or their estimated centres are collinear.
    """
    estimate = _as_poses(reconstruction, lambda p: CameraPoses.from_reconstruction(load_reconstruction(p)))
    truth = _as_poses(reference, load_reference)
    est_idx, ref_idx = _match_names(estimate, truth)
    if est_idx.size == 0:
        raise ValueError(
            f"the estimate ({len(estimate)} registered images) and the reference "
            f"({len(truth)} images) have no image names in common"
        )
    if est_idx.size < 3:
        raise ValueError(f"only {est_idx.size} images are common to the estimate and the reference "
                         "but the alignment needs at least 3")
    similarity = align_similarity(estimate.centres[est_idx], truth.centres[ref_idx])
    aligned = similarity.apply(estimate.centres[est_idx])
    reference_centres = truth.centres[ref_idx]
    rotation_errors = None
    if estimate.rotations is not None and truth.rotations is not None:
        # x_ref = s A x_est + t, so the camera rotation in the reference frame is R_est A^T.
        rotation_errors = rotation_angles_deg(estimate.rotations[est_idx] @ similarity.rotation.T,
                                              truth.rotations[ref_idx])
    matched = {truth.names[k] for k in ref_idx}
    return EvaluationResult(
        image_names=tuple(truth.names[k] for k in ref_idx),
        unregistered_names=tuple(n for n in truth.names if n not in matched),
        num_reference_images=len(truth),
        num_estimated_images=len(estimate),
        centre_errors_m=np.linalg.norm(aligned - reference_centres, axis=1),
        rotation_errors_deg=rotation_errors,
        # (5.2): the least-squares similarity already removed translation, scale and sign, so the
        # refit inside nrmse is the identity and the value is the aligned residual's ratio.
        nrmse=nrmse(aligned, reference_centres),
        similarity=similarity,
        aligned_centres=aligned,
        reference_centres=reference_centres,
    )


def ransac_centre_errors(
    reconstruction: pycolmap.Reconstruction, reference: pycolmap.Reconstruction, max_error: float
) -> np.ndarray:
    """Centre errors after a RANSAC similarity (pycolmap's ``align_reconstructions_via_proj_centers``,
    inliers within ``max_error`` of the reference centres), of the images both hold by name.

    The least-squares alignment of :func:`evaluate_reconstruction` lets a few far-off cameras
    pull the whole model away from the truth (on a 500-frame street collection one camera 69 m
    off made the median error 1.8 m of a model whose cameras are 95 % within 0.5 m); this one
    says how much of the model is right. The RANSAC is seeded (COLMAP's random generator is set
    to 0 first), and its similarity is then fitted again by least squares to its inliers,
    three times over: unseeded, it left the count within 0.1 m of one 2000-frame street model
    at 1653, 985 and 138 in four evaluations (1653 every time refitted and seeded). Empty when
    no alignment was found.
    """
    pycolmap.set_random_seed(0)
    alignment = pycolmap.align_reconstructions_via_proj_centers(reconstruction, reference, max_error)
    if alignment is None:
        return np.zeros(0)
    truth = {image.name: image.projection_center() for image in reference.images.values()
             if image.has_pose}
    posed = [image for image in reconstruction.images.values()
             if image.has_pose and image.name in truth]
    centres = np.array([image.projection_center() for image in posed]).reshape(-1, 3)
    target = np.array([truth[image.name] for image in posed]).reshape(-1, 3)
    aligned = np.array([alignment * c for c in centres]).reshape(-1, 3)
    for _ in range(3):
        inliers = np.linalg.norm(aligned - target, axis=1) < max_error
        if inliers.sum() < 3:
            break
        aligned = align_similarity(centres[inliers], target[inliers]).apply(centres)
    return np.linalg.norm(aligned - target, axis=1)
