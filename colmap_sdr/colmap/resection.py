"""Resection between the rounds of bundle adjustment: the images the global stages left out,
and the frames a round shows to be misplaced, registered against the model's points as
COLMAP's incremental mapper registers its next images."""

from __future__ import annotations

import logging

import pycolmap

logger = logging.getLogger(__name__)

# Local bundle adjustment after each resection: COLMAP's ba_local_max_refinements and
# ba_local_max_refinement_change.
LOCAL_REFINEMENTS = 2
LOCAL_MAX_REFINEMENT_CHANGE = 0.001


def deregister_weak_frames(
    mapper: pycolmap.IncrementalMapper, min_observations: int, min_observed_fraction: float
) -> list[int]:
    """Take out of the model every registered frame whose images hold fewer than
    ``min_observations`` observations together, or observe less than ``min_observed_fraction``
    of the model's points their matches see; returns the ids of their images.

    Such a frame's pose disagrees with its tracks: bundle adjustment and filtering removed
    what it saw (measured on a 500-frame synthetic street: 14 cameras the distributed SDR
    misplaced kept 2 to 15 of their 700 observations and held their neighbours out of
    resection; a misplaced camera at a corner kept 315 of the 520 points it sees, where every
    well-placed one kept at least 97 %). Out of the model, resection can register it again
    from its neighbours' points; both thresholds are those resection itself applies.
    """
    reconstruction = mapper.reconstruction
    observations = mapper.observation_manager
    weak = []
    for frame_id in list(reconstruction.reg_frame_ids()):
        image_ids = [data.id for data in reconstruction.frame(frame_id).image_ids]
        observed = sum(reconstruction.image(i).num_points3D for i in image_ids)
        visible = sum(observations.num_visible_points3D(i) for i in image_ids)
        if observed < min_observations or observed < min_observed_fraction * visible:
            observations.deregister_frame(frame_id)
            weak += image_ids
    if weak:
        logger.info("%d image(s) with fewer than %d observations or %.0f %% of the points they "
                    "see taken out of the model, offered to resection", len(weak),
                    min_observations, 100 * min_observed_fraction)
    return weak


def register_by_resection(
    mapper: pycolmap.IncrementalMapper,
    candidates: set[int],
    mapper_options: pycolmap.IncrementalMapperOptions,
    ba_options: pycolmap.BundleAdjustmentOptions,
    triangulator: pycolmap.IncrementalTriangulatorOptions,
) -> int:
    """Register the unregistered images of ``candidates`` that see the model's points, as COLMAP's
    incremental mapper registers its next images: absolute pose by RANSAC on the 2D-3D matches
    of their tracks, refined (``abs_pose_*`` of ``mapper_options``: 30 inliers, 25 %); their
    tracks are then triangulated and the image adjusted with its neighbours (local bundle
    adjustment, COLMAP's two refinements). The best-ranked image goes first and the rest are
    ranked again after each registration: an image's new tracks make its neighbours visible,
    so a chain of images off the model's edge is registered in one call. The caller
    bundle-adjusts the whole model.

    Returns
    -------
    int
        Images registered (some may be dropped again by the final frame filter).
    """
    reconstruction = mapper.reconstruction
    added = 0
    registered = True
    while registered:
        registered = False
        # Best first: pycolmap ranks unregistered images by how many of the model's points
        # they see, and how spread in the image; an image is tried at most max_reg_trials
        # times (3), so the loop ends.
        for image_id in mapper.find_next_images(mapper_options, False):
            if image_id not in candidates or reconstruction.image(image_id).has_pose:
                continue
            if mapper.register_next_image(mapper_options, image_id):
                mapper.triangulate_image(triangulator, image_id)
                mapper.iterative_local_refinement(
                    LOCAL_REFINEMENTS, LOCAL_MAX_REFINEMENT_CHANGE, mapper_options, ba_options,
                    triangulator, image_id)
                added += 1
                registered = True
                break
    if added:
        logger.info("resection: %d images registered, %d in the model", added,
                    reconstruction.num_reg_images())
    return added
