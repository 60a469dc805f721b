"""The images of a folder that can be read: listing, a cheap decode check, the image count.

A file is an image when its ending is one COLMAP's reader decodes and OpenCV decodes it at 1/8
scale (the fast check of a corrupt file; a full decode costs 3x more on JPEGs).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..errors import ReconstructionError

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset(
    {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm", ".pnm", ".webp"}
)


@dataclass(frozen=True)
class ImageListing:
    """The images of a folder that decode, and the files skipped with why."""

    names: tuple[str, ...]  # readable images, relative POSIX paths, sorted
    skipped: tuple[tuple[str, str], ...]  # (relative path, reason) of every other file


def list_images(image_path: str | Path, *, known: frozenset[str] = frozenset()) -> ImageListing:
    """List the readable images below ``image_path`` (subfolders included).

    A file whose ending is no image format, or that does not decode, is skipped with a warning.
    Names in ``known`` (images a database already holds) are trusted without decoding them again.

    Raises
    ------
    FileNotFoundError
        The folder does not exist.
    ReconstructionError
        The folder holds no readable image.
    """
    import cv2

    folder = Path(image_path)
    if not folder.is_dir():
        raise FileNotFoundError(f"no image folder at {folder}")
    files = sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))
    names, skipped = [], []
    # Our warning names each bad file; OpenCV's own messages about it would only repeat it.
    log_level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        for path in tqdm(files, desc="checking images", unit="file", disable=None, leave=False):
            name = path.relative_to(folder).as_posix()
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                skipped.append((name, "not an image file"))
            elif name not in known and not _decodes(path):
                skipped.append((name, "cannot be decoded (corrupt or unsupported)"))
            else:
                names.append(name)
    finally:
        cv2.utils.logging.setLogLevel(log_level)
    for name, reason in skipped:
        logger.warning("skipping %s: %s", name, reason)
    if not names:
        what = f"{len(files)} files, none of them a readable image" if files else "no files"
        raise ReconstructionError(f"the image folder {folder} holds {what}")
    return ImageListing(names=tuple(names), skipped=tuple(skipped))


def _decodes(path: Path) -> bool:
    """Whether OpenCV decodes the file, read at an eighth of its size in grey.

    A JPEG decodes at 1/8 scale in the DCT: measured on 20 images, 3 (3072 x 2048) to 4
    (800 x 600) times faster than the full decode of ``pycolmap.Bitmap.read``; other formats
    decode in full, PNG as fast as pycolmap. A file without a known header, or a truncated PNG,
    fails. The bytes are read by numpy, so no path encoding can trip OpenCV's file reader.
    """
    import cv2

    data = np.fromfile(path, dtype=np.uint8)
    return data.size > 0 and cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None


def image_size_px(path: str | Path) -> tuple[int, int]:
    """Width and height of an image file (a full decode; for the few images that need it)."""
    import cv2

    image = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ReconstructionError(f"{path} cannot be decoded (corrupt or unsupported)")
    return int(image.shape[1]), int(image.shape[0])


def check_image_count(count: int, image_path: str | Path, min_num_images: int) -> int:
    """The least number of images the mapper needs; raises when ``count`` is below it."""
    min_images = max(3, min_num_images)
    if count < min_images:
        raise ReconstructionError(
            f"{image_path} holds {count} readable images but at least {min_images} are needed"
        )
    return min_images
