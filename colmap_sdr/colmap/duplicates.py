"""Images that repeat another image's picture: a copy of the same file under another name, or
the same view taken again (a re-encoded copy, a burst from a tripod).

Two such images have no baseline, so no line between them, and global stages that pose both
place two cameras where one stood; with their identical observations, bundle adjustment then
drifts (a real six-image set with two copies ended with a focal length of 190 px against 1418 px
without them, one real image lost, and was called good). So a copy is kept out of the global
stages and registered by resection once the model stands, from its original's points: beside
its original, where it was taken (Middlebury's dino holds eight views the gantry took twice from
one place). They are found from what the
database already holds: a verified pair whose inlier matches sit at the same pixels in both
images (median shift at most :data:`DUPLICATE_MAX_SHIFT_PX`). Byte-identical copies give
identical keypoints (shift 0); a re-encoded copy shifts them by a fraction of a pixel, while two
views with any baseline or rotation move them by many pixels. Pairs COLMAP labels WATERMARK are
not read: their inliers are, by definition, a logo at the same pixels of two different views.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence

import numpy as np
import pycolmap

__all__ = ["DUPLICATE_MAX_SHIFT_PX", "find_duplicates"]

logger = logging.getLogger(__name__)

# Median pixel shift of a pair's inlier matches up to which its two images are one view. A
# re-encoded copy moves SIFT keypoints by well under a pixel; a camera that moved or turned
# enough to be posed apart moves them by several.
DUPLICATE_MAX_SHIFT_PX = 1.0

_WATERMARK = pycolmap.TwoViewGeometryConfiguration.WATERMARK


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
        shift = float(np.median(np.linalg.norm(first[matches[:, 0]] - second[matches[:, 1]],
                                               axis=1)))
        if shift <= DUPLICATE_MAX_SHIFT_PX:
            a, b = root(i), root(j)
            parent[max(a, b)] = min(a, b)
            evidence.setdefault(i, (j, shift, matches.shape[0]))
            evidence.setdefault(j, (i, shift, matches.shape[0]))
    duplicate_of = np.full(num_nodes, -1, dtype=np.int64)
    for node in range(num_nodes):
        original = root(node)
        if original != node:
            duplicate_of[node] = original
            other, shift, count = evidence[node]
            logger.warning(
                "%s is a copy of %s: %d inlier matches with %s sit %.2f px apart at the median "
                "(no baseline); left out of the global stages, posed by resection beside it",
                names[node], names[original], count, names[other],
                shift)
    return duplicate_of
