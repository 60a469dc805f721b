"""Evaluation of a reconstruction against reference cameras (seed section 5.3, Table 4).

The estimated camera centres are aligned to the reference centres by the least-squares similarity
transform (Umeyama's closed form), then each image matched by name gets a centre error (in the
reference's units: metres for the Strecha and Middlebury ground truth) and, where the estimate
has rotations, a rotation error in degrees measured in the aligned frame. The seed's NRMSE (5.2)
is the same residual normalised by the spread of the reference centres.

References may be a COLMAP model folder, a Strecha scene folder (``gt_dense_cameras``) or a
Middlebury ``*_par.txt`` file; see :func:`load_reference`.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
import pycolmap

from .datasets import Pose, load_middlebury_ground_truth, load_strecha_ground_truth
from ..core.metrics import nrmse
from ..motion.rotations import rotation_angles_deg

logger = logging.getLogger(__name__)

# Collinear centres leave the rotation about their common line undetermined: below this ratio of
# the second to the first singular value of the centred centres the alignment is refused.
_MIN_SPREAD_RATIO = 1e-9

_MODEL_FILES = ("cameras.bin", "images.bin", "cameras.txt", "images.txt")


@dataclass(frozen=True)
class CameraPoses:
    """Named cameras: centres in world coordinates and, optionally, ``cam_from_world`` rotations.

    Attributes
    ----------
    names : tuple of str
        Image names, unique.
    centres : ndarray, shape (n, 3)
        Camera centres ``-R^T t``.
    rotations : ndarray, shape (n, 3, 3), or None
        ``cam_from_world`` rotations; None when only centres are known (e.g. the SDR's raw
        locations before bundle adjustment).
    """

    names: tuple[str, ...]
    centres: np.ndarray
    rotations: np.ndarray | None = None

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        centres = np.asarray(self.centres, dtype=np.float64)
        if centres.ndim != 2 or centres.shape != (len(names), 3):
            raise ValueError(f"{centres.shape=} but expected ({len(names)}, 3), one row per name")
        if len(set(names)) != len(names):
            raise ValueError("image names must be unique")
        if not np.all(np.isfinite(centres)):
            raise ValueError("camera centres must be finite")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "centres", centres)
        if self.rotations is not None:
            rotations = np.asarray(self.rotations, dtype=np.float64)
            if rotations.shape != (len(names), 3, 3):
                raise ValueError(f"{rotations.shape=} but expected ({len(names)}, 3, 3)")
            if not np.all(np.isfinite(rotations)):
                raise ValueError("camera rotations must be finite")
            object.__setattr__(self, "rotations", rotations)

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def from_poses(cls, poses: Mapping[str, Pose]) -> CameraPoses:
        """From ``{name: (R, t)}`` with ``cam_from_world`` rotation ``R`` and translation ``t``."""
        names = sorted(poses)
        rotations = np.array([poses[n][0] for n in names], dtype=np.float64).reshape(-1, 3, 3)
        translations = np.array([poses[n][1] for n in names], dtype=np.float64).reshape(-1, 3)
        # Centre c = -R^T t of x_cam = R x + t.
        centres = -np.einsum("kji,kj->ki", rotations, translations)
        return cls(names=tuple(names), centres=centres, rotations=rotations)

    @classmethod
    def from_centres(cls, centres: Mapping[str, np.ndarray]) -> CameraPoses:
        """From ``{name: centre}``, without rotations."""
        names = sorted(centres)
        return cls(names=tuple(names),
                   centres=np.array([centres[n] for n in names], dtype=np.float64).reshape(-1, 3))

    @classmethod
    def from_reconstruction(cls, reconstruction: pycolmap.Reconstruction) -> CameraPoses:
        """The registered images of a ``pycolmap.Reconstruction`` (unregistered ones are left out)."""
        images = sorted((image for image in reconstruction.images.values() if image.has_pose),
                        key=lambda image: image.name)
        return cls(
            names=tuple(image.name for image in images),
            centres=np.array([image.projection_center() for image in images]).reshape(-1, 3),
            rotations=np.array([image.cam_from_world().rotation.matrix()
                                for image in images]).reshape(-1, 3, 3),
        )


@dataclass(frozen=True)
class Similarity:
    """The map ``x -> scale * rotation @ x + translation`` from estimate to reference frame."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map (n, 3) points from the estimate's frame to the reference's frame."""
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


def align_similarity(source: np.ndarray, target: np.ndarray) -> Similarity:
    """Least-squares similarity from ``source`` to ``target`` points (Umeyama 1991).

    Minimises ``sum_k ||s R source_k + t - target_k||^2`` over scale ``s > 0``, rotation ``R``
    and translation ``t`` in closed form.

    Parameters
    ----------
    source, target : ndarray, shape (n, 3)
        Corresponding points, ``n >= 3``, ``source`` not all on one line.

    Returns
    -------
    Similarity

    Raises
    ------
    ValueError
        Mismatched shapes, fewer than 3 points, or collinear (or coincident) source points.

    Examples
    --------
    >>> x = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> s = align_similarity(x, 2.0 * x + 1.0)
    >>> round(s.scale, 6), np.allclose(s.translation, 1.0)
    (2.0, True)
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"{source.shape=} and {target.shape=} but expected equal (n, 3) shapes")
    if source.shape[0] < 3:
        raise ValueError(f"a similarity needs at least 3 common cameras but got {source.shape[0]}")
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    s_c, t_c = source - mu_s, target - mu_t
    spread = np.linalg.svd(s_c, compute_uv=False)
    if spread[0] == 0.0 or spread[1] < _MIN_SPREAD_RATIO * spread[0]:
        raise ValueError("the estimated camera centres are collinear, so the alignment is undetermined")
    u, d, vt = np.linalg.svd(t_c.T @ s_c)
    # The sign flip keeps R a rotation when the best orthogonal fit is a reflection.
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(u) * np.linalg.det(vt))])
    rotation = (u * signs) @ vt
    scale = float(np.sum(d * signs) / np.sum(s_c * s_c))
    return Similarity(scale=scale, rotation=rotation, translation=mu_t - scale * rotation @ mu_s)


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


def _is_model_folder(path: Path) -> bool:
    return any((path / name).is_file() for name in _MODEL_FILES)


def load_reconstruction(path: str | os.PathLike) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (binary or text), with a clear error when it is not one.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        ``path`` is not a folder holding a COLMAP model.
    """
    folder = Path(path)
    if not folder.exists():
        raise FileNotFoundError(f"no reconstruction at {folder}")
    if not folder.is_dir() or not _is_model_folder(folder):
        raise ValueError(f"{folder} is not a COLMAP model folder (cameras.bin / images.bin or .txt)")
    try:
        return pycolmap.Reconstruction(folder)
    except Exception as exc:  # pycolmap raises bare RuntimeErrors on corrupt files
        raise ValueError(f"{folder} holds a COLMAP model that cannot be read: {exc}") from exc


def load_reference(path: str | os.PathLike) -> CameraPoses:
    """Reference cameras from a COLMAP model, a Strecha scene or a Middlebury parameter file.

    Parameters
    ----------
    path : str or PathLike
        One of: a COLMAP model folder (``cameras.bin``/``images.bin`` or the text files); a
        Strecha scene folder holding ``gt_dense_cameras/`` (or that folder itself); a Middlebury
        ``*_par.txt`` file, or a folder holding exactly one.

    Returns
    -------
    CameraPoses
        Reference centres and ``cam_from_world`` rotations by image name.

    Raises
    ------
    FileNotFoundError
        ``path`` does not exist.
    ValueError
        ``path`` is none of the formats above, or its contents are malformed.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no reference at {path}")
    if path.is_file():
        if path.suffix.lower() == ".txt":
            return CameraPoses.from_poses(load_middlebury_ground_truth(path))
        raise ValueError(f"{path} is a file but not a Middlebury *_par.txt parameter file")
    if (path / "gt_dense_cameras").is_dir():
        return CameraPoses.from_poses(load_strecha_ground_truth(path))
    if path.name == "gt_dense_cameras":
        return CameraPoses.from_poses(load_strecha_ground_truth(path.parent))
    if _is_model_folder(path):
        return CameraPoses.from_reconstruction(load_reconstruction(path))
    par_files = sorted(path.glob("*_par.txt"))
    if len(par_files) == 1:
        return CameraPoses.from_poses(load_middlebury_ground_truth(par_files[0]))
    raise ValueError(
        f"{path} is not a reference: expected a COLMAP model folder, a Strecha scene folder with "
        "gt_dense_cameras/, or a Middlebury *_par.txt file"
    )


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


def top_view_axes(centres: np.ndarray) -> np.ndarray:
    """The two principal directions of ``centres`` (rows of a (2, 3) array), for a top view.

    Captures spread their cameras around or along the object far more than up and down, so the
    plane of the two largest principal axes is the ground plane seen from above.
    """
    centres = np.asarray(centres, dtype=np.float64)
    if centres.ndim != 2 or centres.shape[1] != 3 or centres.shape[0] == 0:
        raise ValueError(f"{centres.shape=} but expected (n, 3) with n >= 1")
    _, _, vt = np.linalg.svd(centres - centres.mean(axis=0), full_matrices=True)
    return vt[:2]


def plot_top_view(
    path: str | os.PathLike,
    centres: np.ndarray,
    *,
    reference_centres: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Write a PNG of camera centres seen from above, optionally against matched reference centres.

    Parameters
    ----------
    path : str or PathLike
        PNG file to write; its folder must exist.
    centres : ndarray, shape (n, 3)
        Camera centres (aligned to the reference frame when a reference is given).
    reference_centres : ndarray, shape (n, 3), optional
        Reference centres, row k matching ``centres[k]``; drawn as circles joined to the estimate.
    title : str
        Figure title.

    Returns
    -------
    Path
        ``path``.
    """
    # The object-oriented Figure API needs no GUI backend and leaves pyplot's global state alone.
    from matplotlib.figure import Figure

    centres = np.asarray(centres, dtype=np.float64)
    axes_3d = top_view_axes(centres if reference_centres is None else reference_centres)
    est_2d = centres @ axes_3d.T
    figure = Figure(figsize=(6, 6), dpi=100)
    ax = figure.add_subplot()
    if reference_centres is not None:
        reference_centres = np.asarray(reference_centres, dtype=np.float64)
        if reference_centres.shape != centres.shape:
            raise ValueError(f"{reference_centres.shape=} but expected {centres.shape} like centres")
        ref_2d = reference_centres @ axes_3d.T
        for a, b in zip(est_2d, ref_2d):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.6", linewidth=0.8)
        ax.scatter(ref_2d[:, 0], ref_2d[:, 1], facecolors="none", edgecolors="tab:green",
                   s=40, label="reference")
    ax.scatter(est_2d[:, 0], est_2d[:, 1], marker="x", color="tab:blue", s=30, label="estimate")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("first principal axis")
    ax.set_ylabel("second principal axis")
    ax.set_title(title or "camera centres, top view")
    ax.legend(loc="best")
    path = Path(path)
    figure.savefig(path)
    return path


def plot_evaluation(result: EvaluationResult, path: str | os.PathLike) -> Path:
    """Top view of the aligned estimated centres against the reference centres (PNG)."""
    return plot_top_view(
        path, result.aligned_centres, reference_centres=result.reference_centres,
        title=f"{result.num_registered}/{result.num_reference_images} registered, median centre "
              f"error {result.median_centre_error_m:.3g}",
    )
