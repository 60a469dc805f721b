"""Camera centres again from the tracks, and bundle adjustment on a subset of them: GLOMAP's
global positioning for location problems the SDR leaves ill-posed or unfinished
(:func:`position_with_points`), on each image's longest tracks (:func:`positioning_subset`),
and a bundle adjustment of the poses on those tracks alone (:func:`coarse_adjustment`).

Used by :func:`colmap_sdr.colmap.refine.triangulate_and_refine`; the options are its
:class:`~colmap_sdr.colmap.refine.RefineSettings`.
"""

from __future__ import annotations

import heapq
import logging
from typing import TYPE_CHECKING

import numpy as np
import pycolmap

from .child import signals_kept

if TYPE_CHECKING:
    from .refine import RefineSettings

logger = logging.getLogger(__name__)


def pose_graph(image_pairs: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
               num_matches: np.ndarray) -> pycolmap.PoseGraph:
    """pycolmap's pose graph of COLMAP image id pairs (m, 2) with their relative poses
    cam2_from_cam1 (rotations (m, 3, 3), unit translations (m, 3)) and inlier counts."""
    graph = pycolmap.PoseGraph()
    for (a, b), rotation, translation, count in zip(image_pairs, rotations, translations,
                                                    num_matches):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), translation))
        edge.num_matches = int(count)
        graph.add_edge(int(a), int(b), edge)
    return graph


def position_with_points(
    reconstruction: pycolmap.Reconstruction, graph: pycolmap.PoseGraph, options: RefineSettings,
    *, from_model: bool = False,
) -> bool:
    """Camera centres and points again from the model's tracks, the rotations held: GLOMAP's
    global positioning (``pycolmap.run_global_positioning``, point-to-camera directions with a
    robust loss), from random positions and points or, ``from_model``, from the model's.

    Directions between cameras alone leave the spacing along a line of nearly collinear
    centres (forward motion) unobserved; the points' directions from each camera fix it. There
    the SDR centres are no start (random ones, as GLOMAP does). Centres in general position
    from an unfinished solve are close: from them the solve needs far fewer iterations (Ceres
    iterations cost seconds each at hundreds of thousands of observations).
    """
    subset = positioning_subset(reconstruction, options.positioning_tracks_per_image)
    positioner = pycolmap.GlobalPositionerOptions()
    positioner.generate_random_positions = not from_model
    positioner.generate_random_points = not from_model
    positioner.use_gpu = False
    positioner.random_seed = options.random_seed
    positioner.refine_sensor_from_rig = False
    with signals_kept():
        solved = pycolmap.run_global_positioning(positioner, graph, subset)
    if not solved:
        logger.warning("global positioning from the points failed; the SDR centres are kept")
        return False
    for frame_id in reconstruction.reg_frame_ids():
        reconstruction.frame(frame_id).rig_from_world = subset.frame(frame_id).rig_from_world
    return True


def positioning_subset(reconstruction: pycolmap.Reconstruction, per_image: int) -> pycolmap.Reconstruction:
    """A copy of ``reconstruction`` with, of every registered image, only its ``per_image``
    longest tracks (the union over the images; 0 keeps every track).

    Global positioning costs a Ceres iteration per pass over all observations, seconds each at
    hundreds of thousands of them (measured: a 500-frame street collection, 135,685 points and
    745,000 observations, 101 iterations in 502 s). The camera centres are fixed by far fewer
    points per image; the long tracks tie the most cameras together.
    """
    subset = pycolmap.Reconstruction(reconstruction)
    if per_image <= 0:
        return subset
    # One pass over the points for their track lengths, then each image's observed points
    # only: looking every observation's point up and sorting all of an image's points took
    # 74 s of a 5000-frame model's positioning (10.9 million observations); on a 983-image one
    # 17.8 s against 7.3 s this way, the same points.
    lengths = {point_id: point.track.length()
               for point_id, point in reconstruction.points3D.items()}
    keep: set[int] = set()
    for image_id in reconstruction.reg_image_ids():
        seen = [point.point3D_id
                for point in reconstruction.image(image_id).get_observation_points2D()]
        # nlargest is a stable sort's first per_image: ties keep the keypoint order.
        keep.update(heapq.nlargest(per_image, seen, key=lengths.__getitem__))
    for point_id in list(subset.point3D_ids()):
        if point_id not in keep:
            subset.delete_point3D(point_id)
    logger.info("longest tracks: %d of %d points (%d observations of %d)", subset.num_points3D(),
                reconstruction.num_points3D(), subset.compute_num_observations(),
                reconstruction.compute_num_observations())
    return subset


def coarse_adjustment(reconstruction: pycolmap.Reconstruction, per_image: int,
                      ba_options: pycolmap.BundleAdjustmentOptions) -> bool:
    """Bundle adjustment of the poses and intrinsics on each image's ``per_image`` longest
    tracks (:func:`positioning_subset`), in place: the frames, cameras and those points of
    ``reconstruction`` take the subset's solution; its other points stay where they were, for
    the next full adjustment.

    A full round costs a Ceres iteration per pass over every observation; far fewer points fix
    the poses, so most of the way from the SDR poses to the optimum is made on the subset.
    Returns whether the solution is usable (Ceres's word).
    """
    subset = positioning_subset(reconstruction, per_image)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in subset.reg_image_ids():
        config.add_image(image_id)
    # As COLMAP's global bundle adjustment: the similarity is fixed by two cameras.
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    with signals_kept():
        summary = pycolmap.create_default_bundle_adjuster(ba_options, config, subset).solve()
    logger.info("coarse bundle adjustment: %s", summary.brief_report())
    if not summary.is_solution_usable():
        logger.warning("the coarse bundle adjustment failed; the full rounds start without it")
        return False
    for frame_id in reconstruction.reg_frame_ids():
        reconstruction.frame(frame_id).rig_from_world = subset.frame(frame_id).rig_from_world
    for camera_id in subset.cameras:
        reconstruction.camera(camera_id).params = subset.camera(camera_id).params
    for point_id in subset.point3D_ids():
        reconstruction.point3D(point_id).xyz = subset.point3D(point_id).xyz
    return True
