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


@pytest.mark.parametrize("options", [LocationOptions(), LocationOptions(method="ls")],
                         ids=["lowrank", "ls"])
@pytest.mark.parametrize("num_nodes", [8, 250], ids=["dense", "sparse"])
def test_cameras_on_one_line_are_not_solved(options, num_nodes):
    """A complete graph is parallel rigid, but at these directions (every camera on one line)
    each camera can slide along it: the certified optimum is one of many."""
    truth = np.zeros((num_nodes, 3))
    truth[:, 0] = np.random.default_rng(3).permutation(num_nodes)
    edges = np.array([(i, j) for i in range(num_nodes) for j in range(i + 1, num_nodes)
                      if num_nodes < 20 or j - i <= 4])
    assert is_parallel_rigid(num_nodes, edges, 3)
    result = estimate_locations(edges, truth[edges[:, 0]] - truth[edges[:, 1]], num_nodes, options)
    # The graph is rigid (the field says so, as the message does); these directions are not.
    assert result.status is Status.UNDETERMINED and result.parallel_rigid is True
    assert "a motion other than translation and scale keeps every line" in result.message


def test_cameras_near_one_line_are_solved():
    """A street: every camera within 2 % of the road's length off one line, still fixed."""
    rng = np.random.default_rng(4)
    truth = np.column_stack([np.arange(30.0), rng.normal(0, 0.6, 30), rng.normal(0, 0.3, 30)])
    edges = np.array([(i, j) for i in range(30) for j in range(i + 1, min(i + 6, 30))])
    result = estimate_locations(edges, truth[edges[:, 0]] - truth[edges[:, 1]])
    assert result.status is Status.SOLVED and result.parallel_rigid is True
    assert nrmse(result.locations, truth) < 1e-3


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
    with pytest.raises(ValueError, match="camera 1 .*focal length .* nan"):
        run_mapper(mapper_project, tmp_path)


# ------------------------------------------------------------------------------------------
# images that repeat another image are kept out of the global stages and posed beside their
# original by the refinement, and the rest is mapped right


@pytest.fixture(scope="module")
def copies_run(tmp_path_factory):
    """Seven rendered views of the demo scene with views 3, 4 and 5 replaced: 3 by a byte copy
    of view 0, 4 by view 1 with +-2 grey levels of noise (a re-encoded copy), 5 by view 2
    shifted by 15 x 8 px (a copy cut from a slightly different window)."""
    import pycolmap

    from colmap_sdr.colmap.demo_scene import synthesize_scene
    from colmap_sdr.pipeline.reconstruct import run_reconstruct

    images = tmp_path_factory.mktemp("copies") / "images"
    truth = synthesize_scene(images, num_images=7, random_seed=5)
    names = sorted(p.name for p in images.iterdir())
    (images / names[3]).write_bytes((images / names[0]).read_bytes())

    def pixels(k: int) -> np.ndarray:
        return pycolmap.Bitmap.read(images / names[k], as_rgb=True).to_array().astype(int)

    def write(k: int, array: np.ndarray) -> None:
        pycolmap.Bitmap.from_array(np.clip(array, 0, 255).astype(np.uint8)).write(images / names[k])

    write(4, pixels(1) + np.random.default_rng(0).integers(-2, 3, pixels(1).shape))
    shifted = np.zeros_like(pixels(2))
    shifted[8:, 15:] = pixels(2)[:-8, :-15]
    write(5, shifted)
    output = run_reconstruct(images, images.parent / "out")
    return names, truth, output


def test_copies_of_an_image_are_named_and_posed_beside_it(copies_run):
    names, _, output = copies_run
    mapper = output.report["mapper"]
    assert mapper["duplicate_images"] == [{"image_name": names[3], "duplicate_of": names[0]},
                                          {"image_name": names[4], "duplicate_of": names[1]},
                                          {"image_name": names[5], "duplicate_of": names[2]}]
    posed = {e["image_name"]: e["posed_by"] for e in mapper["posed_images"]}
    # Started at its original's pose (no line joins them), then bundle-adjusted.
    assert {posed[names[k]] for k in (3, 4, 5)} == {"original"}
    assert {posed[names[k]] for k in (0, 1, 2, 6)} == {"sdr"}
    model = output.reconstructions[0]
    centre = {image.name: image.projection_center() for image in model.images.values()}
    extent = np.ptp(np.array(list(centre.values())), axis=0).max()
    for copy, original in ((3, 0), (4, 1), (5, 2)):
        assert np.linalg.norm(centre[names[copy]] - centre[names[original]]) < 1e-3 * extent
    text = output.files["text"].read_text()
    assert "warning: 3 image(s) repeat another image (no baseline between them)" in text


def test_the_views_that_are_not_copies_are_posed_right(copies_run):
    from helpers import errors

    import pycolmap

    names, truth, output = copies_run
    model = output.reconstructions[0]
    assert model.num_reg_images() == 7
    # The truth of a copy is the view it replaced, not its original's: the four others.
    others = pycolmap.Reconstruction(model)
    for image in model.images.values():
        if image.name in (names[3], names[4], names[5]):
            others.deregister_frame(image.frame_id)
    rotation, centre = errors(others, truth)
    assert rotation.size == 4 and rotation.max() < 1.0 and np.median(centre) < 0.05
    report = output.report["mapper"]["models"][0]
    # Its baselines agree with the pairs' translations (the copies' pairs were not read).
    assert report["verdict"] == "good" and report["baseline_disagreement_deg"] < 10


# ------------------------------------------------------------------------------------------
# point colours from an image folder without (all) the images are counted and warned about


def test_an_image_folder_without_the_images_is_warned_about(mapper_run):
    import json

    _, output, result = mapper_run
    model = json.loads((output / "report.json").read_text())["mapper"]["models"][0]
    assert model["num_color_images"] == 0
    assert "point colours: 8 of the model's 8 images are not in" in result.stderr
    assert ("warning: model 0: only 0 of its 8 images were found in the image folder for the "
            "point colours; points seen only in the others are black (all of them)"
            in (output / "report.txt").read_text())


def test_a_folder_with_some_of_the_images_is_counted(mapper_project, tmp_path):
    import pycolmap

    from colmap_sdr.pipeline.mapper import run_mapper

    with pycolmap.Database.open(mapper_project) as db:
        names = sorted(image.name for image in db.read_all_images())
        camera = db.read_all_cameras()[0]
    images = tmp_path / "some"
    images.mkdir()
    grey = np.full((camera.height, camera.width, 3), 200, dtype=np.uint8)
    for name in names[:3]:
        pycolmap.Bitmap.from_array(grey).write(images / name)
    result = run_mapper(mapper_project, images)
    assert result.report.models[0].num_color_images == 3
    assert any("only 3 of its 8 images were found" in w for w in result.report.warnings)
    points = result.reconstructions[0].points3D.values()
    assert any(np.any(p.color > 0) for p in points)


def test_images_of_another_size_under_the_same_names_are_not_counted(mapper_project, tmp_path):
    """Other pictures under the database's names (another shoot, resized copies): their
    pixels are not where the keypoints were, so they colour nothing and are warned about."""
    import pycolmap

    from colmap_sdr.pipeline.mapper import run_mapper

    with pycolmap.Database.open(mapper_project) as db:
        names = sorted(image.name for image in db.read_all_images())
        camera = db.read_all_cameras()[0]
    images = tmp_path / "other"
    images.mkdir()
    for k, name in enumerate(names):
        shape = (camera.height + 16, camera.width + 32) if k < 5 else (camera.height, camera.width)
        pycolmap.Bitmap.from_array(np.full((*shape, 3), 200, dtype=np.uint8)).write(images / name)
    result = run_mapper(mapper_project, images)
    assert result.report.models[0].num_color_images == 3
    assert any("only 3 of its 8 images were found" in w for w in result.report.warnings)


def test_a_folder_of_copies_of_one_image_is_one_sentence(scene_images, tmp_path):
    from test_cli_reliability import one_sentence, run

    images = tmp_path / "images"
    images.mkdir()
    first = sorted(scene_images.iterdir())[0]
    for k in range(3):
        (images / f"copy{k}.png").write_bytes(first.read_bytes())
    result = run("reconstruct", images, "--output_path", tmp_path / "out")
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr.splitlines()[-1], "once the 2 image(s) that copy another are left out")
    assert "copy1.png is a copy of copy0.png" in result.stderr


def test_crops_of_one_photograph_are_one_sentence_not_a_model(scene_images, tmp_path):
    """Six windows cut from one picture: no baseline anywhere, so no model (it would be a
    flat poster seen from a camera moving sideways, focal length undetermined)."""
    import pycolmap

    from test_cli_reliability import one_sentence, run

    images = tmp_path / "images"
    images.mkdir()
    picture = pycolmap.Bitmap.read(sorted(scene_images.iterdir())[0], as_rgb=True).to_array()
    for k, (row, column) in enumerate([(0, 0), (20, 40), (40, 80), (60, 120), (80, 160),
                                       (100, 60)]):
        crop = np.ascontiguousarray(picture[row:row + 480, column:column + 640])
        pycolmap.Bitmap.from_array(crop).write(images / f"crop{k}.png")
    result = run("reconstruct", images, "--output_path", tmp_path / "out")
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr.splitlines()[-1], "once the 5 image(s) that copy another are left out")
    assert not (tmp_path / "out" / "sparse").exists()


def test_a_non_finite_distortion_parameter_is_named(mapper_project):
    import pycolmap

    from colmap_sdr.colmap.database import check_database

    with pycolmap.Database.open(mapper_project) as db:
        camera = db.read_all_cameras()[0]
        params = np.array(camera.params)
        params[camera.extra_params_idxs()[0]] = np.nan
        camera.params = params
        db.update_camera(camera)
    with pytest.raises(ValueError, match=r"camera 1 .*not finite \(used by 8 images"):
        check_database(mapper_project)


def test_a_model_whose_centres_disagree_with_its_pairs_is_suspect(tmp_path):
    """Six views of templeSparseRing (0002-0007), no intrinsics: the largest model, three views
    on a short arc, goes to the points (its lines nearly parallel), which place it 0.15 m off on
    a 0.1 m object with free focal lengths at 1900-3300 px (truth 1520). Its baselines are 57 deg
    off the pairs' translations at the median; a good model's are 2-9 deg."""
    import json
    import shutil

    from helpers import MIDDLEBURY

    from colmap_sdr.pipeline.reconstruct import run_reconstruct

    images = tmp_path / "images"
    images.mkdir()
    for k in range(2, 8):
        shutil.copy(MIDDLEBURY / f"templeSR{k:04d}.png", images)
    output = run_reconstruct(images, tmp_path / "out")
    model = json.loads(output.files["json"].read_text())["mapper"]["models"][0]
    assert model["verdict"] == "suspect" and model["baseline_disagreement_deg"] > 30
    assert any("disagree with the verified pairs" in p for p in model["problems"])


@pytest.mark.parametrize("layout", ["one line", "a cycle"])
def test_the_distributed_sdr_says_why_it_located_nothing(layout):
    from colmap_sdr import estimate_locations_distributed

    n = 10
    if layout == "one line":
        truth = np.zeros((n, 3))
        truth[:, 0] = np.arange(n)
        edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)])
    else:
        truth = np.random.default_rng(0).standard_normal((n, 3))
        edges = np.sort(np.array([(i, (i + 1) % n) for i in range(n)]), axis=1)
    result = estimate_locations_distributed(edges, truth[edges[:, 0]] - truth[edges[:, 1]], n)
    assert np.isnan(result.locations).all()
    assert result.status is Status.UNDETERMINED
    assert "do not fix" in result.message


def test_turned_copies_of_one_picture_are_one_sentence_not_a_model(scene_images, tmp_path):
    """Five copies of one picture turned in the image plane by 0-16 deg: COLMAP verifies each
    pair as PANORAMIC (a pure rotation, its stored quaternion normalised to 1e-5 only, which
    was once refused as "not a rotation matrix"); no pair has a baseline, so no model."""
    import cv2

    from test_cli_reliability import one_sentence, run

    images = tmp_path / "images"
    images.mkdir()
    picture = cv2.imread(str(sorted(scene_images.iterdir())[0]))
    height, width = picture.shape[:2]
    for k in range(5):
        turn = cv2.getRotationMatrix2D((width / 2, height / 2), 4.0 * k, 1.0)
        cv2.imwrite(str(images / f"turn{k}.png"), cv2.warpAffine(picture, turn, (width, height)))
    result = run("reconstruct", images, "--output_path", tmp_path / "out")
    assert result.returncode == 2, result.stderr
    one_sentence(result.stderr.splitlines()[-1], "verified pairs has a baseline")
