"""The view graph: what the camera-motion stages need from a COLMAP database, without pycolmap.

The numerical stages (rotations, lines, rigidity, locations) take this structure and never
import pycolmap, so they can be tested on synthetic arrays alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .rigs import RigLayout


@dataclass(frozen=True)
class ViewGraph:
    """Verified image pairs with their relative rotations and inlier correspondences.

    Node ``k`` is the image ``image_ids[k]``. Edge ``e = (i, j)`` always has ``i < j`` and carries
    COLMAP's ``cam2_from_cam1`` relative pose with image ``i`` as camera 1: a point ``X_i`` in
    camera ``i``'s frame maps to ``X_j = relative_rotations[e] @ X_i + relative_translations[e]``.

    Inlier correspondences of edge ``e`` are rows ``points_offsets[e]:points_offsets[e + 1]`` of
    ``points1`` (in image ``i``) and ``points2`` (in image ``j``), as normalised camera-plane
    coordinates (undistorted, ``K^-1`` applied), so ``[x, y, 1]`` is the viewing ray.

    ``duplicate_of[k]`` is the node whose picture node ``k`` repeats (a copy of the same file,
    shifted or not, or the same view again: their matches are one pixel shift), -1 for every
    other node; a copy has no edge, since it adds no baseline (the refinement poses it beside
    its original).

    ``rig`` says which frame (capture instant of a multi-camera rig) each node belongs to and
    where its sensor sits on the rig (:class:`~.rigs.RigLayout`); without rigs, one frame per
    node.
    """

    image_ids: np.ndarray  # (n,) int64, COLMAP image_id of each node
    image_names: tuple[str, ...]  # (n,) file names relative to the image folder
    camera_ids: np.ndarray  # (n,) int64, COLMAP camera_id of each node
    calibrations: np.ndarray  # (n, 3, 3) float64, K of each node's camera (distortion ignored)
    edges: np.ndarray  # (m, 2) int64 node indices, i < j
    relative_rotations: np.ndarray  # (m, 3, 3) float64, cam2_from_cam1 rotation
    relative_translations: np.ndarray  # (m, 3) float64, cam2_from_cam1 unit translation
    num_inliers: np.ndarray  # (m,) int64, verified inlier matches of each edge
    points_offsets: np.ndarray  # (m + 1,) int64, CSR offsets into points1 / points2
    points1: np.ndarray  # (K, 2) float64, normalised points in image i of each edge
    points2: np.ndarray  # (K, 2) float64, normalised points in image j of each edge
    duplicate_of: np.ndarray | None = None  # (n,) int64, the node a copy repeats, else -1
    rig: RigLayout | None = None  # frames and sensor poses; None: one frame per node

    def __post_init__(self) -> None:
        n = self.image_ids.shape[0]
        m = self.edges.shape[0]
        if self.duplicate_of is None:
            object.__setattr__(self, "duplicate_of", np.full(n, -1, dtype=np.int64))
        if self.rig is None:
            object.__setattr__(self, "rig", RigLayout.single_images(n, self.camera_ids))
        elif self.rig.frames.shape != (n,):
            raise ValueError(f"rig.frames.shape={self.rig.frames.shape} but expected ({n},)")
        expected = {
            "image_ids": (self.image_ids, (n,)),
            "camera_ids": (self.camera_ids, (n,)),
            "calibrations": (self.calibrations, (n, 3, 3)),
            "edges": (self.edges, (m, 2)),
            "relative_rotations": (self.relative_rotations, (m, 3, 3)),
            "relative_translations": (self.relative_translations, (m, 3)),
            "num_inliers": (self.num_inliers, (m,)),
            "points_offsets": (self.points_offsets, (m + 1,)),
            "duplicate_of": (self.duplicate_of, (n,)),
        }
        for name, (value, shape) in expected.items():
            if value.shape != shape:
                raise ValueError(f"{name}.shape={value.shape} but expected {shape}")
        if len(self.image_names) != n:
            raise ValueError(f"len(image_names)={len(self.image_names)} but expected {n}")
        total = int(self.points_offsets[-1]) if m else 0
        for name in ("points1", "points2"):
            value = getattr(self, name)
            if value.shape != (total, 2):
                raise ValueError(f"{name}.shape={value.shape} but expected ({total}, 2)")
        if m and np.any(self.edges[:, 0] >= self.edges[:, 1]):
            raise ValueError("edges must be ordered with i < j")
        if m and (self.edges.min() < 0 or self.edges.max() >= n):
            raise ValueError(f"edges must index nodes 0..{n - 1}")

    @property
    def num_nodes(self) -> int:
        return int(self.image_ids.shape[0])

    @property
    def num_edges(self) -> int:
        return int(self.edges.shape[0])

    def correspondences(self, edge: int) -> tuple[np.ndarray, np.ndarray]:
        """Normalised inlier points of one edge in image i and image j."""
        lo, hi = self.points_offsets[edge], self.points_offsets[edge + 1]
        return self.points1[lo:hi], self.points2[lo:hi]
