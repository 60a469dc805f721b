"""The images of a folder that can be read: listing, a cheap decode check, the image count.

A file is an image when its ending is one COLMAP's reader decodes, its header claims no more
than :data:`MAX_IMAGE_PIXELS` and OpenCV decodes it at 1/8 scale (the fast check of a corrupt
file; a full decode costs 3x more on JPEGs). Every other entry below the folder is skipped and
named with the reason, by one rule: a file or folder whose name starts with "." is hidden and
not used (``.DS_Store``, ``.thumbnails/``), a symbolic link is followed to a file but not to a
folder (as COLMAP lists a folder), and a broken link, a pipe or a device is no image.
"""

from __future__ import annotations

import functools
import logging
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
from tqdm import tqdm

from ..errors import ReconstructionError

logger = logging.getLogger(__name__)

# The formats pycolmap's reader decodes (WebP, which OpenCV reads, it does not).
IMAGE_SUFFIXES = frozenset(
    {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".ppm", ".pgm", ".pnm"}
)

# The most pixels an image may claim (16384 x 16384). A header claiming more is damaged or
# hostile: pycolmap allocates the image in full before reading a pixel, aborts the whole
# extraction on a JPEG header of 27000 x 27000 (a length error without the file's name) and
# decodes a 20000 x 20000 one at 3 GB, while a JPEG claiming 60000 x 60000 decodes at 1/8 scale
# as 7500 x 7500 grey without complaint.
MAX_IMAGE_PIXELS = 1 << 28


@dataclass(frozen=True)
class ImageListing:
    """The images of a folder that decode, and the files skipped with why."""

    names: tuple[str, ...]  # readable images, relative POSIX paths, sorted
    # (relative path, reason) of every other entry; a folder not searched ends in "/"
    skipped: tuple[tuple[str, str], ...]


def list_images(image_path: str | Path, *, known: frozenset[str] = frozenset()) -> ImageListing:
    """List the readable images below ``image_path`` (subfolders included).

    Every entry that is not used is skipped with a warning naming it and why (module docstring):
    hidden files and folders, links to folders, broken links and other non-files, files whose
    ending is no image format, whose header claims too many pixels or that do not decode.

    Parameters
    ----------
    image_path : str or Path
    known : frozenset of str
        Images trusted without decoding them again: those a database holds whose file has not
        changed since (:func:`colmap_sdr.colmap.provenance.unchanged_images`).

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
    files, skipped = _walk(folder)
    num_entries = len(files) + len(skipped)
    names = []
    # Our warning names each bad file; OpenCV's own messages about it would only repeat it.
    log_level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        for name in tqdm(files, desc="checking images", unit="file", disable=None, leave=False):
            if PurePosixPath(name).suffix.lower() not in IMAGE_SUFFIXES:
                reason = "not an image format pycolmap reads"
            else:
                reason = "" if name in known else _unreadable(folder / name)
            if reason:
                skipped.append((name, reason))
            else:
                names.append(name)
    finally:
        cv2.utils.logging.setLogLevel(log_level)
    skipped.sort(key=lambda entry: PurePosixPath(entry[0]))
    for name, reason in skipped:
        logger.warning("skipping %s: %s", name, reason)
    if not names:
        what = f"{num_entries} files, none of them a readable image" if num_entries else "no files"
        raise ReconstructionError(f"the image folder {folder} holds {what}")
    return ImageListing(names=tuple(names), skipped=tuple(skipped))


def _utf8(name: str) -> bool:
    """Whether a file name (as the file system gave it) is valid UTF-8."""
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def _walk(folder: Path) -> tuple[list[str], list[tuple[str, str]]]:
    """The files below ``folder`` that may be images (relative POSIX paths, sorted as paths),
    and every other entry with the reason it is skipped."""
    files: list[str] = []
    skipped: list[tuple[str, str]] = []
    pending = [folder]
    while pending:
        current = pending.pop()
        try:
            with os.scandir(current) as scan:
                entries = list(scan)
        except OSError as exc:
            if current == folder:
                raise  # the image folder itself: the caller's one sentence names it
            reason = (exc.strerror or str(exc)).lower()
            skipped.append((f"{current.relative_to(folder).as_posix()}/",
                            f"folder cannot be read ({reason})"))
            continue
        for entry in entries:
            name = Path(entry.path).relative_to(folder).as_posix()
            is_folder = entry.is_dir()  # follows a link
            if entry.name.startswith("."):
                skipped.append((f"{name}/", "hidden folder (its name starts with '.'), not "
                                "searched") if is_folder
                               else (name, "hidden file (its name starts with '.')"))
            elif is_folder and entry.is_symlink():
                skipped.append((f"{name}/", "symbolic link to a folder, not searched"))
            elif is_folder:
                pending.append(Path(entry.path))
            elif entry.is_file() and not _utf8(name):
                # COLMAP's database holds names as UTF-8 text, and pycolmap refuses others.
                skipped.append((name.encode("utf-8", "backslashreplace").decode(),
                                "its name is not valid UTF-8"))
            elif entry.is_file():  # a regular file, or a link to one
                files.append(name)
            elif entry.is_symlink() and not os.path.exists(entry.path):
                skipped.append((name, "broken symbolic link"))
            else:
                skipped.append((name, "not a regular file (a pipe, socket or device)"))
    files.sort(key=PurePosixPath)
    return files, skipped


def _unreadable(path: Path) -> str:
    """Why the image file cannot be used ("" if it can): its header claims more than
    :data:`MAX_IMAGE_PIXELS`, it cannot be read, or OpenCV does not decode it at an eighth of its
    size in grey.

    A JPEG decodes at 1/8 scale in the DCT: measured on 20 images, 3 (3072 x 2048) to 4
    (800 x 600) times faster than the full decode of ``pycolmap.Bitmap.read``; other formats
    decode in full, PNG as fast as pycolmap. A file without a known header, or a truncated PNG,
    fails. The bytes are read by numpy, so no path encoding can trip OpenCV's file reader.
    """
    import cv2

    try:
        size = _header_size(path)
        if size is not None and size[0] * size[1] > MAX_IMAGE_PIXELS:
            return (f"its header claims {size[0]} x {size[1]} px, more than the "
                    f"{MAX_IMAGE_PIXELS} px (16384 x 16384) an image may have")
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        return f"cannot be read ({(exc.strerror or str(exc)).lower()})"
    try:
        # An eighth of the size is enough to know it decodes, but leaves nothing of an image
        # under 8 px on a side: that one is decoded whole.
        mode = (cv2.IMREAD_GRAYSCALE if size is not None and min(size) < 8
                else cv2.IMREAD_REDUCED_GRAYSCALE_8)
        decoded = data.size > 0 and cv2.imdecode(data, mode) is not None
    except cv2.error:
        # OpenCV asserts, rather than failing, on some headers no other check caught.
        decoded = False
    return "" if decoded else "cannot be decoded (corrupt or unsupported)"


@functools.cache
def _header_formats() -> tuple[str, ...]:
    """Pillow's names of the formats of :data:`IMAGE_SUFFIXES`."""
    from PIL import Image

    extensions = Image.registered_extensions()
    return tuple(sorted({extensions[s] for s in IMAGE_SUFFIXES if s in extensions}))


def _header_size(path: Path) -> tuple[int, int] | None:
    """Width and height as the file's header states them, read by Pillow without decoding
    (None when no reader of :data:`IMAGE_SUFFIXES`' formats takes the header).

    The readers are called directly, as ``PIL.Image.open`` does after sniffing the format:
    ``open`` itself refuses more than about 179 million pixels before it says how many, and
    sizes up to :data:`MAX_IMAGE_PIXELS` are to be accepted.
    """
    from PIL import Image

    with path.open("rb") as file:
        prefix = file.read(16)
        for format_id in _header_formats():
            factory, accept = Image.OPEN[format_id]
            verdict = accept(prefix) if accept is not None else True
            if not verdict or isinstance(verdict, str):  # a string: why the format does not fit
                continue
            file.seek(0)
            try:
                with factory(file, path.name) as image:
                    return int(image.size[0]), int(image.size[1])
            except Exception:  # noqa: BLE001 - no header of this format; OpenCV decides
                continue
    return None


def header_size_px(path: str | Path) -> tuple[int, int] | None:
    """Width and height of an image file from its header alone, None when it cannot be read
    that way (unreadable, or a format whose header Pillow does not take)."""
    try:
        return _header_size(Path(path))
    except OSError:
        return None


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
        # Name the option when it, not the mapper's own floor of 3, asks for more.
        because = (f" (mapper.min_num_images = {min_num_images})" if min_num_images > 3
                   else "")
        raise ReconstructionError(
            f"{image_path} holds {count} readable images but at least {min_images} are "
            f"needed{because}"
        )
    return min_images
