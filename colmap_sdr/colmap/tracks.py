"""Feature tracks from the correspondence graph, before any camera centre is known.

Global positioning from the points (:func:`~.positioning.position_with_points`) needs tracks,
not triangulated points: GLOMAP's track establishment joins the verified inlier matches of the
kept image pairs transitively into tracks and starts its positioning from random points. Before
this module the mapper triangulated every track from the location stage's poses first (with
loose thresholds), then solved the centres from those points, then triangulated everything
again: on a model whose centres the lines could not fix, the first triangulation was made from
centres that were about to be replaced.

:func:`correspondence_tracks` is that track establishment, on arrays: observations (image,
keypoint) are the nodes of a graph whose edges are the inlier matches, and a track is one
connected component (``scipy.sparse.csgraph``). A component that reaches two keypoints of
one image is inconsistent (two scene points joined through a wrong match somewhere along it):
its matches are joined again one at a time, strongest pairs first, skipping those that would
put an image twice in a track (:func:`tracks_from_matches`). :func:`longest_tracks` picks each
image's longest tracks and :func:`add_tracks` puts them into a reconstruction as points (at the
origin: the positioning draws them at random).
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass

import numpy as np
import pycolmap
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Tracks:
    """Tracks as CSR arrays: track ``t`` holds the observations
    ``offsets[t]:offsets[t + 1]`` of ``image_ids`` and ``point2D_idx``, each image at most once."""

    image_ids: np.ndarray  # (K,) int64 COLMAP image ids
    point2D_idx: np.ndarray  # (K,) int64 keypoint index in that image
    offsets: np.ndarray  # (T + 1,) int64

    @property
    def num_tracks(self) -> int:
        return int(self.offsets.size - 1)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def num_observations(self) -> int:
        return int(self.offsets[-1])

    def observations_in(self, image_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The image and the track of each observation in the images ``image_ids``."""
        inside = np.isin(self.image_ids, image_ids)
        track_of = np.repeat(np.arange(self.num_tracks), self.lengths)
        return self.image_ids[inside], track_of[inside]

    def lengths_in(self, image_ids: np.ndarray) -> np.ndarray:
        """(T,) each track's observations in the images ``image_ids``."""
        return np.bincount(self.observations_in(image_ids)[1], minlength=self.num_tracks)


def _consistent_union(num: int, heads: np.ndarray, tails: np.ndarray, images: np.ndarray) -> np.ndarray:
    """Component labels of ``num`` observations joined by the matches (heads, tails), in that
    order, a match skipped when it would join two sets that share an image (``images`` of
    each observation): Theia's track builder's rule. Plain Python union-find, with each set's
    images as the bits of one integer."""
    parent = list(range(num))
    seen = [1 << int(image) for image in images]

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:  # path compression
            parent[x], x = root, parent[x]
        return root

    for a, b in zip(heads.tolist(), tails.tolist()):
        ra, rb = find(a), find(b)
        if ra != rb and not seen[ra] & seen[rb]:
            parent[rb] = ra
            seen[ra] |= seen[rb]
    return np.array([find(x) for x in range(num)], dtype=np.int64)


def tracks_from_matches(
    image_ids: np.ndarray, num_points2D: np.ndarray, pairs: np.ndarray, matches: list[np.ndarray]
) -> Tracks:
    """Tracks of the inlier ``matches`` of the image ``pairs``, none seeing an image twice.

    The transitive closure of all the matches (connected components) is taken where it is
    consistent. Where a component reaches two keypoints of one image (a wrong match somewhere
    joined two scene points: on dino, with exhaustive matching of an untextured object, 433
    components held 54,814 of the 76,000 matched keypoints, one of them 8,718), its matches
    are joined again one by one, those of the pairs with the most matches first, and a match
    that would put one image twice in a track is left out (as Theia's track builder does).

    Parameters
    ----------
    image_ids : ndarray, shape (n,)
        COLMAP image ids.
    num_points2D : ndarray, shape (n,)
        Keypoints of each image.
    pairs : ndarray, shape (p, 2)
        Rows of ``image_ids`` (indices, not ids) of each matched pair.
    matches : list of ndarray, shape (k_e, 2)
        Keypoint indices of each pair's inlier matches (first column in ``pairs[e, 0]``).

    Returns
    -------
    Tracks
        Tracks of at least two images, ordered by their smallest observation.
    """
    image_ids = np.asarray(image_ids, dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(num_points2D, dtype=np.int64)])
    total = int(start[-1])
    empty = Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(1, np.int64))
    found = [np.asarray(f, dtype=np.int64).reshape(-1, 2) for f in matches]
    if not found or total == 0 or not sum(f.shape[0] for f in found):
        return empty
    heads = np.concatenate([start[a] + f[:, 0] for (a, _), f in zip(pairs, found)])
    tails = np.concatenate([start[b] + f[:, 1] for (_, b), f in zip(pairs, found)])
    strength = np.concatenate([np.full(f.shape[0], f.shape[0]) for f in found])
    graph = sp.coo_matrix((np.ones(heads.size, dtype=np.int8), (heads, tails)),
                          shape=(total, total))
    _, labels = connected_components(graph, directed=False)
    matched = np.unique(np.concatenate([heads, tails]))
    image_row = np.searchsorted(start, matched, side="right") - 1
    track = labels[matched]
    key = track * image_ids.size + image_row
    unique_keys, counts = np.unique(key, return_counts=True)
    clashing = np.isin(track, unique_keys[counts > 1] // image_ids.size)
    if clashing.any():
        # Local numbers 0 .. k-1 of the observations of clashing components, and their
        # matches, strongest pairs first.
        local = np.full(total, -1, dtype=np.int64)
        local[matched[clashing]] = np.arange(int(clashing.sum()))
        inside = local[heads] >= 0
        order = np.argsort(-strength[inside], kind="stable")
        split = _consistent_union(int(clashing.sum()), local[heads[inside]][order],
                                  local[tails[inside]][order], image_row[clashing])
        track = track.copy()
        track[clashing] = labels.max() + 1 + split
    order = np.argsort(track, kind="stable")
    matched, track, image_row = matched[order], track[order], image_row[order]
    _, lengths = np.unique(track, return_counts=True)
    long_enough = np.repeat(lengths >= 2, lengths)
    matched, image_row = matched[long_enough], image_row[long_enough]
    lengths = lengths[lengths >= 2]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return Tracks(image_ids=image_ids[image_row], point2D_idx=matched - start[image_row],
                  offsets=offsets)


def correspondence_tracks(cache: pycolmap.DatabaseCache,
                          pair_ids: set[int] | None = None) -> Tracks:
    """The transitive tracks of the image pairs in ``cache``'s correspondence graph (its
    verified inlier matches), of only those whose COLMAP pair id is in ``pair_ids`` when given:
    :func:`tracks_from_matches`."""
    graph = cache.correspondence_graph
    image_ids = np.array(sorted(cache.images), dtype=np.int64)
    row = {int(image_id): k for k, image_id in enumerate(image_ids)}
    num_points2D = np.array([cache.image(int(i)).num_points2D() for i in image_ids],
                            dtype=np.int64)
    pairs, matches = [], []
    for pair_id in graph.image_pairs():
        if pair_ids is not None and pair_id not in pair_ids:
            continue
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if a not in row or b not in row:
            continue
        pairs.append((row[a], row[b]))
        matches.append(graph.extract_matches_between_images(a, b))
    tracks = tracks_from_matches(image_ids, num_points2D,
                                 np.array(pairs, dtype=np.int64).reshape(-1, 2), matches)
    logger.info("tracks from the correspondence graph: %d tracks, %d observations",
                tracks.num_tracks, tracks.num_observations)
    return tracks


def longest_tracks(tracks: Tracks, image_ids: np.ndarray, per_image: int) -> np.ndarray:
    """Indices of the tracks that are among the ``per_image`` longest of an image of
    ``image_ids`` (the union over those images), counting only their observations in those
    images; tracks left with fewer than two such observations are not taken."""
    # One membership pass for both the lengths and the per-image lists (10.9 million
    # observations at 5000 frames).
    images, track_of = tracks.observations_in(image_ids)
    lengths = np.bincount(track_of, minlength=tracks.num_tracks)
    usable = lengths >= 2
    keep: set[int] = set()
    by_image: dict[int, list[int]] = {}
    for image_id, track in zip(images, track_of):
        if usable[track]:
            by_image.setdefault(int(image_id), []).append(int(track))
    for seen in by_image.values():
        keep.update(heapq.nlargest(per_image, seen, key=lengths.__getitem__)
                    if per_image > 0 else seen)
    return np.array(sorted(keep), dtype=np.int64)


def add_tracks(reconstruction: pycolmap.Reconstruction, tracks: Tracks,
               selected: np.ndarray) -> int:
    """Add the ``selected`` tracks as points at the origin, with their observations in the
    registered images of ``reconstruction``; returns the points added."""
    registered = set(map(int, reconstruction.reg_image_ids()))
    added = 0
    for t in selected:
        lo, hi = tracks.offsets[t], tracks.offsets[t + 1]
        elements = [pycolmap.TrackElement(int(i), int(k))
                    for i, k in zip(tracks.image_ids[lo:hi], tracks.point2D_idx[lo:hi])
                    if int(i) in registered]
        if len(elements) >= 2:
            reconstruction.add_point3D(np.zeros(3), pycolmap.Track(elements))
            added += 1
    return added
