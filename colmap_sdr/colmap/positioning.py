"""Camera centres again from the tracks, and bundle adjustment on a subset of them: GLOMAP's
global positioning for location problems the SDR leaves ill-posed or unfinished
(:func:`position_with_points`), on each image's longest tracks (:func:`positioning_subset`),
and rounds of bundle adjustment of the poses on those tracks alone (:func:`capped_adjustment`).

Used by :func:`colmap_sdr.colmap.model_refinement.triangulate_and_refine`; the options are its
:class:`~colmap_sdr.colmap.settings.RefineSettings`.
"""

from __future__ import annotations

import heapq
import logging
from collections.abc import Callable

import numpy as np
import pycolmap

from .signals import signals_kept
from .tracks import add_tracks, correspondence_tracks, longest_tracks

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
    reconstruction: pycolmap.Reconstruction, subset: pycolmap.Reconstruction,
    graph: pycolmap.PoseGraph, *, from_model: bool, random_seed: int,
) -> pycolmap.Reconstruction | None:
    """Camera centres and points again from the tracks of ``subset`` (a copy of
    ``reconstruction`` with some of its tracks: :func:`positioning_subset` of its triangulated
    points, or :func:`~.tracks.add_tracks` of the correspondence graph's), the rotations held:
    GLOMAP's global positioning (``pycolmap.run_global_positioning``, point-to-camera
    directions with a robust loss), from random positions and points or, ``from_model``, from
    the model's. The frames of ``reconstruction`` take the solved poses; its points are left as
    they were.

    Directions between cameras alone leave the spacing along a line of nearly collinear
    centres (forward motion) unobserved; the points' directions from each camera fix it. There
    the location stage's centres are no start (random ones, as GLOMAP does). Centres in general
    position from an unfinished solve are close: from them the solve needs far fewer iterations
    (Ceres iterations cost seconds each at hundreds of thousands of observations).

    Returns
    -------
    pycolmap.Reconstruction or None
        ``subset`` with the solved poses and points, or None when the solve failed and
        ``reconstruction`` was left as it was.
    """
    positioner = pycolmap.GlobalPositionerOptions()
    positioner.generate_random_positions = not from_model
    positioner.generate_random_points = not from_model
    positioner.use_gpu = False
    positioner.random_seed = random_seed
    positioner.refine_sensor_from_rig = False
    with signals_kept():
        solved = pycolmap.run_global_positioning(positioner, graph, subset)
    if not solved:
        logger.warning("global positioning from the points failed; the location stage's "
                       "centres are kept")
        return None
    for frame_id in reconstruction.reg_frame_ids():
        reconstruction.frame(frame_id).rig_from_world = subset.frame(frame_id).rig_from_world
    return subset


def tracks_subset(reconstruction: pycolmap.Reconstruction, cache: pycolmap.DatabaseCache,
                  per_image: int, pair_ids: set[int] | None = None,
                  ) -> tuple[pycolmap.Reconstruction, float]:
    """A copy of ``reconstruction`` (no points needed) with, of every registered image, its
    ``per_image`` longest tracks of the correspondence graph (:mod:`.tracks`; of the pairs
    ``pair_ids`` only, when given) as points at the origin; and the share of all the tracks'
    observations in registered images that those points hold."""
    tracks = correspondence_tracks(cache, pair_ids)
    registered = np.array(sorted(reconstruction.reg_image_ids()), dtype=np.int64)
    per_track = tracks.lengths_in(registered)
    total = int(per_track[per_track >= 2].sum())
    subset = pycolmap.Reconstruction(reconstruction)
    for point_id in list(subset.point3D_ids()):
        subset.delete_point3D(point_id)
    add_tracks(subset, tracks, longest_tracks(tracks, registered, per_image))
    held = subset.compute_num_observations()
    logger.info("longest tracks of the correspondence graph: %d points (%d observations of %d)",
                subset.num_points3D(), held, total)
    return subset, held / max(total, 1)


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


def capped_adjustment(
    reconstruction: pycolmap.Reconstruction, subset: pycolmap.Reconstruction,
    cache: pycolmap.DatabaseCache, *, rounds: int, max_change: float,
    mapper_options: pycolmap.IncrementalMapperOptions,
    adjust: Callable[[pycolmap.IncrementalMapper, pycolmap.Reconstruction], bool],
) -> int:
    """Rounds of bundle adjustment and filtering on ``subset`` (a copy of ``reconstruction``
    with each image's longest tracks, :func:`positioning_subset`), then its poses and
    intrinsics copied to ``reconstruction``, whose points are left as they were (stale: the
    caller triangulates them again).

    COLMAP's global mapper runs its bundle adjustment rounds on a capped set of tracks and
    triangulates every track once, after them: a Ceres iteration costs a pass over every
    observation, and far fewer points fix the poses. The rounds stop once one filtered fewer
    than ``max_change`` of the subset's observations, after at most ``rounds``. ``adjust`` is
    one global bundle adjustment (:class:`~.adjustment.GlobalAdjustment`).

    Returns
    -------
    int
        The rounds run; 0 when the first did not give a usable solution (``reconstruction``
        is then untouched).
    """
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(subset)
    done = 0
    for index in range(rounds):
        before = subset.compute_num_observations()
        with signals_kept():
            usable = adjust(mapper, subset)
        if not usable and not index:
            break
        done += 1
        filtered = mapper.filter_points(mapper_options)
        logger.info("capped bundle adjustment round %d: %d points, %d observations (%d "
                    "filtered), mean error %.3f px", done, subset.num_points3D(),
                    subset.compute_num_observations(), filtered,
                    subset.compute_mean_reprojection_error())
        if not usable or filtered < max_change * before:
            break
    mapper.end_reconstruction(False)
    if not done:
        logger.warning("the capped bundle adjustment failed; the full rounds start without it")
        return 0
    for frame_id in reconstruction.reg_frame_ids():
        reconstruction.frame(frame_id).rig_from_world = subset.frame(frame_id).rig_from_world
    for camera_id in subset.cameras:
        reconstruction.camera(camera_id).params = subset.camera(camera_id).params
    return done
