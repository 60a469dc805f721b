"""Locations from lines and position priors (issue 14): exact recovery, priors alone, the
straight path that lines alone cannot space, gross prior errors, bad priors."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from colmap_sdr.core.status import Status
from colmap_sdr.locations.ls import solve_ls
from colmap_sdr.locations.with_priors import PositionPriors, PriorLocationOptions, locate_with_priors
from colmap_sdr.locations.problem import LocationProblem


def _rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return q * np.sign(np.linalg.det(q))


def _scene(rng, centres: np.ndarray, density: float = 0.3):
    """Edges of a random graph on ``centres`` and their unit lines in a frame turned by a
    random R (the rotations' frame): returns edges, lines, R (lines' frame to the truth's)."""
    n = centres.shape[0]
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, n)
                      if rng.random() < density or j == i + 1])
    d = centres[edges[:, 0]] - centres[edges[:, 1]]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rotation = _rotation(rng)
    return edges, d @ rotation, rotation


def _isotropic(n: int, stddev: float) -> np.ndarray:
    return np.repeat((stddev ** 2 * np.eye(3))[None], n, axis=0)


def _locate(n, edges, lines, priors, options, lines_only_centres, threshold_m=3.0):
    """The mapper's way: the lines-only centres aligned to the priors, then the solve."""
    from colmap_sdr.colmap.pose_priors import align_to_priors

    alignment = align_to_priors(lines_only_centres, priors.nodes, priors.positions, threshold_m)
    return locate_with_priors(n, edges, lines, priors, options, rotation=alignment.rotation,
                              start=alignment.moved, start_inliers=alignment.inliers)


def test_noiseless_lines_and_priors_give_the_centres_exactly():
    rng = np.random.default_rng(0)
    truth = rng.uniform(-50, 50, (30, 3))
    edges, lines, rotation = _scene(rng, truth)
    # The lines-only centres, in the lines' frame at another scale and offset.
    sdr = 0.01 * truth @ rotation + 3.0
    priors = PositionPriors(np.arange(30), truth, _isotropic(30, 1.0))
    result = _locate(30, edges, lines, priors, PriorLocationOptions(), sdr)
    assert result.status is Status.SOLVED
    np.testing.assert_allclose(result.locations, truth, atol=1e-9)
    np.testing.assert_allclose(result.rotation, rotation, atol=1e-9)
    assert not result.rejected.any()
    assert np.max(result.residuals_m) < 1e-9


def test_priors_alone_give_the_priors():
    rng = np.random.default_rng(1)
    positions = rng.uniform(-50, 50, (8, 3))
    priors = PositionPriors(np.arange(8), positions, np.full((8, 3, 3), np.nan))
    result = locate_with_priors(8, np.zeros((0, 2)), np.zeros((0, 3)), priors,
                                PriorLocationOptions())
    assert result.status is Status.SOLVED
    np.testing.assert_allclose(result.locations, positions, atol=1e-12)


def test_a_straight_path_is_well_posed_with_priors():
    """Collinear centres at uneven spacing: the lines are all parallel, so (2.2) cannot find the
    spacing; with noisy priors the centres are closer to the truth than the priors."""
    rng = np.random.default_rng(2)
    n = 40
    along = np.cumsum(rng.uniform(0.5, 3.0, n))
    truth = np.outer(along, [0.6, 0.8, 0.0])
    edges = np.array([(i, j) for i in range(n) for j in range(i + 1, min(n, i + 6))])
    d = truth[edges[:, 0]] - truth[edges[:, 1]]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rotation = _rotation(rng)
    lines = d @ rotation + 0.002 * rng.standard_normal(d.shape)
    lines /= np.linalg.norm(lines, axis=1, keepdims=True)
    sdr, _ = solve_ls(LocationProblem(edges, lines, n))
    # Without priors: the spacing is not recovered (here to within a similarity).
    gaps = np.linalg.norm(np.diff(sdr, axis=0), axis=1)
    true_gaps = np.diff(along)
    assert np.corrcoef(gaps, true_gaps)[0, 1] < 0.9
    stddev = 1.0
    positions = truth + stddev * rng.standard_normal(truth.shape)
    priors = PositionPriors(np.arange(n), positions, _isotropic(n, stddev))
    result = _locate(n, edges, lines, priors, PriorLocationOptions(), sdr)
    assert result.status is Status.SOLVED
    error = np.linalg.norm(result.locations - truth, axis=1)
    prior_error = np.linalg.norm(positions - truth, axis=1)
    assert np.median(error) < 0.7 * np.median(prior_error)


def test_gross_prior_errors_are_rejected():
    rng = np.random.default_rng(3)
    n = 50
    truth = rng.uniform(-50, 50, (n, 3))
    edges, lines, rotation = _scene(rng, truth)
    lines = lines + 0.005 * rng.standard_normal(lines.shape)
    positions = truth + 1.0 * rng.standard_normal(truth.shape)
    bad = np.zeros(n, dtype=bool)
    bad[rng.choice(n, n // 5, replace=False)] = True
    positions[bad] += rng.choice([-1.0, 1.0], (bad.sum(), 3)) * 40.0
    priors = PositionPriors(np.arange(n), positions, _isotropic(n, 1.0))
    sdr = 0.1 * truth @ rotation  # the lines-only centres, in the lines' frame
    result = _locate(n, edges, lines, priors, PriorLocationOptions(), sdr)
    assert result.status in (Status.SOLVED, Status.MAX_ITERATIONS)
    np.testing.assert_array_equal(result.rejected, bad)
    error = np.linalg.norm(result.locations - truth, axis=1)
    assert np.median(error) < 1.0
    # The metric test alone flags them too.
    strict = PriorLocationOptions(max_prior_chi2=1e9, max_prior_error_m=10.0)
    result = _locate(n, edges, lines, priors, strict, sdr)
    np.testing.assert_array_equal(result.rejected, bad)


def test_too_few_priors_leave_the_scale_free():
    rng = np.random.default_rng(4)
    truth = rng.uniform(-50, 50, (10, 3))
    edges, lines, rotation = _scene(rng, truth, density=1.0)
    priors = PositionPriors([0], truth[:1], _isotropic(1, 1.0))
    result = locate_with_priors(10, edges, lines, priors, PriorLocationOptions(),
                                rotation=rotation)
    assert result.status is Status.NUMERICAL_ERROR
    assert "undetermined" in result.message
    assert np.isnan(result.locations).all()


@pytest.mark.parametrize(("positions", "covariances", "words"), [
    ([[0.0, np.nan, 0.0]], None, "not finite"),
    ([[0.0, 0.0, 0.0]], [np.diag([1.0, -1.0, 1.0])], "positive definite"),
    ([[0.0, 0.0, 0.0]], [[[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]],
     "positive definite"),
])
def test_bad_priors_are_refused_in_one_sentence(positions, covariances, words):
    covariances = np.full((1, 3, 3), np.nan) if covariances is None else covariances
    with pytest.raises(ValueError, match=words):
        PositionPriors([0], positions, covariances)


def test_two_priors_for_one_node_are_refused():
    with pytest.raises(ValueError, match="more than one"):
        PositionPriors([2, 2], np.zeros((2, 3)), np.full((2, 3, 3), np.nan))


# The database's priors (colmap_sdr.colmap.pose_priors).

def _database_with_priors(path, system="CARTESIAN"):
    """An 8-frame synthetic database whose pose priors hold the true centres (Cartesian), or
    those centres (scaled to about 100 m) as WGS84 about a point near Zurich."""
    from helpers import synthesize_database

    truth = synthesize_database(path, relative_pose=True)
    origin = (47.3769, 8.5417, 408.0)
    with pycolmap.Database.open(path) as database:
        for image in sorted(database.read_all_images(), key=lambda image: image.image_id):
            centre = truth.image(image.image_id).projection_center()
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            if system == "WGS84":
                prior.position = pycolmap.GPSTransform(pycolmap.GPSTransformEllipsoid.WGS84) \
                    .enu_to_ellipsoid(10.0 * centre[None], *origin)[0]
                prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.WGS84
            else:
                prior.position = centre
                prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            prior.position_covariance = 0.25 * np.eye(3)
            database.write_pose_prior(prior)
    return truth


def test_cartesian_priors_are_read_per_image(tmp_path):
    from colmap_sdr.colmap.pose_priors import read_position_priors

    truth = _database_with_priors(tmp_path / "database.db")
    priors = read_position_priors(tmp_path / "database.db")
    assert priors.frame == "CARTESIAN" and priors.num_priors == truth.num_images()
    for image_id, name, position, covariance in zip(priors.image_ids, priors.image_names,
                                                    priors.positions_m, priors.covariances_m2):
        assert truth.image(int(image_id)).name == name
        np.testing.assert_allclose(position, truth.image(int(image_id)).projection_center())
        np.testing.assert_allclose(covariance, 0.25 * np.eye(3))


def test_wgs84_priors_go_to_a_local_enu_frame_and_back(tmp_path):
    from colmap_sdr.colmap.pose_priors import read_position_priors

    truth = _database_with_priors(tmp_path / "database.db", "WGS84")
    priors = read_position_priors(tmp_path / "database.db")
    assert priors.frame == "ENU" and priors.origin_wgs84 is not None
    centres = np.array([10.0 * truth.image(int(i)).projection_center() for i in priors.image_ids])
    # The ENU positions are the metric centres up to a shift (the origin moved to the
    # centroid): every distance kept to a millimetre.
    np.testing.assert_allclose(priors.positions_m - priors.positions_m.mean(0),
                               centres - centres.mean(0), atol=1e-3)
    with pycolmap.Database.open(tmp_path / "database.db") as database:
        stored = {p.corr_data_id.id: np.asarray(p.position) for p in database.read_all_pose_priors()}
    back = priors.to_wgs84(priors.positions_m)
    for image_id, wgs84 in zip(priors.image_ids, back):
        np.testing.assert_allclose(wgs84[:2], stored[int(image_id)][:2], atol=1e-9)
        np.testing.assert_allclose(wgs84[2], stored[int(image_id)][2], atol=1e-4)


@pytest.mark.parametrize(("change", "words"), [
    ("nan", "not finite"),
    ("covariance", "positive definite"),
    ("dangling", "which it does not hold"),
])
def test_bad_database_priors_are_one_sentence(tmp_path, change, words):
    from colmap_sdr.colmap.pose_priors import read_position_priors
    from colmap_sdr.errors import ReconstructionError

    path = tmp_path / "database.db"
    _database_with_priors(path)
    with pycolmap.Database.open(path) as database:
        prior = database.read_all_pose_priors()[2]
        if change == "nan":
            prior.position = [1.0, np.nan, 0.0]
        elif change == "covariance":
            prior.position_covariance = np.diag([1.0, 0.0, 1.0])
        else:
            prior.corr_data_id = pycolmap.data_t(prior.corr_data_id.sensor_id, 999)
        database.update_pose_prior(prior)
    with pytest.raises(ReconstructionError, match=words) as caught:
        read_position_priors(path)
    assert str(caught.value).count(". ") == 0 and "\n" not in str(caught.value)


def test_exif_gps_of_photos_becomes_enu_priors(tmp_path):
    """Photos with GPS tags: extraction (colmap-sdr reconstruct's) writes WGS84 priors, read
    as ENU metres about their centroid; a second of latitude is about 30.9 m north."""
    from PIL import Image

    from colmap_sdr.colmap.features import build_database
    from colmap_sdr.colmap.pose_priors import read_position_priors
    from colmap_sdr.errors import ReconstructionError

    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for k in range(3):
        exif = Image.Exif()
        exif[0x8825] = {1: "N", 2: (47.0, 22.0, 36.0 + k), 3: "E", 4: (8.0, 32.0, 30.0),
                        5: 0, 6: 400.0 + 2 * k}
        pixels = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / f"im{k}.jpg", exif=exif)
    # Noise images verify no pair: refused, after the features (and priors) are written.
    with pytest.raises(ReconstructionError):
        build_database(folder, tmp_path / "database.db")
    priors = read_position_priors(tmp_path / "database.db")
    assert priors.frame == "ENU" and priors.num_priors == 3
    order = np.argsort(priors.image_names)
    enu = priors.positions_m[order]
    np.testing.assert_allclose(np.diff(enu[:, 1]), 30.87, atol=0.05)  # north
    np.testing.assert_allclose(np.diff(enu[:, 2]), 2.0, atol=1e-3)  # up
    np.testing.assert_allclose(enu[:, 0], 0.0, atol=0.01)  # east
    np.testing.assert_allclose(priors.origin_wgs84[0], 47 + 22 / 60 + 37 / 3600, atol=1e-9)


# The mapper with priors (pipeline.prior_stage, the pose-prior bundle adjustment).

def _noisy_priors(path, truth, stddev, gross=()):
    """Cartesian priors: the true centres plus noise, the images ``gross`` moved 5 units."""
    rng = np.random.default_rng(7)
    with pycolmap.Database.open(path) as database:
        for image in database.read_all_images():
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            offset = stddev * rng.standard_normal(3)
            if image.image_id in gross:
                offset = 5.0 * np.array([1.0, -1.0, 1.0]) / np.sqrt(3)
            prior.position = truth.image(image.image_id).projection_center() + offset
            prior.position_covariance = stddev ** 2 * np.eye(3)
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            database.write_pose_prior(prior)


def _metric_errors(model, truth):
    return np.array([np.linalg.norm(model.image(i).projection_center()
                                    - truth.image(i).projection_center())
                     for i in model.reg_image_ids()])


def test_the_mapper_with_priors_is_metric_and_flags_gross_priors(tmp_path):
    """Noisy priors: the model comes out in their frame with centres closer to the truth than
    the priors, without any alignment; a gross prior is rejected and named in the report."""
    from helpers import synthesize_database

    from colmap_sdr.pipeline.mapper import run_mapper
    from colmap_sdr.pipeline.options import MapperOptions
    from helpers import mapper_options

    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=12, point2d_stddev_px=0.5)
    victim = sorted(truth.reg_image_ids())[4]
    stddev = 0.05  # the scene is a few units across
    _noisy_priors(path, truth, stddev, gross=(victim,))
    (tmp_path / "images").mkdir()
    result = run_mapper(path, tmp_path / "images", mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    assert model.num_reg_images() == 12
    error = _metric_errors(model, truth)
    assert np.median(error) < stddev and np.max(error) < 3 * stddev
    entry = result.report.models[0].priors
    assert entry["used"] and entry["frame"] == "CARTESIAN"
    assert entry["rejected_images"] == [truth.image(victim).name]
    assert entry["residual_median_m"] < 3 * stddev
    assert "priors: 12 in CARTESIAN; 1 rejected" in report_lines(result)

    ignored = run_mapper(path, tmp_path / "images", MapperOptions.from_dict(
        {"refinement": {"extract_colors": False}, "priors": {"use_priors": False}}))
    assert np.median(_metric_errors(ignored.reconstructions[0], truth)) > 10 * stddev
    assert ignored.report.models[0].priors == {}


def report_lines(result) -> str:
    from colmap_sdr.pipeline.report import report_text

    report = {"database": None, "mapper": result.report.to_dict(),
              "timings_s": result.report.timings_s}
    return report_text(report)


def test_without_priors_nothing_changes(tmp_path):
    """A database without priors maps to the same cameras whether priors are on or off."""
    from helpers import synthesize_database

    from colmap_sdr.pipeline.mapper import run_mapper
    from colmap_sdr.pipeline.options import MapperOptions

    path = tmp_path / "database.db"
    synthesize_database(path, relative_pose=True, num_frames=8, point2d_stddev_px=0.5)
    (tmp_path / "images").mkdir()
    models = [run_mapper(path, tmp_path / "images", MapperOptions.from_dict(
        {"refinement": {"extract_colors": False}, "num_threads": 1,
         "priors": {"use_priors": use}}))
        .reconstructions[0] for use in (True, False)]
    for image_id in models[0].reg_image_ids():
        np.testing.assert_array_equal(models[0].image(image_id).projection_center(),
                                      models[1].image(image_id).projection_center())


def test_a_bad_prior_stops_the_mapper_in_one_sentence(tmp_path):
    from helpers import synthesize_database

    from colmap_sdr.cli import main

    path = tmp_path / "database.db"
    truth = synthesize_database(path, relative_pose=True, num_frames=8)
    _noisy_priors(path, truth, 0.05)
    with pycolmap.Database.open(path) as database:
        prior = database.read_all_pose_priors()[0]
        prior.position = [0.0, np.inf, 1.0]
        database.update_pose_prior(prior)
    (tmp_path / "images").mkdir()
    args = ["mapper", "--database_path", str(path), "--image_path", str(tmp_path / "images")]
    assert main(args + ["--output_path", str(tmp_path / "out")]) == 2
    # The flag COLMAP users know turns the priors off: the run goes through.
    assert main(args + ["--output_path", str(tmp_path / "out2"),
                        "--GlobalMapper.use_prior_position", "0"]) == 0


def test_layout_collections_have_the_layouts_shape(tmp_path):
    from colmap_sdr.evaluation.synthetic_layouts import (
        write_layout_collection,
        write_position_priors,
    )

    road = write_layout_collection(tmp_path / "road.db", {"layout": "road", "num_frames": 20,
                                                          "num_points": 2000})
    assert road.num_verified_pairs > 20
    spread = np.linalg.svd(road.centres - road.centres.mean(0), compute_uv=False)
    assert spread[1] < 0.01 * spread[0]  # a straight path
    gross = write_position_priors(tmp_path / "road.db", road.centres, 1.0, 0.2,
                                  np.random.default_rng(0))
    assert gross.sum() == 4
    with pycolmap.Database.open(tmp_path / "road.db") as database:
        priors = sorted(database.read_all_pose_priors(), key=lambda p: p.corr_data_id.id)
    offsets = np.linalg.norm(np.array([p.position for p in priors]) - road.centres, axis=1)
    assert np.all(offsets[gross] >= 20.0) and np.all(offsets[~gross] < 6.0)


def test_a_wgs84_mapped_model_goes_back_to_its_gps_positions(tmp_path):
    """WGS84 priors: the model comes out in ENU metres about the priors' centroid (the report
    names the origin), and its centres taken back to WGS84 land on the GPS positions."""
    from colmap_sdr.colmap.pose_priors import ImagePriors
    from colmap_sdr.pipeline.mapper import run_mapper
    from helpers import mapper_options

    path = tmp_path / "database.db"
    _database_with_priors(path, "WGS84")
    (tmp_path / "images").mkdir()
    result = run_mapper(path, tmp_path / "images", mapper_options(extract_colors=False))
    model = result.reconstructions[0]
    entry = result.report.models[0].priors
    assert entry["frame"] == "ENU" and entry["num_rejected"] == 0
    frame = ImagePriors(np.zeros(0, dtype=np.int64), (), np.zeros((0, 3)), np.zeros((0, 3, 3)),
                        "ENU", tuple(entry["origin_wgs84"]))
    with pycolmap.Database.open(path) as database:
        gps = {p.corr_data_id.id: np.asarray(p.position) for p in database.read_all_pose_priors()}
    ids = sorted(model.reg_image_ids())
    back = frame.to_wgs84(np.array([model.image(i).projection_center() for i in ids]))
    for image_id, wgs84 in zip(ids, back):
        # 1e-7 deg is about a centimetre.
        np.testing.assert_allclose(wgs84[:2], gps[image_id][:2], atol=1e-7)
        np.testing.assert_allclose(wgs84[2], gps[image_id][2], atol=0.02)
