"""Posed models to refined reconstructions (seed Table 1, after the locations): pycolmap's
triangulator and bundle adjustment on the rotations and centres the numerical stages found.

Poses cam_from_world = [R | -R c] go into a ``pycolmap.Reconstruction`` loaded from a
``pycolmap.DatabaseCache``; the triangulator makes tracks from the database's inlier matches of
the pairs the caller names (the mapper: every verified pair); rounds of robust bundle
adjustment, filtering of high-error observations and retriangulation follow; the model is
normalised. The input database is never written: the cache is read from a private, pruned
copy.

The options are the refinement fields of :class:`colmap_sdr.pipeline.options.MapperOptions`
(:class:`~.settings.RefineSettings`; bundle adjustment's own options and solver choice are in
:mod:`.adjustment`); stage timing is the caller's (``timer``), so this module knows nothing of
the pipeline.
"""

from __future__ import annotations

import contextlib
import logging
import sqlite3
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap
from tqdm import tqdm

from ..core.rigs import RigCalibration
from .adjustment import (
    GlobalAdjustment,
    bundle_adjustment_options,
    dense_covisibility,
    incremental_mapper_options,
    iterative_schur,
)
from .signals import signals_kept
from .scratch import copy_database, scratch_directory
from .positioning import (
    capped_adjustment,
    position_with_points,
    positioning_subset,
    tracks_subset,
)
from .resection import deregister_weak_frames, register_by_resection
from .rigs import apply_rig_calibration
from .settings import RefineSettings

logger = logging.getLogger(__name__)

Timer = Callable[[str], contextlib.AbstractContextManager]


def untimed(name: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext()


def _progress(iterable=None, **kwargs):
    """A tqdm bar when INFO logging is on and stderr is a terminal (tqdm's disable=None)."""
    return tqdm(iterable, disable=None if logger.isEnabledFor(logging.INFO) else True, **kwargs)


def _restrict_pairs(database_path: Path, keep_image_pairs: np.ndarray) -> None:
    """Delete every two-view geometry but ``keep_image_pairs`` (COLMAP image id pairs).

    Works on the private copy only: pycolmap builds its correspondence graph, hence the tracks,
    from the ``two_view_geometries`` table, and the rotation-outlier pairs must not feed it.
    """
    pair_ids = [
        (int(pycolmap.image_pair_to_pair_id(int(a), int(b))),) for a, b in keep_image_pairs
    ]
    with sqlite3.connect(database_path) as connection:
        connection.execute("CREATE TEMP TABLE keep (pair_id INTEGER PRIMARY KEY)")
        connection.executemany("INSERT OR IGNORE INTO keep VALUES (?)", pair_ids)
        connection.execute(
            "DELETE FROM two_view_geometries WHERE pair_id NOT IN (SELECT pair_id FROM keep)"
        )
    connection.close()


def load_database_cache(
    database_path: Path, keep_image_pairs: np.ndarray, image_names: Iterable[str]
) -> pycolmap.DatabaseCache:
    """pycolmap's in-memory database (cameras, images, correspondence graph) of the named images,
    with the correspondences of the pairs ``keep_image_pairs`` (COLMAP image id pairs) only.

    The cache holds everything in memory; the private copy it was read from is deleted.
    """
    with scratch_directory("colmap_sdr_mapper_") as folder:
        copy = copy_database(database_path, Path(folder))
        _restrict_pairs(copy, keep_image_pairs)
        with pycolmap.Database.open(copy) as database:
            cache_options = pycolmap.DatabaseCacheOptions()
            cache_options.ignore_watermarks = True
            cache_options.image_names = set(image_names)
            return pycolmap.DatabaseCache.create(database, cache_options)


def posed_reconstruction(
    cache: pycolmap.DatabaseCache, image_ids: np.ndarray, rotations: np.ndarray,
    centres: np.ndarray, rig_calibration: RigCalibration | None = None,
) -> pycolmap.Reconstruction:
    """All of the cache's rigs, cameras, frames and images, the frames of ``image_ids`` posed
    and registered with cam_from_world = [R | -R c] (rotations (k, 3, 3), centres (k, 3)),
    after the estimated sensor poses of ``rig_calibration`` are set in the rigs."""
    reconstruction = pycolmap.Reconstruction()
    reconstruction.load(cache)
    if rig_calibration is not None:
        apply_rig_calibration(reconstruction, rig_calibration)
    frame_ids = set()
    for image_id, rotation, centre in zip(image_ids, rotations, centres):
        image = reconstruction.image(int(image_id))
        if image.frame_id in frame_ids:
            # A rig frame is posed by its first image; the rig calibration places the others.
            continue
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        reconstruction.frame(image.frame_id).set_cam_from_world(image.camera_id, cam_from_world)
        frame_ids.add(image.frame_id)
    for frame_id in sorted(frame_ids):
        reconstruction.register_frame(frame_id)
    return reconstruction


def _triangulate_all(mapper: pycolmap.IncrementalMapper, reconstruction: pycolmap.Reconstruction,
                     triangulator: pycolmap.IncrementalTriangulatorOptions) -> None:
    """Tracks of every registered image, completed and merged."""
    for image_id in _progress(sorted(reconstruction.reg_image_ids()), desc="triangulate"):
        mapper.triangulate_image(triangulator, image_id)
    mapper.complete_and_merge_tracks(triangulator)
    logger.info("triangulation: %d points, %d observations", reconstruction.num_points3D(),
                reconstruction.compute_num_observations())


def _observation_share(subset: pycolmap.Reconstruction,
                       reconstruction: pycolmap.Reconstruction) -> float:
    """The share of ``reconstruction``'s observations that its track subset holds."""
    return subset.compute_num_observations() / max(reconstruction.compute_num_observations(), 1)


def _first_tracks(mapper: pycolmap.IncrementalMapper, cache: pycolmap.DatabaseCache,
                  reconstruction: pycolmap.Reconstruction, options: RefineSettings,
                  reposition: pycolmap.PoseGraph | None, reposition_from_model: bool,
                  adjust: GlobalAdjustment, first: pycolmap.IncrementalTriangulatorOptions,
                  triangulator: pycolmap.IncrementalTriangulatorOptions,
                  timer: Timer) -> pycolmap.IncrementalMapper:
    """The tracks before the full rounds (:func:`triangulate_and_refine`): triangulated from
    the located poses with the loose thresholds ``first``, or the centres solved again from the
    points (``reposition``; from random centres, on the tracks of its pairs only); then the
    capped rounds on each image's longest tracks, and every track triangulated again from the
    poses they gave (``triangulator``). The mapper the rounds go on with."""
    mapper_options = adjust.mapper_options
    subset = None  # the points fixing the poses before the full rounds
    share = 1.0  # of all the observations that subset holds
    if reposition is not None and not reposition_from_model:
        # A random start ignores the poses: the tracks come from the correspondence graph,
        # and every track is triangulated once, from the solved poses.
        with timer("positioning"):
            # The pose graph's pairs, those the rotation averaging kept: with no pose yet to
            # check a track against, a rejected pair's wrong matches would join it.
            subset, share = tracks_subset(reconstruction, cache,
                                          options.positioning_tracks_per_image,
                                          set(reposition.edges.keys()))
            subset = position_with_points(reconstruction, subset, reposition,
                                          from_model=False, random_seed=options.random_seed)
    if subset is None:
        with timer("triangulation"):
            _triangulate_all(mapper, reconstruction, first)
        if reposition is not None and reposition_from_model:
            with timer("positioning"):
                subset = positioning_subset(reconstruction, options.positioning_tracks_per_image)
                share = _observation_share(subset, reconstruction)
                subset = position_with_points(reconstruction, subset, reposition,
                                              from_model=True, random_seed=options.random_seed)
    # The tracks to triangulate (again), from the new poses, before the full rounds: the loose
    # thresholds while the poses are not yet adjusted.
    again = first if subset is not None else None
    if options.ba_tracks_per_image and options.ba_refinements:
        if subset is None or options.ba_tracks_per_image != options.positioning_tracks_per_image:
            if subset is not None and not reconstruction.num_points3D():
                # The points are the positioning's: triangulate them from its poses first.
                with timer("triangulation"):
                    _triangulate_all(mapper, reconstruction, first)
            subset = positioning_subset(reconstruction, options.ba_tracks_per_image)
            share = _observation_share(subset, reconstruction)
        if share > options.ba_tracks_max_share:
            # Rounds on most of the observations cost what full ones do (measured on dino:
            # two thirds, 25 s more, the same model).
            logger.info("capped rounds skipped: the longest tracks hold %.0f %% of the "
                        "observations", 100 * share)
        else:
            with timer("bundle_adjustment"):
                if capped_adjustment(reconstruction, subset, cache,
                                     rounds=options.ba_refinements,
                                     max_change=options.ba_max_refinement_change,
                                     mapper_options=mapper_options, adjust=adjust):
                    again = triangulator
    if again is not None:
        # The cameras moved (the points solved with them were a subset): the tracks are
        # triangulated again from the new poses, by a fresh mapper on the cleared model.
        mapper.end_reconstruction(False)
        for point_id in list(reconstruction.point3D_ids()):
            reconstruction.delete_point3D(point_id)
        mapper = pycolmap.IncrementalMapper(cache)
        mapper.begin_reconstruction(reconstruction)
        with timer("triangulation"):
            _triangulate_all(mapper, reconstruction, again)
    return mapper


def _adjustment_rounds(mapper: pycolmap.IncrementalMapper,
                       reconstruction: pycolmap.Reconstruction, options: RefineSettings,
                       adjust: GlobalAdjustment,
                       triangulator: pycolmap.IncrementalTriangulatorOptions,
                       candidates: set[int], timer: Timer) -> tuple[GlobalAdjustment, bool]:
    """The full rounds of :func:`triangulate_and_refine`: bundle adjustment, tracks,
    filtering, weak frames out and resection of ``candidates`` (updated in place), until a
    round changes too little or the rounds run out. The adjustment the last round used (the
    iterative one on a dense model), and whether the model as it stands is adjusted."""
    mapper_options, ba_options = adjust.mapper_options, adjust.ba_options
    # Rounds that register images but would exceed ba_refinements: at most this many.
    extra_rounds = options.max_resection_rounds
    adjusted = False  # the model as it stands has been bundle-adjusted
    round_index = 0
    bar = _progress(total=options.ba_refinements, desc="bundle adjustment")
    while round_index < options.ba_refinements + extra_rounds:
        with timer("bundle_adjustment"):
            before = reconstruction.compute_num_observations()
            with signals_kept():
                converged = adjust(mapper, reconstruction)
            round_index += 1
            bar.update()
            if not converged:
                logger.warning("bundle adjustment round %d did not converge", round_index)
            changed = mapper.complete_and_merge_tracks(triangulator)
            changed += mapper.retriangulate(triangulator)
            changed += mapper.filter_points(mapper_options)
        if options.min_image_observations or options.min_image_observed_fraction:
            weak = deregister_weak_frames(mapper, options.min_image_observations,
                                          options.min_image_observed_fraction)
            candidates.update(weak)
            changed += len(weak)
        added = 0
        if candidates - set(reconstruction.reg_image_ids()):
            with timer("resection"):
                added = register_by_resection(mapper, candidates, mapper_options, ba_options,
                                              triangulator)
        logger.info(
            "bundle adjustment round %d: %d points, %d observations (%d changed), "
            "mean error %.3f px%s", round_index, reconstruction.num_points3D(),
            reconstruction.compute_num_observations(), changed,
            reconstruction.compute_mean_reprojection_error(),
            f"; {added} image(s) registered by resection" if added else "",
        )
        if round_index == 1 and dense_covisibility(reconstruction, options):
            # The later rounds start near the minimum: a few steps each, where conjugate
            # gradients on the reduced camera system cost a fraction of a sparse
            # Cholesky of a nearly dense one (dino, 363 images, 58 % of the pairs
            # covisible by the sample after round 1: 8.5 s of bundle adjustment against
            # 13.0 s, 1.530 mm against 1.532). The first round, from the positioning,
            # takes more steps than CG pays for (dino: 6.1 s against 4.2 s); on a street's
            # banded system, or a few dozen images, the direct solvers win.
            adjust = replace(adjust, ba_options=iterative_schur(ba_options))
        settled = bool(before) and changed / before < options.ba_max_refinement_change
        adjusted = settled and not added
        if adjusted or (round_index >= options.ba_refinements and not added):
            break
    bar.close()
    return adjust, adjusted


def triangulate_and_refine(
    cache: pycolmap.DatabaseCache,
    reconstruction: pycolmap.Reconstruction,
    options: RefineSettings,
    *,
    candidates: Iterable[int] = (),
    reposition: pycolmap.PoseGraph | None = None,
    reposition_from_model: bool = False,
    pose_priors: Iterable[pycolmap.PosePrior] = (),
    rig_calibration: RigCalibration | None = None,
    timer: Timer = untimed,
) -> set[int]:
    """Tracks, triangulation and rounds of robust bundle adjustment, in place, with the images
    ``candidates`` that see enough of the model's points registered by resection between the
    rounds; last, the database's unregistered frames and images,
    and unused cameras, are dropped.

    Each round is one global bundle adjustment, then track completion and merging,
    retriangulation, filtering, the frames left with fewer than ``min_image_observations``
    observations or ``min_image_observed_fraction`` of the points they see taken out of the
    model (:func:`~.resection.deregister_weak_frames`; they join the candidates), and
    resection (:func:`~.resection.register_by_resection`): an image registered there is
    adjusted with its neighbours, then with the whole model by the next round. The rounds stop
    early once a round changed fewer than ``ba_max_refinement_change`` of the observations and
    registered no image. Images still
    being added when the ``ba_refinements`` rounds are spent get up to ``max_resection_rounds``
    more rounds. From the second round on, a model of ``ba_iterative_min_images`` or more
    whose image pairs are at least ``ba_iterative_min_covisible_share`` covisible solves each
    step by Ceres's iterative Schur (:func:`~.adjustment.dense_covisibility`).

    With ``reposition`` (the model's pose graph), the centres are solved again from the tracks
    after triangulation (:func:`position_with_points`, from the model's centres and points
    with ``reposition_from_model``), for location problems the SDR leaves ill-posed or
    unfinished. From random centres, the positioning's tracks come from the pose graph's pairs
    only, as GLOMAP's come from the pairs its rotation averaging kept; the triangulator, from
    poses, checks every track it makes, so the rounds use all of the cache's pairs.

    With ``ba_tracks_per_image``, rounds of bundle adjustment on each image's longest tracks
    come first (:func:`~.positioning.capped_adjustment`, on the positioning's subset when
    there was one of that size; only when those tracks hold at most ``ba_tracks_max_share``
    of the observations), then every track is triangulated again from their poses and the
    full rounds follow.

    With ``pose_priors`` (position priors in the model's frame, which the location stage made
    metric), every global bundle adjustment holds the centres to them and the model is not
    normalised: it stays metric and in the priors' frame.

    ``timer(name)`` wraps the "triangulation", "positioning", "bundle_adjustment" and
    "resection" steps. With
    ``options.random_seed`` (not -1) every RANSAC is seeded (the triangulator's and mapper's
    ``random_seed``) and so is the generator of this thread.

    Returns
    -------
    set of int
        The image ids of ``candidates`` registered in the refined model.
    """
    if options.random_seed >= 0:
        pycolmap.set_random_seed(options.random_seed)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(reconstruction)
    ba_options = bundle_adjustment_options(options)
    metric_rig = False
    if rig_calibration is not None:
        # Estimated poses are refined; known ones only when asked (co-located sensors, which
        # fix no scale, are held too: the model is then normalised as without rigs).
        refine = bool(rig_calibration.estimated.any()) or options.ba_refine_sensor_from_rig
        ba_options.refine_sensor_from_rig = refine
        metric_rig = rig_calibration.metric and not refine
    adjust = GlobalAdjustment(incremental_mapper_options(options), ba_options,
                              tuple(pose_priors), options.prior_stddev_m, metric_rig)
    first, triangulator = _triangulator_options(options)
    mapper = _first_tracks(mapper, cache, reconstruction, options, reposition,
                           reposition_from_model, adjust, first, triangulator, timer)
    candidates = set(map(int, candidates))
    adjust, adjusted = _adjustment_rounds(mapper, reconstruction, options, adjust, triangulator,
                                          candidates, timer)
    _finish(mapper, reconstruction, options, adjust, adjusted, timer)
    return {i for i in candidates if reconstruction.exists_image(i)
            and reconstruction.image(i).has_pose}


def _triangulator_options(options: RefineSettings) -> tuple[
        pycolmap.IncrementalTriangulatorOptions, pycolmap.IncrementalTriangulatorOptions]:
    """The triangulator's options for the first tracks (loose angles) and for the rest."""
    triangulator = options.triangulator_options()
    # The SDR poses are not yet refined: accept rays a few degrees off for the first tracks.
    loose = max(options.initial_max_angle_error_deg, triangulator.create_max_angle_error)
    first = options.triangulator_options(
        create_max_angle_error=loose, continue_max_angle_error=loose
    )
    return first, triangulator


def _finish(mapper: pycolmap.IncrementalMapper, reconstruction: pycolmap.Reconstruction,
            options: RefineSettings, adjust: GlobalAdjustment, adjusted: bool,
            timer: Timer) -> None:
    """After the rounds: a last adjustment unless the model as it stands is adjusted
    (``adjusted``), the frames filtered, the model normalised (without pose priors) and the
    mapper ended."""
    mapper_options = adjust.mapper_options
    if options.ba_refinements and not adjusted:
        # The last round's filtering, new tracks or images moved the minimum: polish, so that
        # the reported errors are of a bundle-adjusted model.
        with timer("bundle_adjustment"), signals_kept():
            adjust(mapper, reconstruction)
            mapper.filter_points(mapper_options)
    mapper.filter_frames(mapper_options)
    if not adjust.metric:
        reconstruction.normalize()
    mapper.end_reconstruction(False)
    reconstruction.tear_down()
