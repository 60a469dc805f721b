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
import os
import time
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from ..core.options import check_random_seed
from ..errors import ReconstructionError
from .child import run_in_child
from .feature_options import ExtractionOptions, MatchingOptions
from .numbering import number_in_name_order
from .images import IMAGE_SUFFIXES, ImageListing, check_image_count, image_size_px, list_images
from .output import active_log_base
from .provenance import (apply_changes, plan_changes, read_only_connection, unchanged_images,
                         write_record)
from .rigs import apply_rig_config, check_rig_config
from .vocab_tree import check_vocab_tree

logger = logging.getLogger(__name__)

__all__ = [
    "IMAGE_SUFFIXES", "DatabaseSummary", "ExtractionOptions", "ImageListing", "MatchingOptions",
    "build_database", "check_image_count", "check_vocab_tree", "database_image_names",
    "list_images", "number_in_name_order",
]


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
        Images to use, relative to ``image_path``; default every readable image there. Images
        the database holds that are in the folder but not among them (files that no longer
        decode, say) are deleted from the database.
    random_seed : int
        Seed of the verification's RANSAC; new images are then numbered in name order, so two
        runs write the same database. -1: unseeded, ids in the order extraction finished.

    Returns
    -------
    DatabaseSummary

    Raises
    ------
    ReconstructionError
        Fewer images than the mapper needs, the database holds images that are not in the
        folder or holds images but no record of how it was built, pycolmap stopped
        (a crash in C++), or no pair passed the verification.
    ValueError
        A vocabulary tree this pycolmap cannot read.
    """
    extraction = extraction or ExtractionOptions()
    matching = matching or MatchingOptions()
    check_random_seed(random_seed)
    database_path = Path(database_path)
    existing = database_image_names(database_path)
    image_names, min_images = _checked_images(image_path, database_path, image_names, existing,
                                              min_num_images, matching)
    rig_configs = (check_rig_config(extraction.rig_config_path) if extraction.rig_config_path
                   else None)
    existing = _applied_changes(image_path, database_path, image_names, existing, extraction,
                                matching, random_seed)
    new_names = [name for name in image_names if name not in existing]
    extraction_s = _extract_new(image_path, database_path, new_names, extraction, existing,
                                random_seed)
    if rig_configs:
        # Before matching, as `colmap rig_configurator` is run: each run writes them again.
        apply_rig_config(rig_configs, database_path)
    logger.info("extraction of %d new images (%d reused) ... done in %.1f s",
                len(new_names), len(image_names) - len(new_names), extraction_s)
    summary = _match_all(database_path, matching, random_seed, len(existing), extraction_s)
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


def _checked_images(image_path: str | Path, database_path: Path,
                    image_names: tuple[str, ...] | None, existing: dict[str, int],
                    min_num_images: int, matching: MatchingOptions) -> tuple[tuple[str, ...], int]:
    """The images to use (``image_names``, default every readable image in the folder; those
    with features in the database, ``existing``, are not decoded again unless their file
    changed) and the least number the mapper needs, once the images, the database and the
    vocabulary tree are checked: nothing may be written before.

    Raises
    ------
    ReconstructionError
        Too few images, or the database holds images that are not in the folder.
    ValueError
        A vocabulary tree this pycolmap cannot read.
    """
    if image_names is None:
        known = unchanged_images(database_path, Path(image_path), existing)
        image_names = list_images(image_path, known=known).names
    min_images = check_image_count(len(image_names), image_path, min_num_images)
    # Held images still in the folder but not used (no longer readable) are deleted from the
    # database (provenance.plan_changes); those not in the folder at all mean other images.
    stale = sorted(name for name in database_image_names(database_path, extracted_only=False)
                   if name not in image_names and not os.path.lexists(Path(image_path) / name))
    if stale:
        raise ReconstructionError(
            f"{database_path} holds {len(stale)} images not in {image_path} (e.g. {stale[0]}); "
            "delete it or choose another output folder"
        )
    if matching.matcher == "vocabtree":
        check_vocab_tree(matching.vocab_tree_path)
    return image_names, min_images


def _applied_changes(image_path: str | Path, database_path: Path, image_names: tuple[str, ...],
                     existing: dict[str, int], extraction: ExtractionOptions,
                     matching: MatchingOptions, random_seed: int) -> dict[str, int]:
    """Drop what changed since the database was built (colmap.provenance) and record how it
    is built now; the images it then holds with their features (name -> camera id), which were
    ``existing`` before."""
    changes, record = plan_changes(database_path, Path(image_path), list(image_names),
                                   extraction, matching, random_seed)
    apply_changes(database_path, changes)
    write_record(database_path, record)
    if changes.any:
        existing = database_image_names(database_path)
    return existing


def _extract_new(image_path: str | Path, database_path: Path, new_names: list[str],
                 extraction: ExtractionOptions, existing: dict[str, int],
                 random_seed: int) -> float:
    """Extract the features of ``new_names`` in a child process, number them in name order
    when seeded and say which pycolmap left out; the seconds the extraction took."""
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
    return extraction_s


def _match_all(database_path: Path, matching: MatchingOptions, random_seed: int,
               num_reused: int, extraction_s: float) -> DatabaseSummary:
    """Match and verify the pairs in a child process; what the database then holds."""
    start = time.perf_counter()
    logger.info("matching (%s) ...", matching.matcher)
    run_in_child(_match, database_path, matching, random_seed,
                 what=f"matching ({matching.matcher})", log_base=active_log_base())
    matching_s = time.perf_counter() - start
    with pycolmap.Database.open(database_path) as database:
        summary = DatabaseSummary(
            path=database_path,
            num_images=database.num_images(),
            num_extracted=database.num_images() - num_reused,
            num_reused=num_reused,
            num_keypoints=database.num_keypoints(),
            num_verified_pairs=_num_verified_pairs(database),
            extraction_s=extraction_s,
            matching_s=matching_s,
        )
    logger.info(
        "matching (%s): %d verified pairs ... done in %.1f s",
        matching.matcher, summary.num_verified_pairs, matching_s,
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
    mid-extraction and is extracted again). The database is read without being changed: it is
    read before its record is checked (:func:`.provenance.read_only_connection`).
    """
    if not database_path.exists():
        return {}
    extracted = (" WHERE EXISTS (SELECT 1 FROM keypoints k WHERE k.image_id = i.image_id)"
                 " AND EXISTS (SELECT 1 FROM descriptors d WHERE d.image_id = i.image_id)")
    with read_only_connection(database_path) as connection:
        return dict(connection.execute(
            "SELECT i.name, i.camera_id FROM images i" + (extracted if extracted_only else "")))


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
    mode = (pycolmap.CameraMode.SINGLE if options.single_camera else
            pycolmap.CameraMode.PER_FOLDER if options.camera_per_folder else
            pycolmap.CameraMode.AUTO)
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
