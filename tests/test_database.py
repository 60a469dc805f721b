"""Reading a COLMAP database into a ViewGraph, against pycolmap's synthetic ground truth."""

from __future__ import annotations

import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from colmap_sdr import ReconstructionError, ViewGraphOptions, estimate_rotations, read_view_graph
from colmap_sdr.colmap.database import essential_from_fundamental, pose_from_essential
from colmap_sdr.evaluation.datasets import load_middlebury_ground_truth, load_strecha_ground_truth
from colmap_sdr.motion.rotations import aligned_rotation_errors_deg
from helpers import MIDDLEBURY, REPO_ROOT, STRECHA, digest, synthesize_database


def true_rotations(reconstruction: pycolmap.Reconstruction, image_ids: np.ndarray) -> np.ndarray:
    return np.array(
        [reconstruction.image(int(k)).cam_from_world().rotation.matrix() for k in image_ids]
    )


def true_relative(reconstruction, graph) -> tuple[np.ndarray, np.ndarray]:
    """cam2_from_cam1 rotation and unit translation of every edge from the true poses."""
    rotations, translations = [], []
    for i, j in graph.edges:
        pose1 = reconstruction.image(int(graph.image_ids[i])).cam_from_world()
        pose2 = reconstruction.image(int(graph.image_ids[j])).cam_from_world()
        relative = pose2 * pose1.inverse()
        rotations.append(relative.rotation.matrix())
        translations.append(relative.translation / np.linalg.norm(relative.translation))
    return np.array(rotations), np.array(translations)


def assert_true_relative_poses(path: Path, reconstruction, *, atol: float) -> None:
    """The view graph of the database ``path`` holds the true relative poses."""
    graph = read_view_graph(path, ViewGraphOptions(min_num_inliers=10))
    rotations, translations = true_relative(reconstruction, graph)
    np.testing.assert_allclose(graph.relative_rotations, rotations, atol=atol)
    np.testing.assert_allclose(graph.relative_translations, translations, atol=atol)


def rewrite_geometries(source: Path, target: Path, make) -> None:
    """Copy ``source`` to ``target`` and replace each two-view geometry by ``make(id1, id2, g)``."""
    target.write_bytes(source.read_bytes())
    with pycolmap.Database.open(target) as database:
        pair_ids, geometries = database.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries):
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            database.update_two_view_geometry(id1, id2, make(id1, id2, geometry))


@pytest.fixture
def posed_database(tmp_path) -> tuple[Path, pycolmap.Reconstruction]:
    path = tmp_path / "posed.db"
    return path, synthesize_database(path, relative_pose=True, point2d_stddev_px=0.5)


def test_graph_matches_the_synthetic_truth(posed_database):
    path, reconstruction = posed_database
    graph = read_view_graph(path, ViewGraphOptions(min_num_inliers=10))
    n = reconstruction.num_images()
    assert graph.num_nodes == n
    assert graph.image_ids.tolist() == sorted(reconstruction.images)
    assert graph.num_edges == n * (n - 1) // 2  # exhaustive synthetic matches
    assert np.all(graph.edges[:, 0] < graph.edges[:, 1])
    assert graph.image_names == tuple(reconstruction.image(int(k)).name for k in graph.image_ids)
    camera = reconstruction.camera(int(graph.camera_ids[0]))
    np.testing.assert_allclose(graph.calibrations[0], camera.calibration_matrix())
    rotations, translations = true_relative(reconstruction, graph)
    np.testing.assert_allclose(graph.relative_rotations, rotations, atol=1e-9)
    np.testing.assert_allclose(graph.relative_translations, translations, atol=1e-9)
    np.testing.assert_array_equal(np.diff(graph.points_offsets), graph.num_inliers)
    # 0.5 px noise on a 1280 px focal length: the epipolar residual of the true E stays ~1e-3.
    for e in range(graph.num_edges):
        p1, p2 = graph.correspondences(e)
        essential = _skew(translations[e]) @ rotations[e]
        x1 = np.column_stack([p1, np.ones(len(p1))])
        x2 = np.column_stack([p2, np.ones(len(p2))])
        residual = np.abs(np.einsum("ki,ij,kj->k", x2, essential, x1))
        assert np.median(residual) < 2e-3


@pytest.mark.parametrize("camera_model", ["SIMPLE_RADIAL", "OPENCV"])
def test_points_are_undistorted_and_normalised(tmp_path, camera_model):
    """Noiseless keypoints map exactly to the true normalised projections of their 3D points."""
    path = tmp_path / "exact.db"
    reconstruction = synthesize_database(
        path, relative_pose=True, camera_model=camera_model, num_frames=4
    )
    graph = read_view_graph(path, ViewGraphOptions(min_num_inliers=10))
    with pycolmap.Database.open(path) as database:
        pair_ids, geometries = database.read_two_view_geometries()
        matches = {pycolmap.pair_id_to_image_pair(p): g.inlier_matches for p, g in zip(pair_ids, geometries)}
    for e, (i, j) in enumerate(graph.edges):
        id1, id2 = int(graph.image_ids[i]), int(graph.image_ids[j])
        p1, p2 = graph.correspondences(e)
        for image_id, column, points in ((id1, 0, p1), (id2, 1, p2)):
            image = reconstruction.image(image_id)
            pose = image.cam_from_world()
            for k, index in enumerate(matches[(id1, id2)][:, column]):
                point2d = image.points2D[int(index)]
                world = reconstruction.point3D(point2d.point3D_id).xyz
                in_camera = pose * world
                np.testing.assert_allclose(points[k], in_camera[:2] / in_camera[2], atol=1e-6)


def test_database_without_relative_poses_gives_the_same_graph(tmp_path, posed_database):
    posed_path, _ = posed_database
    bare_path = tmp_path / "bare.db"
    synthesize_database(bare_path, relative_pose=False, point2d_stddev_px=0.5)
    with pycolmap.Database.open(bare_path) as database:
        assert all(g.cam2_from_cam1 is None for g in database.read_two_view_geometries()[1])
    posed = read_view_graph(posed_path, ViewGraphOptions(min_num_inliers=10))
    bare = read_view_graph(bare_path, ViewGraphOptions(min_num_inliers=10))
    np.testing.assert_array_equal(posed.edges, bare.edges)
    np.testing.assert_allclose(bare.relative_rotations, posed.relative_rotations, atol=1e-7)
    np.testing.assert_allclose(bare.relative_translations, posed.relative_translations, atol=1e-7)
    np.testing.assert_allclose(bare.points1, posed.points1)
    # And the rotation stage agrees too.
    a = estimate_rotations(posed.num_nodes, posed.edges, posed.relative_rotations)
    b = estimate_rotations(bare.num_nodes, bare.edges, bare.relative_rotations)
    np.testing.assert_allclose(a.rotations, b.rotations, atol=1e-6)


def test_pose_from_fundamental_when_essential_is_missing(tmp_path, posed_database):
    """An uncalibrated pair with only F (as COLMAP writes it) gives the pose via E = K2^T F K1."""
    source, reconstruction = posed_database
    path = tmp_path / "fundamental.db"

    def strip(id1: int, id2: int, geometry: pycolmap.TwoViewGeometry) -> pycolmap.TwoViewGeometry:
        stripped = pycolmap.TwoViewGeometry()
        stripped.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
        stripped.F = geometry.F
        stripped.inlier_matches = geometry.inlier_matches
        return stripped

    rewrite_geometries(source, path, strip)
    assert_true_relative_poses(path, reconstruction, atol=1e-6)


def test_planar_pairs_use_their_homography(tmp_path, posed_database):
    """A PLANAR pair without a stored pose: the pose comes from H = K2 (R + t n^T / d) K1^-1
    (plane n^T X = d in camera 1's frame)."""
    source, reconstruction = posed_database
    path = tmp_path / "planar.db"

    def planar(id1: int, id2: int, geometry: pycolmap.TwoViewGeometry) -> pycolmap.TwoViewGeometry:
        image1, image2 = reconstruction.image(id1), reconstruction.image(id2)
        relative = image2.cam_from_world() * image1.cam_from_world().inverse()
        k1 = reconstruction.camera(image1.camera_id).calibration_matrix()
        k2 = reconstruction.camera(image2.camera_id).calibration_matrix()
        # A plane through the scene centre that faces both cameras (in camera 1's frame: the
        # centre is at t1, camera 2 at -R^T t), so both see the same side of it.
        centre = image1.cam_from_world().translation
        camera2 = -relative.rotation.matrix().T @ relative.translation
        normal = centre / np.linalg.norm(centre) + (centre - camera2) / np.linalg.norm(centre - camera2)
        normal /= np.linalg.norm(normal)
        euclidean = relative.rotation.matrix() + np.outer(relative.translation, normal) / (normal @ centre)
        result = pycolmap.TwoViewGeometry()
        result.config = pycolmap.TwoViewGeometryConfiguration.PLANAR
        result.H = k2 @ euclidean @ np.linalg.inv(k1)
        result.inlier_matches = geometry.inlier_matches
        return result

    rewrite_geometries(source, path, planar)
    assert_true_relative_poses(path, reconstruction, atol=1e-6)
    with pytest.raises(ReconstructionError):
        read_view_graph(path, ViewGraphOptions(min_num_inliers=10, include_planar_and_panoramic=False))


def test_input_database_is_never_written(posed_database):
    path, _ = posed_database
    before = (digest(path), path.stat().st_mtime_ns, sorted(p.name for p in path.parent.iterdir()))
    read_view_graph(path, ViewGraphOptions(min_num_inliers=10))
    after = (digest(path), path.stat().st_mtime_ns, sorted(p.name for p in path.parent.iterdir()))
    assert before == after


def test_min_num_inliers_drops_pairs(tmp_path):
    source = tmp_path / "full.db"
    synthesize_database(source, relative_pose=True, num_frames=6)
    path = tmp_path / "sparse.db"

    def thin(id1: int, id2: int, geometry: pycolmap.TwoViewGeometry) -> pycolmap.TwoViewGeometry:
        # Thin out the inliers of two pairs so the option has something to drop.
        if (id1, id2) in ((1, 2), (1, 3)):
            geometry.inlier_matches = geometry.inlier_matches[:20]
        return geometry

    rewrite_geometries(source, path, thin)
    with pycolmap.Database.open(path) as database:
        counts = [len(g.inlier_matches) for g in database.read_two_view_geometries()[1]]
    assert sorted(counts)[:3] == [20, 20, 120]
    graph = read_view_graph(path, ViewGraphOptions(min_num_inliers=21))
    assert graph.num_edges == len(counts) - 2
    assert graph.num_inliers.min() >= 21
    assert read_view_graph(path, ViewGraphOptions(min_num_inliers=20)).num_edges == len(counts)
    with pytest.raises(ReconstructionError, match="min_num_inliers"):
        read_view_graph(path, ViewGraphOptions(min_num_inliers=max(counts) + 1))


def reverify(path: Path, *, relative_pose: bool) -> None:
    """Replace the synthetic (exact) two-view geometries by COLMAP's RANSAC verification.

    The matches hold outliers (``inlier_match_ratio`` < 1) and the keypoints noise, so the
    relative poses become estimates, as from a real matcher.
    """
    with pycolmap.Database.open(path) as database:
        database.clear_two_view_geometries()
        names = {image.image_id: image.name for image in database.read_all_images()}
        pairs = [pycolmap.pair_id_to_image_pair(p) for p in database.read_all_matches()[0]]
    pairs_path = path.with_suffix(".pairs.txt")
    pairs_path.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in pairs))
    options = pycolmap.TwoViewGeometryOptions()
    options.compute_relative_pose = relative_pose
    options.ransac.random_seed = 0
    pycolmap.verify_matches(path, pairs_path, options)


@pytest.mark.parametrize("prior_focal", [True, False], ids=["calibrated_E", "uncalibrated_F"])
def test_rotations_from_a_verified_database_match_the_truth(tmp_path, prior_focal):
    """Issue 4: noisy keypoints, outlier matches, COLMAP verification without stored poses
    (COLMAP's default): rotations within a fraction of a degree, and the same as with poses."""
    results = {}
    for relative_pose in (False, True):
        path = tmp_path / f"verified_{relative_pose}.db"
        reconstruction = synthesize_database(
            path, relative_pose=False, num_frames=10, point2d_stddev_px=1.0,
            inlier_match_ratio=0.7, prior_focal=prior_focal,
        )
        reverify(path, relative_pose=relative_pose)
        with pycolmap.Database.open(path) as database:
            geometries = database.read_two_view_geometries()[1]
        expected = (pycolmap.TwoViewGeometryConfiguration.CALIBRATED if prior_focal
                    else pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)
        assert all(g.config == expected for g in geometries)
        assert all((g.cam2_from_cam1 is not None) == relative_pose for g in geometries)
        graph = read_view_graph(path, ViewGraphOptions(min_num_inliers=15))
        result = estimate_rotations(graph.num_nodes, graph.edges, graph.relative_rotations)
        truth = true_rotations(reconstruction, graph.image_ids)
        assert result.kept_nodes.size == graph.num_nodes
        assert aligned_rotation_errors_deg(result.rotations, truth).max() < 0.3
        results[relative_pose] = result.rotations
    np.testing.assert_allclose(results[False], results[True], atol=2e-3)


def test_pose_from_essential_resolves_the_fourfold_ambiguity(rng):
    for seed in range(5):
        rotation = Rotation.random(random_state=seed).as_matrix()
        translation = rng.normal(size=3)
        translation /= np.linalg.norm(translation)
        points = rng.uniform([-2, -2, 4], [2, 2, 8], size=(40, 3))
        in_second = points @ rotation.T + translation
        keep = in_second[:, 2] > 0.5
        points, in_second = points[keep], in_second[keep]
        p1 = points[:, :2] / points[:, 2:]
        p2 = in_second[:, :2] / in_second[:, 2:]
        # E is known only up to scale and sign.
        essential = -3.0 * _skew(translation) @ rotation
        r, t, count = pose_from_essential(essential, p1, p2)
        np.testing.assert_allclose(r, rotation, atol=1e-9)
        np.testing.assert_allclose(t, translation, atol=1e-9)
        assert count == len(p1)


def test_essential_from_fundamental_inverts_the_calibration(rng):
    k1 = np.array([[800.0, 0, 320], [0, 810, 240], [0, 0, 1]])
    k2 = np.array([[900.0, 0, 300], [0, 905, 250], [0, 0, 1]])
    essential = _skew(rng.normal(size=3)) @ Rotation.random(random_state=3).as_matrix()
    fundamental = np.linalg.inv(k2).T @ essential @ np.linalg.inv(k1)
    np.testing.assert_allclose(essential_from_fundamental(fundamental, k1, k2), essential, atol=1e-12)


def test_bad_arguments(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_view_graph(tmp_path / "missing.db")
    with pytest.raises(ValueError, match="min_num_inliers"):
        ViewGraphOptions(min_num_inliers=1)
    with pytest.raises(ValueError, match="essential"):
        pose_from_essential(np.zeros((2, 3)), np.zeros((3, 2)), np.zeros((3, 2)))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def test_strecha_ground_truth_converts_to_cam_from_world(tmp_path):
    world_from_cam = Rotation.random(random_state=11).as_matrix()
    centre = np.array([1.0, -2.0, 3.0])
    k = np.array([[2759.48, 0, 1520.69], [0, 2764.16, 1006.81], [0, 0, 1]])
    values = np.concatenate([k.ravel(), np.zeros(3), world_from_cam.ravel(), centre, [3072, 2048]])
    folder = tmp_path / "gt_dense_cameras"
    folder.mkdir()
    (folder / "0000.jpg.camera").write_text(" ".join(f"{v:.9f}" for v in values))
    poses = load_strecha_ground_truth(tmp_path)
    rotation, translation = poses["0000.jpg"]
    np.testing.assert_allclose(rotation, world_from_cam.T, atol=1e-8)
    np.testing.assert_allclose(-rotation.T @ translation, centre, atol=1e-8)
    (folder / "0001.jpg.camera").write_text("1 2 3")
    with pytest.raises(ValueError, match="26"):
        load_strecha_ground_truth(tmp_path)
    with pytest.raises(FileNotFoundError):
        load_strecha_ground_truth(tmp_path / "nowhere")


def test_middlebury_ground_truth_is_already_cam_from_world(tmp_path):
    rotation = Rotation.random(random_state=12).as_matrix()
    translation = np.array([0.1, 0.2, 0.6])
    k = np.array([[1520.4, 0, 302.32], [0, 1525.9, 246.87], [0, 0, 1]])
    line = " ".join(f"{v:.12f}" for v in np.concatenate([k.ravel(), rotation.ravel(), translation]))
    path = tmp_path / "par.txt"
    path.write_text(f"1\ntemple0001.png {line}\n")
    poses = load_middlebury_ground_truth(path)
    np.testing.assert_allclose(poses["temple0001.png"][0], rotation, atol=1e-10)
    np.testing.assert_allclose(poses["temple0001.png"][1], translation)
    path.write_text(f"2\ntemple0001.png {line}\n")
    with pytest.raises(ValueError, match="announces 2"):
        load_middlebury_ground_truth(path)


@pytest.mark.slow
def test_real_ground_truth_files_load():
    if not STRECHA.is_dir() or not MIDDLEBURY.is_dir():
        pytest.skip("shared datasets are not available")
    fountain = load_strecha_ground_truth(STRECHA / "fountain-P11")
    assert sorted(fountain) == [f"{k:04d}.jpg" for k in range(11)]
    assert len(load_strecha_ground_truth(STRECHA / "Herz-Jesus-P25")) == 25
    temple = load_middlebury_ground_truth(MIDDLEBURY / "templeSR_par.txt")
    assert len(temple) == 16
    for rotation, _ in [*fountain.values(), *temple.values()]:
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["fountain-P11", "Herz-Jesus-P25"])
def test_strecha_rotations_match_ground_truth(scene):
    """Real data (needs scripts/build_strecha_database.py): rotations within half a degree."""
    database = REPO_ROOT / "data" / scene / "database.db"
    if not database.exists():
        pytest.skip(f"{database} not built; run scripts/build_strecha_database.py")
    graph = read_view_graph(database)
    result = estimate_rotations(graph.num_nodes, graph.edges, graph.relative_rotations)
    truth_poses = load_strecha_ground_truth(STRECHA / scene)
    truth = np.array([truth_poses[name][0] for name in graph.image_names])
    assert result.kept_nodes.size == graph.num_nodes
    assert aligned_rotation_errors_deg(result.rotations, truth).max() < 0.5


# --- records pycolmap would trip over: refused at entry, naming the record (issue 27) -------

def _damage(path: Path, sql: str) -> None:
    """Run ``sql`` on the database at ``path`` with SQLite's foreign-key checks off (their
    default), as a script or a hand edit leaves a database."""
    with closing(sqlite3.connect(path)) as connection:
        connection.executescript(sql)
        connection.commit()


def _params_sql(path: Path, change) -> str:
    """SQL that replaces the first camera's parameters by ``change(params, camera)``."""
    with pycolmap.Database.open(path) as database:
        camera = database.read_all_cameras()[0]
    params = change(np.asarray(camera.params, dtype=np.float64).copy(), camera)
    return f"UPDATE cameras SET params = x'{params.tobytes().hex()}' WHERE camera_id = {camera.camera_id};"


def _focal_zero_sql(path: Path) -> str:
    def zero(params, camera):
        params[camera.focal_length_idxs()] = 0.0
        return params
    return _params_sql(path, zero)


def _distortion_nan_sql(path: Path) -> str:
    def nan(params, camera):
        params[camera.extra_params_idxs()] = np.nan
        return params
    return _params_sql(path, nan)


def _keypoint_nan_sql(path: Path) -> str:
    with closing(sqlite3.connect(path)) as connection:
        (data,) = connection.execute("SELECT data FROM keypoints WHERE image_id = 3").fetchone()
    values = np.frombuffer(data, dtype=np.float32).copy()
    values[0] = np.nan
    return f"UPDATE keypoints SET data = x'{values.tobytes().hex()}' WHERE image_id = 3;"


DAMAGES = {
    "camera missing": (lambda path: "UPDATE images SET camera_id = 99 WHERE image_id = 2;",
                       r"image camera000001_frame000001.png \(image_id 2\) has camera_id 99, "
                       r"which the cameras table does not hold"),
    "image deleted": (lambda path: "DELETE FROM images WHERE image_id = 5;",
                      r"the verified pair of image_ids 1 and 5 refers to image_id 5, which the "
                      r"images table does not hold"),
    "focal length 0": (_focal_zero_sql,
                       r"camera 1 \(SIMPLE_RADIAL\) has the focal length f = 0, which must be a "
                       r"positive number"),
    "distortion NaN": (_distortion_nan_sql,
                       r"camera 1 \(SIMPLE_RADIAL\) has the parameter k = nan, which is not "
                       r"finite"),
    "parameter missing": (lambda path: _params_sql(path, lambda params, camera: params[:3]),
                          r"camera 1 \(SIMPLE_RADIAL\) has 3 parameters but its model takes 4 "
                          r"\(f, cx, cy, k\)"),
    "keypoints short": (lambda path: "UPDATE keypoints SET data = substr(data, 1, 100) "
                                     "WHERE image_id = 3;",
                        r"the keypoints of image_id 3 hold 100 bytes of data, not the"),
    "pair rows": (lambda path: "UPDATE two_view_geometries SET rows = rows + 1 WHERE pair_id = "
                               "(SELECT MIN(pair_id) FROM two_view_geometries);",
                  r"the two_view_geometries of the pair of image_ids 1 and 2 hold"),
    "pair with itself": (lambda path: "UPDATE two_view_geometries SET pair_id = 3 * 2147483647 "
                                      "+ 3 WHERE pair_id = (SELECT MIN(pair_id) FROM "
                                      "two_view_geometries);",
                         r"a verified pair joins image_id 3 with itself"),
    "pose NaN": (lambda path: "UPDATE two_view_geometries SET tvec = "
                              "X'000000000000F87F000000000000F87F000000000000F87F' WHERE pair_id "
                              "= (SELECT MIN(pair_id) FROM two_view_geometries);",
                 r"the verified pair of image_ids 1 and 2 has a relative pose that is not finite"),
}


@pytest.fixture(params=sorted(DAMAGES))
def damaged_database(request, tmp_path) -> tuple[Path, str]:
    path = tmp_path / "damaged.db"
    synthesize_database(path, relative_pose=True, num_frames=6)
    sql, message = DAMAGES[request.param]
    _damage(path, sql(path))
    (tmp_path / "images").mkdir()
    return path, message


@pytest.mark.parametrize("entry", ["read_view_graph", "global_mapping", "map_database"])
def test_a_database_record_pycolmap_trips_over_is_named_before_any_work(damaged_database, tmp_path,
                                                                     entry):
    from colmap_sdr import global_mapping, map_database

    path, message = damaged_database
    before = digest(path)
    calls = {
        "read_view_graph": lambda: read_view_graph(path),
        "global_mapping": lambda: global_mapping(path, tmp_path / "images", tmp_path / "out"),
        "map_database": lambda: map_database(path, tmp_path / "images", tmp_path / "out"),
    }
    with pytest.raises(ValueError, match=message):
        calls[entry]()
    assert not (tmp_path / "out").exists()
    assert digest(path) == before


def test_keypoints_that_are_not_finite_are_named(tmp_path):
    """Found when the view graph is read (decoding every keypoint to check costs seconds on a
    large database): named, the database untouched, before any solve."""
    from colmap_sdr import global_mapping

    path = tmp_path / "damaged.db"
    synthesize_database(path, relative_pose=True, num_frames=6)
    _damage(path, _keypoint_nan_sql(path))
    (tmp_path / "images").mkdir()
    before = digest(path)
    message = (r"1 of the \d+ keypoints of image camera000001_frame000002.png are not finite "
               r"numbers; extract its features again")
    for call in (lambda: read_view_graph(path),
                 lambda: global_mapping(path, tmp_path / "images", tmp_path / "out")):
        with pytest.raises(ValueError, match=message):
            call()
    assert not (tmp_path / "out").exists()
    assert digest(path) == before


def test_a_file_that_is_no_sqlite_database_is_named_by_read_view_graph(tmp_path):
    text = tmp_path / "notes.db"
    text.write_text("not a database")
    with pytest.raises(ValueError, match="notes.db is not an SQLite database"):
        read_view_graph(text)


def test_pair_ids_are_decoded_as_pycolmap_does():
    from colmap_sdr.colmap.records import image_pairs

    pairs = [(1, 2), (3, 5), (7, 2_000_000_000), (1, 2_147_483_646)]
    ids = np.array([pycolmap.image_pair_to_pair_id(a, b) for a, b in pairs], dtype=np.int64)
    np.testing.assert_array_equal(image_pairs(ids), [pycolmap.pair_id_to_image_pair(int(p))
                                                      for p in ids])


def test_camera_records_the_mapper_cannot_use_are_named():
    from colmap_sdr.colmap.records import camera_problem

    params = np.array([1000.0, 512.0, 384.0, 0.0]).tobytes()
    assert camera_problem(1, 2, 1024, 768, params) == ""
    assert camera_problem(1, 2, 1024.0, 768, params) == ""  # a size SQLite holds as a float
    assert camera_problem(3, 99, 1024, 768, params) == (
        "camera 3 has the model id 99, which pycolmap does not know")
    assert camera_problem(1, 2, 0, 768, params) == "camera 1 (SIMPLE_RADIAL) is 0 x 768 px"
    assert camera_problem(1, 1, 1024, 768, np.array([900.0, -5, 512, 384]).tobytes()) == (
        "camera 1 (PINHOLE) has the focal length fy = -5, which must be a positive number of at least 1 px")


def test_min_num_images_above_the_databases_images_names_the_option(tmp_path):
    from colmap_sdr import map_database

    path = tmp_path / "database.db"
    synthesize_database(path, relative_pose=True, num_frames=6)
    (tmp_path / "images").mkdir()
    with pytest.raises(ValueError, match=r"min_num_images=100 but .*database.db holds 6 images"):
        map_database(path, tmp_path / "images", tmp_path / "out", {"min_num_images": 100})
    assert not (tmp_path / "out").exists()
