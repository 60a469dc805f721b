"""No wrong answer called good (issue 27, part 2): a location problem whose lines do not fix
the locations, directions of any scale, duplicate images, point colours from a folder without
the images, and a camera with a non-finite or non-positive parameter."""

from __future__ import annotations

import numpy as np
import pytest

from colmap_sdr import LocationOptions, estimate_locations
from colmap_sdr.core.metrics import nrmse
from colmap_sdr.core.status import Status
from colmap_sdr.motion.rigidity import is_parallel_rigid

# ------------------------------------------------------------------------------------------
# locations: a unique answer or no SOLVED


def _cycle(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    truth = np.random.default_rng(seed).normal(size=(n, 3))
    edges = np.array([(i, (i + 1) % n) for i in range(n)])
    return edges, truth[edges[:, 0]] - truth[edges[:, 1]], truth


@pytest.mark.parametrize("options", [LocationOptions(), LocationOptions(solver="clarabel"),
                                     LocationOptions(method="ls")],
                         ids=["lowrank", "clarabel", "ls"])
def test_a_graph_that_is_not_parallel_rigid_is_not_solved(options):
    edges, directions, _ = _cycle(5)
    assert not is_parallel_rigid(5, edges, 3)
    result = estimate_locations(edges, directions, 5, options)
    assert result.status is Status.UNDETERMINED
    assert result.parallel_rigid is False
    assert "not parallel rigid" in result.message


def test_a_parallel_rigid_graph_says_so():
    truth = np.random.default_rng(1).normal(size=(6, 3))
    edges = np.array([(i, j) for i in range(6) for j in range(i + 1, 6)])
    result = estimate_locations(edges, truth[edges[:, 0]] - truth[edges[:, 1]])
    assert result.status is Status.SOLVED and result.certified
    assert result.parallel_rigid is True and result.message == ""
    assert nrmse(result.locations, truth) < 1e-4


@pytest.mark.parametrize("scale", [1e200, 1e-200, 1e-13])
def test_directions_of_any_length_give_the_same_locations(scale):
    truth = np.random.default_rng(2).normal(size=(6, 3))
    edges = np.array([(i, j) for i in range(6) for j in range(i + 1, 6)])
    directions = truth[edges[:, 0]] - truth[edges[:, 1]]
    reference = estimate_locations(edges, directions)
    result = estimate_locations(edges, directions * scale)
    assert result.status is Status.SOLVED and result.certified
    np.testing.assert_allclose(result.locations, reference.locations, atol=1e-6)
    assert nrmse(result.locations, truth) < 1e-4


@pytest.mark.parametrize(("value", "word"), [(np.inf, "not finite"), (np.nan, "not finite"),
                                             (0.0, "zero length")])
def test_non_finite_and_zero_directions_are_refused_by_name(value, word):
    edges, directions, _ = _cycle(5)
    directions[2] = value
    with pytest.raises(ValueError, match=rf"directions\[2\] .*{word}"):
        estimate_locations(edges, directions)


def test_integer_directions_are_solved_as_floats():
    points = np.random.default_rng(3).integers(-5, 6, size=(12, 3))
    edges = np.array([(i, j) for i in range(12) for j in range(i + 1, 12)
                      if np.any(points[i] != points[j])])
    directions = points[edges[:, 0]] - points[edges[:, 1]]
    as_int = estimate_locations(edges, directions)
    as_float = estimate_locations(edges, directions.astype(float))
    assert as_int.status is Status.SOLVED and as_int.seconds < 30
    np.testing.assert_array_equal(as_int.locations, as_float.locations)


# ------------------------------------------------------------------------------------------
# a camera with a non-finite or non-positive focal length is named, before any work


def _set_focal(database, value: float) -> None:
    import pycolmap

    with pycolmap.Database.open(database) as db:
        camera = db.read_all_cameras()[0]
        params = np.array(camera.params)
        params[camera.focal_length_idxs()[0]] = value
        camera.params = params
        db.update_camera(camera)


@pytest.mark.parametrize("value", [np.nan, np.inf, 0.0, -800.0])
def test_a_camera_with_a_bad_focal_length_is_named(mapper_project, tmp_path, value):
    from test_cli_reliability import mapper_args, one_sentence, run

    _set_focal(mapper_project, value)
    result = run(*mapper_args(mapper_project, tmp_path / "out"))
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr, "camera 1 ", "used by 8 images", "focal length")
    assert not (tmp_path / "out").exists()


def test_the_python_api_names_the_camera_too(mapper_project, tmp_path):
    from colmap_sdr.pipeline.mapper import run_mapper

    _set_focal(mapper_project, np.nan)
    with pytest.raises(ValueError, match="camera 1 .*focal length nan"):
        run_mapper(mapper_project, tmp_path)
