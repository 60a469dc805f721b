"""Ground-truth cameras of the real benchmark sets (Strecha, Middlebury), as numpy arrays.

Each loader returns ``{image name: (R, t)}`` with COLMAP's ``cam_from_world`` convention:
a world point ``X`` maps to ``R @ X + t`` in the camera frame, so the camera centre is
``-R.T @ t``. The formats are described in ``shared/datasets/README.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.so3 import project_to_so3

Pose = tuple[np.ndarray, np.ndarray]


def load_strecha_ground_truth(scene_dir: str | Path) -> dict[str, Pose]:
    """Ground-truth ``cam_from_world`` poses of a Strecha scene (fountain-P11, Herz-Jesus-P25).

    Parameters
    ----------
    scene_dir : str or Path
        Scene folder holding ``gt_dense_cameras/<name>.camera``, one file per image
        (K, three distortion zeros, camera-to-world R, centre C, width, height).

    Returns
    -------
    dict
        Image name (e.g. ``"0000.jpg"``) to ``(R, t)`` with ``R = R_c2w^T`` and ``t = -R C``.

    Raises
    ------
    FileNotFoundError
        No ``gt_dense_cameras`` folder or no camera file in it.
    ValueError
        A camera file does not hold 26 numbers.
    """
    folder = Path(scene_dir) / "gt_dense_cameras"
    files = sorted(folder.glob("*.camera")) if folder.is_dir() else []
    if not files:
        raise FileNotFoundError(f"no ground-truth camera files in {folder}")
    poses: dict[str, Pose] = {}
    for path in files:
        values = np.array(path.read_text().split(), dtype=np.float64)
        if values.size != 26:
            raise ValueError(f"{path} holds {values.size} numbers but expected 26")
        world_from_cam = values[12:21].reshape(3, 3)
        centre = values[21:24]
        rotation = project_to_so3(world_from_cam.T)  # the files print six digits
        poses[path.name[: -len(".camera")]] = (rotation, -rotation @ centre)
    return poses


def load_middlebury_ground_truth(par_path: str | Path) -> dict[str, Pose]:
    """Ground-truth ``cam_from_world`` poses of a Middlebury set from its ``*_par.txt`` file.

    Parameters
    ----------
    par_path : str or Path
        The parameter file (e.g. ``templeSparseRing/templeSR_par.txt``): the image count, then
        per image ``name`` and 21 numbers (K, R, t row-major with ``P = K [R | t]``).

    Returns
    -------
    dict
        Image name to ``(R, t)``, already world-to-camera.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    ValueError
        A line does not hold a name and 21 numbers, or the count disagrees.
    """
    path = Path(par_path)
    if not path.is_file():
        raise FileNotFoundError(f"no Middlebury parameter file at {path}")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a text file, so no Middlebury parameter file") from None
    lines = [line.split() for line in text.splitlines() if line.strip()]
    if not lines or len(lines[0]) != 1 or not lines[0][0].isdigit():
        raise ValueError(f"{path} does not start with the image count")
    count = int(lines[0][0])
    if len(lines) - 1 != count:
        raise ValueError(f"{path} announces {count} images but lists {len(lines) - 1}")
    poses: dict[str, Pose] = {}
    for fields in lines[1:]:
        if len(fields) != 22:
            raise ValueError(f"{path}: line for {fields[0]} holds {len(fields) - 1} numbers, not 21")
        try:
            values = np.array(fields[1:], dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}: the line for {fields[0]} holds something other than "
                             "numbers") from None
        rotation = values[9:18].reshape(3, 3)
        orthonormal = np.abs(rotation @ rotation.T - np.eye(3)).max() <= 1e-3
        if not (np.all(np.isfinite(values)) and orthonormal):
            raise ValueError(f"{path}: the line for {fields[0]} holds no rotation and "
                             "translation (non-finite numbers, or R not orthonormal)")
        # The nearest rotation: the file prints six digits.
        poses[fields[0]] = (project_to_so3(rotation), values[18:21].copy())
    return poses
