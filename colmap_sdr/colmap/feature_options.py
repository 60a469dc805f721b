"""The options of the feature stage (:mod:`.features`): how images are read and their SIFT
features extracted (:class:`ExtractionOptions`), and how pairs are chosen, matched and verified
(:class:`MatchingOptions`), each checked when made.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pycolmap

from ..core.options import Options, check_bool, check_number, check_positive

__all__ = ["DEVICES", "MATCHERS", "ExtractionOptions", "MatchingOptions"]

Matcher = Literal["exhaustive", "sequential", "vocabtree"]
MATCHERS: tuple[str, ...] = typing.get_args(Matcher)

Device = Literal["auto", "cpu", "cuda"]
DEVICES: tuple[str, ...] = typing.get_args(Device)


@dataclass(kw_only=True)
class ExtractionOptions(Options):
    """Image reading and SIFT extraction (pycolmap ``ImageReaderOptions`` and
    ``FeatureExtractionOptions``; names as COLMAP's flags)."""

    # COLMAP camera model of the images, e.g. SIMPLE_RADIAL, PINHOLE, OPENCV; empty: SIMPLE_RADIAL,
    # except that known camera_params must name their model (their count alone fits several).
    camera_model: str = ""
    # One camera shared by all images (COLMAP's ImageReader.single_camera).
    single_camera: bool = False
    # Known intrinsics as COLMAP's comma-separated parameter list of camera_model (PINHOLE:
    # "fx,fy,cx,cy"); empty: focal length from EXIF, else 1.2 * max(width, height).
    camera_params: str = ""
    # Images larger than this are downscaled for extraction (COLMAP's default 3200).
    max_image_size_px: int = 3200
    # At most this many SIFT features per image.
    max_num_features: int = 8192
    # Worker threads; -1 uses every core.
    num_threads: int = -1
    # "auto" uses a GPU when pycolmap was built with CUDA, "cpu" never does.
    device: Device = "auto"
    # A multi-camera rig configuration in COLMAP's rig_configurator JSON format (image
    # prefixes per sensor, optional known poses; colmap/rigs.py): the images get one camera
    # per folder (ImageReader.single_camera_per_folder), and the rigs and frames are written
    # into the database before matching. Empty: no rigs.
    rig_config_path: str = ""

    @property
    def camera_per_folder(self) -> bool:
        """One camera per folder of images (a rig configuration's sensors)."""
        return bool(self.rig_config_path)

    def __post_init__(self) -> None:
        check_bool(self, "single_camera")
        if not isinstance(self.rig_config_path, str):
            raise TypeError(f"rig_config_path={self.rig_config_path!r} but expected a path")
        if self.rig_config_path and self.single_camera:
            raise ValueError("single_camera=True and a rig_config_path: a rig's sensors are "
                             "one camera per folder; drop single_camera")
        models = set(pycolmap.CameraModelId.__members__) - {"INVALID"}
        if not isinstance(self.camera_model, str) or (self.camera_model and self.camera_model not in models):
            raise ValueError(f"camera_model={self.camera_model!r} is not a COLMAP camera model")
        if self.camera_params:
            _check_camera_params(self.camera_params, self.camera_model)
        check_positive(self, "max_image_size_px", "max_num_features", integer=True)
        _check_threads_and_device(self)


    @property
    def model_name(self) -> str:
        """The COLMAP camera model used: ``camera_model``, SIMPLE_RADIAL when empty."""
        return self.camera_model or "SIMPLE_RADIAL"


# A focal length under a pixel is no camera (a field of view of nearly 180 degrees across
# every pixel): its rays would overflow the two-view geometry (1e-300 px: NaN rotations).
MIN_FOCAL_LENGTH_PX = 1.0


def _camera_probe(model: str) -> pycolmap.Camera:
    return pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1)


def _check_camera_params(text: str, model: str) -> None:
    """Refuse known intrinsics that do not fit ``model``: a count another model takes, values
    that are not numbers or not finite, focal lengths that are not positive."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(f"camera_params={text!r} but expected comma-separated numbers") from None
    if not model:
        fitting = [f"{m} ({_camera_probe(m).params_info})" for m in sorted(pycolmap.CameraModelId.__members__)
                   if m != "INVALID" and len(_camera_probe(m).params) == len(values)]
        raise ValueError(
            f"camera_params={text!r} needs its camera_model (--camera_model): {len(values)} numbers "
            f"fit {', '.join(fitting) or 'no COLMAP camera model'}"
        )
    probe = _camera_probe(model)
    if len(values) != len(probe.params):
        raise ValueError(
            f"camera_params={text!r} but {model} takes {len(probe.params)} comma-separated "
            f"numbers ({probe.params_info})"
        )
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"camera_params={text!r} holds a value that is not finite")
    focal = [values[i] for i in probe.focal_length_idxs()]
    if any(f < MIN_FOCAL_LENGTH_PX for f in focal):
        raise ValueError(f"camera_params={text!r} but the focal length(s) {focal} of {model} "
                         f"must be at least {MIN_FOCAL_LENGTH_PX:g} px")


@dataclass(kw_only=True)
class MatchingOptions(Options):
    """Pair selection, descriptor matching and two-view verification (pycolmap
    ``FeatureMatchingOptions``, the pairing options and ``TwoViewGeometryOptions``)."""

    # "exhaustive" (every pair), "sequential" (neighbours in file-name order, for videos) or
    # "vocabtree" (nearest neighbours by a vocabulary tree, for large collections).
    matcher: Matcher = "exhaustive"
    # Vocabulary tree file for matcher="vocabtree"; never downloaded at run time.
    vocab_tree_path: str = ""
    # Sequential matcher: each image is matched with this many successors.
    sequential_overlap: int = 10
    # Vocabulary-tree matcher: candidate images retrieved per image.
    vocabtree_num_images: int = 100
    # Re-match each verified pair guided by its epipolar geometry (COLMAP's guided_matching):
    # more inliers on weakly textured scenes for about twice the matching time.
    guided_matching: bool = False
    # A pair is verified with at least this many inlier matches (COLMAP's default 15).
    min_num_inliers: int = 15
    # RANSAC threshold on the epipolar error, in pixels (COLMAP's default 4).
    max_error_px: float = 4.0
    # Worker threads; -1 uses every core.
    num_threads: int = -1
    # "auto" uses a GPU when pycolmap was built with CUDA, "cpu" never does.
    device: Device = "auto"

    def __post_init__(self) -> None:
        if self.matcher == "vocabtree":
            if not self.vocab_tree_path:
                raise ValueError(
                    "the vocabulary-tree matcher needs a vocabulary file (--vocab_tree_path), "
                    "and none is downloaded at run time"
                )
            if not Path(self.vocab_tree_path).is_file():
                raise FileNotFoundError(f"no vocabulary tree file at {self.vocab_tree_path}")
        elif self.vocab_tree_path:
            # Another matcher would ignore it, a typo in its path included.
            raise ValueError(
                f"--vocab_tree_path is read only by --matcher vocabtree, and the matcher is "
                f"{self.matcher}; add --matcher vocabtree or leave the tree out"
            )
        check_bool(self, "guided_matching")
        check_positive(self, "sequential_overlap", "vocabtree_num_images", integer=True)
        check_positive(self, "max_error_px")
        check_number(self, "min_num_inliers", low=5, integer=True)
        _check_threads_and_device(self)


def _check_threads_and_device(options: ExtractionOptions | MatchingOptions) -> None:
    check_number(options, "num_threads", low=-1, integer=True)
    if options.num_threads == 0:
        raise ValueError(f"num_threads={options.num_threads} but expected -1 (all cores) or >= 1")
