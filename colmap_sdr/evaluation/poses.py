"""Named cameras (centres, optionally rotations) and the readers of reference cameras.

References may be a COLMAP model folder, a Strecha scene folder (``gt_dense_cameras``) or a
Middlebury ``*_par.txt`` file; see :func:`load_reference`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from .datasets import Pose, load_middlebury_ground_truth, load_strecha_ground_truth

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
