"""Images that repeat another image's picture: a copy of the same file under another name, a
shifted or cropped copy, or the same view taken again (a re-encoded copy, a burst from a
tripod).

Two such images have no baseline, so the pair between them has no line: its relative pose's
translation is noise, and a line from it puts a wrong constraint into the location solve (a
real six-image set with two byte copies ended with a focal length of 190 px against 1418 px,
one real image lost, and was called good). So a repeat is kept out of the global stages: none
of its pairs is read (its pairs with the others repeat its original's), and the refinement
starts it at its original's pose, where it was taken, and bundle-adjusts it with the rest
(Middlebury's dino holds ten views the gantry took twice from one place). A picture with no
image but its repeats (six crops of one photograph) leaves nothing to map, which the mapper
says. Keeping the repeats in the global stages with only the pairs between them dropped was
measured worse on dino (BENCHMARKS.md, "Repeated images").

They are found from what the database already holds: a verified pair whose inlier matches
are one shift of the picture, every match moved by the same pixel offset up to
:data:`DUPLICATE_MAX_SPREAD_PX` at the median. Byte-identical copies give identical
keypoints (offset and spread 0), a shifted or cropped copy the same keypoints offset by the
shift, a re-encoded copy or a repeat from a tripod a spread of a fraction of a pixel; two
views with any baseline or rotation move the matches by different amounts (over the real
sets of BENCHMARKS.md the smallest spread of a pair with a baseline is 1.9 px, on dino, and
the repeats' largest 0.49 px). Pairs COLMAP labels WATERMARK are not read: their inliers
are, by definition, a logo at the same pixels of two different views.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
import pycolmap

__all__ = ["DUPLICATE_MAX_SPREAD_PX", "find_duplicates", "match_shift"]

logger = logging.getLogger(__name__)

# Median distance (px) of a pair's inlier matches from their median offset up to which its two
# images are one picture, shifted: measured 0.1-0.49 px for repeats, from 1.9 px for views
# with a baseline (module docstring).
DUPLICATE_MAX_SPREAD_PX = 1.0

_WATERMARK = pycolmap.TwoViewGeometryConfiguration.WATERMARK


def match_shift(first: np.ndarray, second: np.ndarray) -> tuple[float, float]:
    """How far one pixel shift explains matched keypoints ``first[k] <-> second[k]`` (k, 2):
    the length of their median offset and the median distance of the offsets from it (px)."""
    offsets = second - first
    offset = np.median(offsets, axis=0)
    return (float(np.linalg.norm(offset)),
            float(np.median(np.linalg.norm(offsets - offset, axis=1))))


def find_duplicates(
    pair_ids: Sequence[int], geometries: Sequence[pycolmap.TwoViewGeometry],
    node_of: dict[int, int], pixels_of: Callable[[int], np.ndarray], names: Sequence[str],
    min_num_inliers: int,
) -> np.ndarray:
    """The node each image repeats, -1 for an image that repeats none.

    Parameters
    ----------
    pair_ids, geometries
        The database's verified pairs (``Database.read_two_view_geometries``).
    node_of : dict
        Node of each image id.
    pixels_of : callable
        The keypoint positions (k, 2) in pixels of a node.
    names : sequence of str
        Image name of each node, for the warning.
    min_num_inliers : int
        Pairs with fewer inlier matches tell nothing.

    Returns
    -------
    ndarray of int64, shape (n,)
        Within a group of images that repeat one another, every image but the first node
        points to the first (its original); each copy is logged as a warning.
    """
    num_nodes = len(names)
    parent = np.arange(num_nodes)

    def root(node: int) -> int:
        while parent[node] != node:
            parent[node] = parent[parent[node]]
            node = int(parent[node])
        return node

    evidence = {}
    for pair_id, geometry in zip(pair_ids, geometries):
        matches = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
        if geometry.config == _WATERMARK or matches.shape[0] < min_num_inliers:
            continue
        ids = pycolmap.pair_id_to_image_pair(pair_id)
        if ids[0] not in node_of or ids[1] not in node_of:
            continue
        i, j = node_of[ids[0]], node_of[ids[1]]
        first, second = pixels_of(i), pixels_of(j)
        if (matches.min() < 0 or matches[:, 0].max() >= first.shape[0]
                or matches[:, 1].max() >= second.shape[0]):
            continue  # matches past the keypoints: reading the view graph refuses them
        shift, spread = match_shift(first[matches[:, 0]], second[matches[:, 1]])
        if spread <= DUPLICATE_MAX_SPREAD_PX:
            a, b = root(i), root(j)
            parent[max(a, b)] = min(a, b)
            evidence.setdefault(i, (j, shift, spread, matches.shape[0]))
            evidence.setdefault(j, (i, shift, spread, matches.shape[0]))
    duplicate_of = np.full(num_nodes, -1, dtype=np.int64)
    for node in range(num_nodes):
        original = root(node)
        if original != node:
            duplicate_of[node] = original
            other, shift, spread, count = evidence[node]
            logger.warning(
                "%s is a copy of %s: its %d inlier matches with %s are one shift of %.1f px "
                "(%.2f px apart from it at the median; no baseline); left out of the global "
                "stages, posed beside it", names[node], names[original], count, names[other],
                shift, spread)
    return duplicate_of
