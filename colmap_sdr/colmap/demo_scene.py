"""The demo scene: a small synthetic scene rendered to images by pycolmap, with its truth."""

from __future__ import annotations

import numbers
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pycolmap

# Measured: 35-50 ms and 190 kB of PNG per image, so the largest demo renders in under a minute
# into 190 MB; its exhaustive matching (half a million pairs) already takes hours. The module
# imports pycolmap only where it renders: the CLI's parser reads this bound.
MAX_NUM_IMAGES = 1000


def check_num_images(num_images: object, name: str = "num_images") -> int:
    """``num_images`` if the demo scene can have that many cameras (4 to :data:`MAX_NUM_IMAGES`:
    three views of the scene keep too few well-triangulated points for a model of three).

    Raises
    ------
    ValueError
        Not an integer in that range; the message names the value as ``name``.
    """
    if (not isinstance(num_images, numbers.Integral) or isinstance(num_images, bool)
            or not 4 <= num_images <= MAX_NUM_IMAGES):
        raise ValueError(f"{name}={num_images!r} but the demo scene takes 4 to "
                         f"{MAX_NUM_IMAGES} images")
    return int(num_images)


def synthesize_scene(image_path: str | Path, *, num_images: int = 10, random_seed: int = 0
                     ) -> pycolmap.Reconstruction:
    """Render a small synthetic scene into ``image_path`` (pycolmap's synthetic images).

    The cameras look at a random point cloud whose points are drawn as textured blobs, so SIFT
    finds and matches them; the returned reconstruction is the ground truth (image names match
    the files). The rendering runs in a child process (:mod:`.child`), where Ctrl-C and SIGTERM
    stop it at once rather than when pycolmap's call returns.

    Parameters
    ----------
    image_path : str or Path
        Folder to write the PNG images into (created).
    num_images : int
        Cameras of the scene, 3 to :data:`MAX_NUM_IMAGES`.
    random_seed : int

    Returns
    -------
    pycolmap.Reconstruction
        The true cameras, poses and points.

    Raises
    ------
    ValueError
        ``num_images`` out of range.
    """
    from .child import run_in_child

    num_images = check_num_images(num_images)
    folder = Path(image_path)
    folder.mkdir(parents=True, exist_ok=True)
    return run_in_child(_render, folder, num_images, int(random_seed),
                        what="the demo scene's rendering")


def _render(folder: Path, num_images: int, random_seed: int) -> pycolmap.Reconstruction:
    """pycolmap's synthetic scene and images (run in a child process: colmap.child)."""
    import pycolmap

    pycolmap.set_random_seed(random_seed)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = num_images
    # Measured: 300 blobs in 800 x 600 images give 50-100 verified inliers per pair; denser
    # blobs overlap and smaller images lose features, both leaving pairs below 30 inliers.
    options.num_points3D = 300
    options.camera_width, options.camera_height = 800, 600
    # SIMPLE_RADIAL (f, cx, cy, k) without distortion, f = 1.25 * width as pycolmap's default.
    options.camera_params = [1000.0, 400.0, 300.0, 0.0]
    truth = pycolmap.synthesize_dataset(options)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), truth, folder)
    return truth
