"""Every located model to a refined reconstruction in one call: the mapper's stage 6 as the
refinement's child process runs it (:mod:`colmap_sdr.colmap.child`).

The call gets a :class:`RefinementJob` (arrays and :class:`~.settings.RefineSettings` only, so
the child imports pycolmap and numpy, not the numerical stages) and returns a
:class:`RefinementOutcome` of :class:`RefinedModel` objects. Models go largest first; each then
registers by resection every image with verified pairs that no larger model holds
(``register_left_out``). A smaller model keeps only its images no larger model registered, and is
merged (dropped) when fewer than ``min_num_images`` remain.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pycolmap

from ..core.rigs import RigCalibration
from ..core.timing import StageTimer
from .images import header_size_px
from .positioning import pose_graph
from .model_refinement import (
    load_database_cache,
    posed_reconstruction,
    triangulate_and_refine,
)
from .settings import RefineSettings

__all__ = ["ModelToRefine", "RefinedModel", "RefinementJob", "RefinementOutcome",
           "extract_colors", "refine_models"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ModelToRefine:
    """One located model as the refinement reads it: its cameras and their centres (the
    arrays of the mapper's ``LocatedModel``)."""

    nodes: np.ndarray  # (k,) sorted node ids
    centres: np.ndarray  # (k, 3)
    # Solve the centres again from the tracks first (decided by the stage that located them).
    reposition: bool = False
    # Start that solve from ``centres`` and their triangulated points (centres in general
    # position, the solve only unfinished or uncertified) rather than from random ones (nearly
    # collinear centres, whose spacing along the line the SDR could not fix).
    reposition_from_centres: bool = False
    # The rotation from the rotations' frame to the centres' (the priors' frame when position
    # priors made the centres metric), and those priors: every bundle adjustment holds the
    # centres of prior_nodes to them, and the model is not normalised.
    frame_rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    prior_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    prior_positions_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    prior_covariances_m2: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    # The sensor poses of its rigs (estimated ones set before posing; held when metric), None
    # without rigs of several sensors.
    rig_calibration: RigCalibration | None = None


@dataclass(frozen=True)
class RefinementJob:
    """What the refinement reads besides the database: nodes are view-graph nodes, node ``k``
    the image ``image_ids[k]``."""

    database_path: Path
    image_path: Path  # for point colours
    image_ids: np.ndarray  # (n,) COLMAP image ids
    image_names: tuple[str, ...]  # (n,)
    rotations: np.ndarray  # (n, 3, 3) cam_from_world, NaN where none
    track_pairs: np.ndarray  # (p, 2) node pairs whose inlier matches make the tracks
    # Rotation-inlier pairs with their relative poses cam2_from_cam1 and inlier counts, for
    # repositioning (their matches alone make the tracks of a positioning from random
    # centres).
    pose_pairs: np.ndarray  # (q, 2)
    relative_rotations: np.ndarray  # (q, 3, 3)
    relative_translations: np.ndarray  # (q, 3)
    num_inliers: np.ndarray  # (q,)
    models: tuple[ModelToRefine, ...]  # largest first
    settings: RefineSettings


@dataclass(frozen=True)
class RefinedModel:
    """One output model: the refined reconstruction and the located model it came from."""

    reconstruction: pycolmap.Reconstruction
    model_index: int  # into RefinementJob.models (the location stage's models)
    # Nodes posed by the location stage (the located ones a larger model had not registered),
    # and nodes registered by resection, both as the refined model holds them.
    located_nodes: np.ndarray
    resected_nodes: np.ndarray
    # Registered images found in the image folder for the point colours; None when colours
    # were not asked for (extract_colors off).
    num_color_images: int | None = None


@dataclass(frozen=True)
class RefinementOutcome:
    """The output models, largest first, and where the other located cameras went."""

    models: tuple[RefinedModel, ...]
    registered: np.ndarray  # (k,) nodes registered in some model, sorted
    merged: np.ndarray  # nodes of models merged into larger ones that those did not take
    # Per refinement step ("database_cache", "triangulation", "positioning",
    # "bundle_adjustment", "resection", "colors"), for the caller's timer: the refinement may
    # run in another process.
    seconds: dict[str, float]


def _reposition_graph(job: RefinementJob, nodes: np.ndarray) -> pycolmap.PoseGraph:
    inside = np.isin(job.pose_pairs, nodes).all(axis=1)
    return pose_graph(job.image_ids[job.pose_pairs[inside]], job.relative_rotations[inside],
                      job.relative_translations[inside], job.num_inliers[inside])


def _pose_priors(cache: pycolmap.DatabaseCache, image_ids: np.ndarray,
                 model: ModelToRefine) -> list[pycolmap.PosePrior]:
    """pycolmap's position priors of the model's prior nodes, Cartesian in its frame."""
    priors = []
    for node, position, covariance in zip(model.prior_nodes, model.prior_positions_m,
                                          model.prior_covariances_m2):
        image_id = int(image_ids[node])
        if not cache.exists_image(image_id):
            continue
        prior = pycolmap.PosePrior()
        prior.corr_data_id = cache.image(image_id).data_id
        prior.position = position
        if np.all(np.isfinite(covariance)):
            prior.position_covariance = covariance
        prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
        priors.append(prior)
    return priors


def extract_colors(reconstruction: pycolmap.Reconstruction, image_path: Path, *,
                   timer: StageTimer) -> int:
    """Colour the points from the image folder; returns how many of the model's registered
    images were found there at the size their camera says (0: nothing done, pycolmap would
    warn once per missing one). A point seen only in images missing, or of another size (a
    folder of other pictures under the same names), stays black."""
    posed = [image for image in reconstruction.images.values() if image.has_pose]
    missing, resized = [], []
    for image in posed:
        if not (image_path / image.name).is_file():
            missing.append(image.name)
            continue
        camera = reconstruction.cameras[image.camera_id]
        size = header_size_px(image_path / image.name)
        if size is not None and size != (camera.width, camera.height):
            resized.append(f"{image.name} {size[0]}x{size[1]} against {camera.width}x"
                           f"{camera.height}")
    found = len(posed) - len(missing) - len(resized)
    for unusable, why in ((missing, "are not in"), (resized, "are of another size in")):
        if unusable:
            logger.warning("point colours: %d of the model's %d images %s %s (%s%s); the "
                           "points seen only in those are black", len(unusable), len(posed),
                           why, image_path, ", ".join(unusable[:3]),
                           ", ..." if len(unusable) > 3 else "")
    if found:
        with timer("colors"):
            reconstruction.extract_colors_for_all_images(str(image_path))
    return found


def refine_models(job: RefinementJob) -> RefinementOutcome:
    """Posed, triangulated, bundle-adjusted and resection-extended reconstructions of the job's
    models, largest first; a model left with fewer than ``min_num_images`` registered images is
    dropped. The same call in this process or in the refinement's child process.

    Parameters
    ----------
    job : RefinementJob

    Returns
    -------
    RefinementOutcome
        With the seconds of each refinement step (each also logged as it ends).
    """
    timer = StageTimer()
    settings = job.settings
    num_nodes = job.image_ids.shape[0]
    ids = job.image_ids
    in_model = np.zeros(num_nodes, dtype=bool)
    for model in job.models:
        in_model[model.nodes] = True
    has_pair = np.zeros(num_nodes, dtype=bool)
    has_pair[job.track_pairs.ravel()] = True
    names = {job.image_names[k] for k in np.flatnonzero(has_pair | in_model)}
    with timer("database_cache"):
        cache = load_database_cache(job.database_path, ids[job.track_pairs], names)
    node_of = {int(image_id): k for k, image_id in enumerate(ids)}
    registered = np.zeros(num_nodes, dtype=bool)  # in an earlier (larger) model
    merged: list[int] = []
    refined = []
    for index, model in enumerate(job.models):
        keep = ~registered[model.nodes]
        nodes = model.nodes[keep]
        if nodes.size < settings.min_num_images:
            logger.info("a %d-camera model joined the larger models by resection (%d of its "
                        "cameras left); merged", model.nodes.size, nodes.size)
            merged += nodes.tolist()
            continue
        # cam_from_world R_i of the rotations' frame is R_i F^T in the centres' (F maps the
        # first to the second).
        rotations = job.rotations[nodes] @ model.frame_rotation.T
        reconstruction = posed_reconstruction(cache, ids[nodes], rotations, model.centres[keep],
                                              model.rig_calibration)
        candidates = ()
        if settings.register_left_out:
            free = has_pair & ~registered
            free[nodes] = False
            candidates = ids[free]
        reposition = _reposition_graph(job, nodes) if model.reposition else None
        resected = triangulate_and_refine(
            cache, reconstruction, settings, candidates=candidates, reposition=reposition,
            reposition_from_model=model.reposition_from_centres,
            pose_priors=_pose_priors(cache, ids, model),
            rig_calibration=model.rig_calibration, timer=timer)
        if reconstruction.num_reg_images() < settings.min_num_images:
            logger.warning(
                "a %d-camera model kept only %d images after bundle adjustment; dropped",
                nodes.size, reconstruction.num_reg_images(),
            )
            continue
        num_color_images = (extract_colors(reconstruction, job.image_path, timer=timer)
                            if settings.extract_colors else None)
        held = np.array(sorted(node_of[i] for i in reconstruction.reg_image_ids()), dtype=np.int64)
        registered[held] = True
        # Resection registers a rig's frame whole: its images without a pair of their own
        # come with the ones resected.
        resected_nodes = np.union1d(
            np.array(sorted(node_of[i] for i in resected), dtype=np.int64),
            np.setdiff1d(held, nodes))
        refined.append(RefinedModel(
            reconstruction=reconstruction, model_index=index,
            located_nodes=np.setdiff1d(np.intersect1d(held, nodes), resected_nodes),
            resected_nodes=resected_nodes, num_color_images=num_color_images,
        ))
    return RefinementOutcome(models=tuple(refined), registered=np.flatnonzero(registered),
                             merged=np.array(merged, dtype=np.int64), seconds=timer.seconds)
