"""Bundle adjustment's linear solver after the first round (issue 25): a large model whose image
pairs mostly see common points solves the later rounds iteratively; the switch reads the
covisible share of the model's image pairs."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import pycolmap
import pytest

from colmap_sdr.colmap.adjustment import covisible_share, iterative_schur
from colmap_sdr.pipeline.mapper import run_mapper

from helpers import errors, mapper_options, synthesize_database


def _windowed(reconstruction: pycolmap.Reconstruction, width: int) -> pycolmap.Reconstruction:
    """A copy where point k keeps only its observations in ``width`` consecutive images
    (starting at image k mod n): a banded covisibility, as a street's."""
    model = pycolmap.Reconstruction(reconstruction)
    for point_id in list(model.point3D_ids()):
        model.delete_point3D(point_id)
    images = sorted(model.reg_image_ids())
    for k, point in enumerate(reconstruction.points3D.values()):
        window = {images[(k + offset) % len(images)] for offset in range(width)}
        track = pycolmap.Track()
        for element in point.track.elements:
            if element.image_id in window:
                track.add_element(element.image_id, element.point2D_idx)
        if track.length() >= 2:
            model.add_point3D(point.xyz, track)
    return model


def _pairs_by_brute_force(model: pycolmap.Reconstruction) -> float:
    registered = sorted(model.reg_image_ids())
    pairs = set()
    for point in model.points3D.values():
        seen = sorted({element.image_id for element in point.track.elements})
        pairs.update(itertools.combinations(seen, 2))
    n = len(registered)
    return 2 * len(pairs) / (n * (n - 1))


def test_covisible_share_counts_the_pairs_that_see_a_common_point(tmp_path):
    truth = synthesize_database(tmp_path / "database.db", relative_pose=True, num_frames=12)
    banded = _windowed(truth, width=3)
    exact = _pairs_by_brute_force(banded)
    # Windows of 3 on a cycle of 12 images: each image shares points with 4 others.
    assert exact == pytest.approx(4 / 11)
    assert covisible_share(banded, max_points=10**6) == pytest.approx(exact)
    # A sample of the points can only miss pairs: a lower bound.
    assert covisible_share(banded, max_points=5) <= exact
    assert covisible_share(truth, max_points=10**6) == pytest.approx(_pairs_by_brute_force(truth))


def test_iterative_schur_options_keep_the_rest():
    ba = pycolmap.BundleAdjustmentOptions()
    ba.ceres.solver_options.function_tolerance = 1e-4
    ba.refine_focal_length = False
    iterative = iterative_schur(ba)
    assert not iterative.ceres.auto_select_solver_type
    assert iterative.ceres.solver_options.linear_solver_type.name == "ITERATIVE_SCHUR"
    assert iterative.ceres.solver_options.preconditioner_type.name == "SCHUR_JACOBI"
    assert iterative.ceres.solver_options.function_tolerance == 1e-4
    assert not iterative.refine_focal_length
    # The original is not changed.
    assert ba.ceres.auto_select_solver_type


def test_iterative_later_rounds_recover_the_cameras(tmp_path, caplog):
    """The later rounds solved iteratively (the switch forced on a small model) give the
    cameras to the accuracy of the direct solver."""
    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=12, point2d_stddev_px=0.5)
    (tmp_path / "images").mkdir()
    base = {"extract_colors": False, "ba_max_refinement_change": 0.0}
    direct = run_mapper(path, tmp_path / "images", mapper_options(**base))
    with caplog.at_level(logging.INFO, logger="colmap_sdr"):
        iterative = run_mapper(path, tmp_path / "images", mapper_options(
            **base, ba_iterative_min_images=3, ba_iterative_min_covisible_share=0.0))
    assert "the later rounds solve iteratively" in caplog.text
    model = iterative.reconstructions[0]
    assert model.num_reg_images() == 12
    rotation, centre = errors(model, truth)
    direct_rotation, direct_centre = errors(direct.reconstructions[0], truth)
    assert np.median(centre) < 1.5 * np.median(direct_centre) + 1e-4
    assert np.median(rotation) < 1.5 * np.median(direct_rotation) + 1e-3
