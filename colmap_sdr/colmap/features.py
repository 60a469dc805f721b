"""Images to a COLMAP database (seed Table 1, steps 1 and 2): pycolmap's SIFT extraction,
matching (exhaustive, sequential or vocabulary tree) and two-view verification with relative poses.

Re-running on a database reuses the features it holds; only images new to it are extracted, and
pycolmap skips the pairs it has matched already. What changed since the database was built
(settings, image content) is applied first (:mod:`colmap_sdr.colmap.provenance`).

Same input, same database: with a ``random_seed`` (default 0) each RANSAC of the verification
is seeded, whatever thread runs it, and new images are numbered in name order (the extraction
threads number them as they finish; pair directions and the mapper's node order follow the ids).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from ..core.options import (Options, check_bool, check_choice, check_number, check_positive,
                            check_random_seed)
from ..errors import ReconstructionError
from .child import run_in_child
from .numbering import number_in_name_order
from .images import IMAGE_SUFFIXES, ImageListing, check_image_count, image_size_px, list_images
from .output import active_log_base
from .provenance import apply_changes, plan_changes, write_record
from .vocab_tree import check_vocab_tree

logger = logging.getLogger(__name__)

__all__ = [
    "IMAGE_SUFFIXES", "DatabaseSummary", "ExtractionOptions", "ImageListing", "MatchingOptions",
    "build_database", "check_image_count", "check_vocab_tree", "database_image_names",
    "list_images", "number_in_name_order",
]

MATCHERS = ("exhaustive", "sequential", "vocabtree")

DEVICES = ("auto", "cpu", "cuda")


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
    device: str = "auto"

    def __post_init__(self) -> None:
        check_bool(self, "single_camera")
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
    if any(f <= 0 for f in focal):
        raise ValueError(f"camera_params={text!r} but the focal length(s) {focal} of {model} must be positive")


@dataclass(kw_only=True)
class MatchingOptions(Options):
    """Pair selection, descriptor matching and two-view verification (pycolmap
    ``FeatureMatchingOptions``, the pairing options and ``TwoViewGeometryOptions``)."""

    # "exhaustive" (every pair), "sequential" (neighbours in file-name order, for videos) or
    # "vocabtree" (nearest neighbours by a vocabulary tree, for large collections).
    matcher: str = "exhaustive"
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
    device: str = "auto"

    def __post_init__(self) -> None:
        check_choice(self, "matcher", MATCHERS)
        if self.matcher == "vocabtree":
            if not self.vocab_tree_path:
                raise ValueError(
                    "the vocabulary-tree matcher needs a vocabulary file (--vocab_tree_path), "
                    "and none is downloaded at run time"
                )
            if not Path(self.vocab_tree_path).is_file():
                raise FileNotFoundError(f"no vocabulary tree file at {self.vocab_tree_path}")
        check_bool(self, "guided_matching")
        check_positive(self, "sequential_overlap", "vocabtree_num_images", integer=True)
        check_positive(self, "max_error_px")
        check_number(self, "min_num_inliers", low=5, integer=True)
        _check_threads_and_device(self)


def _check_threads_and_device(options: ExtractionOptions | MatchingOptions) -> None:
    check_number(options, "num_threads", low=-1, integer=True)
    if options.num_threads == 0:
        raise ValueError(f"num_threads={options.num_threads} but expected -1 (all cores) or >= 1")
    check_choice(options, "device", DEVICES)


@dataclass(frozen=True)
class DatabaseSummary:
    """What the feature stage left in the database."""

    path: Path
    num_images: int  # images in the database
    num_extracted: int  # images extracted by this run
    num_reused: int  # images whose features the database held already
    num_keypoints: int
    num_verified_pairs: int
    extraction_s: float
    matching_s: float


def _device(name: str) -> pycolmap.Device:
    return getattr(pycolmap.Device, name)


def build_database(
    image_path: str | Path,
    database_path: str | Path,
    extraction: ExtractionOptions | None = None,
    matching: MatchingOptions | None = None,
    *,
    min_num_images: int = 3,
    image_names: tuple[str, ...] | None = None,
    random_seed: int = 0,
) -> DatabaseSummary:
    """Extract, match and verify the images into a COLMAP database (created or extended).

    Images the database holds already keep their features and pairs it has matched already are
    skipped, unless the settings or the image changed since (then they are extracted or matched
    again: :mod:`colmap_sdr.colmap.provenance`). Verification stores each pair's relative pose
    ``cam2_from_cam1``.

    Parameters
    ----------
    image_path : str or Path
        The image folder.
    database_path : str or Path
        The database to write.
    extraction : ExtractionOptions, optional
    matching : MatchingOptions, optional
    min_num_images : int
        The least number of images the mapper needs (at least 3).
    image_names : tuple of str, optional
        Images to use, relative to ``image_path``; default every readable image there.
    random_seed : int
        Seed of the verification's RANSAC; new images are then numbered in name order, so two
        runs write the same database. -1: unseeded, ids in the order extraction finished.

    Returns
    -------
    DatabaseSummary

    Raises
    ------
    ReconstructionError
        Fewer images than the mapper needs, the database holds images not among
        ``image_names`` or holds images but no record of how it was built, pycolmap stopped
        (a crash in C++), or no pair passed the verification.
    ValueError
        A vocabulary tree this pycolmap cannot read.
    """
    extraction = extraction or ExtractionOptions()
    matching = matching or MatchingOptions()
    check_random_seed(random_seed)
    database_path = Path(database_path)
    existing = database_image_names(database_path)
    if image_names is None:
        image_names = list_images(image_path, known=frozenset(existing)).names
    min_images = check_image_count(len(image_names), image_path, min_num_images)
    stale = sorted(set(database_image_names(database_path, extracted_only=False)) - set(image_names))
    if stale:
        raise ReconstructionError(
            f"{database_path} holds {len(stale)} images not in {image_path} (e.g. {stale[0]}); "
            "delete it or choose another output folder"
        )
    if matching.matcher == "vocabtree":
        check_vocab_tree(matching.vocab_tree_path)
    # Everything is checked; only now may stale rows go (colmap.provenance).
    changes, record = plan_changes(database_path, Path(image_path), list(image_names),
                                   extraction, matching, random_seed)
    apply_changes(database_path, changes)
    write_record(database_path, record)
    if changes.any:
        existing = database_image_names(database_path)
    new_names = [name for name in image_names if name not in existing]
    start = time.perf_counter()
    if new_names:
        logger.info("extracting SIFT features of %d images ...", len(new_names))
        run_in_child(_extract, image_path, database_path, new_names, extraction, existing,
                     what="feature extraction", log_base=active_log_base())
        if random_seed >= 0:
            number_in_name_order(database_path, new_names)
    extraction_s = time.perf_counter() - start
    if new_names:
        _check_extracted(image_path, database_path, new_names, extraction)
    logger.info("extraction of %d new images (%d reused) ... done in %.1f s",
                len(new_names), len(image_names) - len(new_names), extraction_s)
    start = time.perf_counter()
    logger.info("matching (%s) ...", matching.matcher)
    run_in_child(_match, database_path, matching, random_seed,
                 what=f"matching ({matching.matcher})", log_base=active_log_base())
    matching_s = time.perf_counter() - start
    with pycolmap.Database.open(database_path) as database:
        summary = DatabaseSummary(
            path=database_path,
            num_images=database.num_images(),
            num_extracted=database.num_images() - len(existing),
            num_reused=len(existing),
            num_keypoints=database.num_keypoints(),
            num_verified_pairs=_num_verified_pairs(database),
            extraction_s=extraction_s,
            matching_s=matching_s,
        )
    logger.info(
        "matching (%s): %d verified pairs ... done in %.1f s",
        matching.matcher, summary.num_verified_pairs, matching_s,
    )
    if summary.num_images < min_images:
        raise ReconstructionError(
            f"only {summary.num_images} of {len(image_names)} images gave features; at least "
            f"{min_images} are needed"
        )
    if summary.num_verified_pairs == 0:
        raise ReconstructionError(
            f"no pair of the {summary.num_images} images passed geometric verification with "
            f"{matching.min_num_inliers} inliers; the images may not overlap"
        )
    return summary


def _check_extracted(image_path, database_path: Path, names: list[str],
                     extraction: ExtractionOptions) -> None:
    """Say which of ``names`` pycolmap left out, and why where it is known.

    pycolmap skips an image it cannot use with a line in its log only; with one camera for all
    images (``single_camera``) that is every image whose size differs from the camera's.

    Raises
    ------
    ReconstructionError
        ``single_camera`` with images of another size than the shared camera.
    """
    held = database_image_names(database_path)
    missing = [name for name in names if name not in held]
    if not missing:
        return
    if extraction.single_camera and held:
        with pycolmap.Database.open(database_path) as database:
            camera = database.read_camera(next(iter(held.values())))
        shared = (camera.width, camera.height)
        sizes = {name: image_size_px(Path(image_path) / name) for name in missing}
        other = [name for name in missing if sizes[name] != shared]
        if other:
            width, height = sizes[other[0]]
            raise ReconstructionError(
                f"--single_camera needs images of one size, but {len(other)} of the images "
                f"(e.g. {other[0]}, {width} x {height} px) differ from the shared camera's "
                f"{shared[0]} x {shared[1]} px; drop --single_camera or remove those images"
            )
    where = "pycolmap.log in the output folder" if active_log_base() else "pycolmap's log"
    logger.warning("pycolmap extracted no features from %d of %d images (e.g. %s); %s says why",
                   len(missing), len(names), missing[0], where)


def _num_verified_pairs(database: pycolmap.Database) -> int:
    """Pairs with a two-view model and inlier matches (pycolmap's num_verified_image_pairs also
    counts the rows verification wrote for failed pairs)."""
    _, geometries = database.read_two_view_geometries()
    failed = (pycolmap.TwoViewGeometryConfiguration.UNDEFINED,
              pycolmap.TwoViewGeometryConfiguration.DEGENERATE)
    return sum(1 for g in geometries if g.config not in failed and len(g.inlier_matches) > 0)


def database_image_names(database_path: Path, *, extracted_only: bool = True) -> dict[str, int]:
    """Image name -> camera id of the images in an existing database (empty when none).

    ``extracted_only``: only images with keypoints and descriptors (one without was interrupted
    mid-extraction and is extracted again).
    """
    if not database_path.exists():
        return {}
    with pycolmap.Database.open(database_path) as database:
        return {
            image.name: image.camera_id
            for image in database.read_all_images()
            if not extracted_only or (database.exists_keypoints(image.image_id)
                                      and database.exists_descriptors(image.image_id))
        }


def _extract(image_path, database_path: Path, names: list[str], options: ExtractionOptions,
             existing: dict[str, int]) -> None:
    """pycolmap's extraction of ``names`` (run in a child process: colmap.child)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.model_name
    reader.camera_params = options.camera_params
    if options.single_camera and len(set(existing.values())) == 1:
        # New images join the camera of the images extracted before.
        reader.existing_camera_id = next(iter(existing.values()))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size_px
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    mode = pycolmap.CameraMode.SINGLE if options.single_camera else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(
        database_path, image_path, image_names=names, camera_mode=mode,
        reader_options=reader, extraction_options=extraction, device=_device(options.device),
    )


def _match(database_path: Path, options: MatchingOptions, random_seed: int) -> None:
    """pycolmap's matching and verification (run in a child process: colmap.child)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    matching.guided_matching = options.guided_matching
    verification = pycolmap.TwoViewGeometryOptions()
    # The mapper reads cam2_from_cam1 of each verified pair (colmap_sdr.database).
    verification.compute_relative_pose = True
    verification.min_num_inliers = options.min_num_inliers
    verification.ransac.max_error = options.max_error_px
    # Each RANSAC estimate reseeds its thread's generator from this (-1: from the OS).
    verification.ransac.random_seed = random_seed
    common = dict(matching_options=matching, verification_options=verification,
                  device=_device(options.device))
    if options.matcher == "exhaustive":
        pycolmap.match_exhaustive(database_path, **common)
    elif options.matcher == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = options.sequential_overlap
        pycolmap.match_sequential(database_path, pairing_options=pairing, **common)
    else:
        pairing = pycolmap.VocabTreePairingOptions()
        pairing.vocab_tree_path = options.vocab_tree_path
        pairing.num_images = options.vocabtree_num_images
        pycolmap.match_vocabtree(database_path, pairing_options=pairing, **common)
