"""A vocabulary tree file, read once before any work (``--vocab_tree_path``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pycolmap

from ..errors import ReconstructionError
from .child import run_in_child

logger = logging.getLogger(__name__)

# Trees already read in this process, by path, size and modification time: reconstruct checks
# its tree before it writes anything and the database build checks it again.
_READ: dict[tuple[str, int, int], tuple[int, int]] = {}


def _read_vocab_tree(path: str) -> tuple[int, int]:
    """Visual words and descriptor length of a vocabulary tree (run in a child process)."""
    index = pycolmap.VisualIndex.read(path)
    return index.num_visual_words(), index.desc_dim()


def check_vocab_tree(path: str | Path) -> None:
    """Read the vocabulary tree once before any work, in a child process (a tree holds up to
    hundreds of MB, and pycolmap's matcher aborts the process on one it cannot read).

    Raises
    ------
    ValueError
        Not a vocabulary tree this pycolmap reads (a legacy flann-based tree, another file), or
        one for descriptors other than SIFT's 128.
    """
    try:
        stat = os.stat(path)
        key = (os.path.realpath(path), stat.st_size, stat.st_mtime_ns)
        if key not in _READ:
            _READ[key] = run_in_child(_read_vocab_tree, str(path),
                                      what="reading the vocabulary tree")
        num_words, dimension = _READ[key]
    except OSError as exc:
        raise ValueError(f"--vocab_tree_path {path}: "
                         f"{(exc.strerror or str(exc)).lower()}") from None
    except (ValueError, RuntimeError, ReconstructionError) as exc:
        legacy = " (a legacy flann-based tree? COLMAP's vocab_tree_upgrader converts one)" \
            if "flann" in str(exc) else ""
        raise ValueError(
            f"--vocab_tree_path {path} is not a vocabulary tree this pycolmap "
            f"{pycolmap.__version__} can read{legacy}"
        ) from None
    if dimension != 128:
        raise ValueError(
            f"--vocab_tree_path {path} indexes {dimension}-dimensional descriptors, but SIFT's "
            "are 128-dimensional"
        )
    logger.info("vocabulary tree %s: %d visual words", path, num_words)
