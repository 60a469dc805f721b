"""The demo scene: a small synthetic scene rendered to images by pycolmap, with its truth."""

from __future__ import annotations

from pathlib import Path

import pycolmap

def synthesize_scene(image_path: str | Path, *, num_images: int = 10, random_seed: int = 0
                     ) -> pycolmap.Reconstruction:
    """Render a small synthetic scene into ``image_path`` (pycolmap's synthetic images).

    The cameras look at a random point cloud whose points are drawn as textured blobs, so SIFT
    finds and matches them; the returned reconstruction is the ground truth (image names match
    the files).

    Parameters
    ----------
    image_path : str or Path
        Folder to write the PNG images into (created).
    num_images : int
        Cameras of the scene, at least 3.
    random_seed : int

    Returns
    -------
    pycolmap.Reconstruction
        The true cameras, poses and points.
    """
    if num_images < 3:
        raise ValueError(f"num_images={num_images} but at least 3 are needed")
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
    folder = Path(image_path)
    folder.mkdir(parents=True, exist_ok=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), truth, folder)
    return truth
