import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from colmap_sdr.cli import main
from colmap_sdr.evaluation.evaluate import (
    CameraPoses,
    align_similarity,
    evaluate_reconstruction,
    load_reconstruction,
    load_reference,
)
from colmap_sdr.evaluation.plots import plot_evaluation, plot_top_view, top_view_axes

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"


def random_poses(rng: np.random.Generator, n: int) -> CameraPoses:
    rotations = Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()
    return CameraPoses(names=tuple(f"{k:04d}.jpg" for k in range(n)),
                       centres=rng.normal(size=(n, 3)) * 5.0, rotations=rotations)


def random_similarity(rng: np.random.Generator) -> tuple[float, np.ndarray, np.ndarray]:
    rotation = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
    return float(rng.uniform(0.1, 10.0)), rotation, rng.normal(size=3) * 20.0


def transformed(poses: CameraPoses, scale: float, rotation: np.ndarray, translation: np.ndarray,
                rotations: np.ndarray | None = None) -> CameraPoses:
    """``poses`` in the frame x' = s A x + t: centres move, cam_from_world becomes R A^T."""
    base = poses.rotations if rotations is None else rotations
    return CameraPoses(names=poses.names, centres=scale * poses.centres @ rotation.T + translation,
                       rotations=base @ rotation.T)


def synthetic_reconstruction(num_frames: int = 6) -> pycolmap.Reconstruction:
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 2
    options.num_frames_per_rig = num_frames
    options.num_points3D = 30
    return pycolmap.synthesize_dataset(options)


def write_strecha_scene(folder: Path, poses: CameraPoses) -> Path:
    """The Strecha format: K, 3 zeros, camera-to-world R, centre C, width, height."""
    cameras = folder / "gt_dense_cameras"
    cameras.mkdir(parents=True)
    k = [[2759.48, 0, 1520.69], [0, 2764.16, 1006.81], [0, 0, 1]]
    for name, rotation, centre in zip(poses.names, poses.rotations, poses.centres):
        values = np.concatenate([np.ravel(k), np.zeros(3), rotation.T.ravel(), centre, [3072, 2048]])
        (cameras / f"{name}.camera").write_text(" ".join(f"{v:.17g}" for v in values))
    return folder


def write_middlebury_par(path: Path, poses: CameraPoses) -> Path:
    lines = [str(len(poses))]
    for name, rotation, centre in zip(poses.names, poses.rotations, poses.centres):
        values = np.concatenate([np.eye(3).ravel(), rotation.ravel(), -rotation @ centre])
        lines.append(name + " " + " ".join(f"{v:.17g}" for v in values))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_align_similarity_recovers_a_known_transform_exactly(rng):
    points = rng.normal(size=(12, 3))
    scale, rotation, translation = random_similarity(rng)
    similarity = align_similarity(points, scale * points @ rotation.T + translation)
    assert similarity.scale == pytest.approx(scale, rel=1e-12)
    np.testing.assert_allclose(similarity.rotation, rotation, atol=1e-12)
    np.testing.assert_allclose(similarity.translation, translation, atol=1e-10)


def test_align_similarity_matches_a_numerical_least_squares_fit(rng):
    source = rng.normal(size=(15, 3))
    scale, rotation, translation = random_similarity(rng)
    target = scale * source @ rotation.T + translation + rng.normal(size=(15, 3))

    def residuals(x: np.ndarray) -> np.ndarray:
        r = Rotation.from_rotvec(x[1:4]).as_matrix()
        return (np.exp(x[0]) * source @ r.T + x[4:] - target).ravel()

    start = np.concatenate([[np.log(scale)], Rotation.from_matrix(rotation).as_rotvec(), translation])
    oracle = least_squares(residuals, start, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    similarity = align_similarity(source, target)
    ours = np.concatenate([[np.log(similarity.scale)],
                           Rotation.from_matrix(similarity.rotation).as_rotvec(), similarity.translation])
    assert np.sum(residuals(ours) ** 2) <= np.sum(oracle.fun ** 2) * (1 + 1e-10)
    np.testing.assert_allclose(ours, oracle.x, atol=1e-6)


def test_align_similarity_returns_a_rotation_for_mirrored_points(rng):
    points = rng.normal(size=(10, 3))
    similarity = align_similarity(points, points * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(similarity.rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(similarity.rotation @ similarity.rotation.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    "points, message",
    [
        (np.zeros((2, 3)), "at least 3"),
        (np.outer(np.arange(5.0), [1.0, 2.0, 3.0]), "collinear"),
        (np.ones((4, 3)), "collinear"),
    ],
)
def test_align_similarity_rejects_degenerate_input(points, message):
    with pytest.raises(ValueError, match=message):
        align_similarity(points, points)


def test_align_similarity_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="shapes"):
        align_similarity(np.zeros((4, 3)), np.zeros((5, 3)))


def test_exact_estimate_in_another_frame_has_zero_error(rng):
    truth = random_poses(rng, 9)
    scale, rotation, translation = random_similarity(rng)
    result = evaluate_reconstruction(transformed(truth, scale, rotation, translation), truth)
    assert result.num_registered == result.num_reference_images == 9
    assert result.max_centre_error_m < 1e-9
    assert result.max_rotation_error_deg < 1e-6
    assert result.nrmse < 1e-10
    # The alignment maps the estimate back: the inverse of the applied similarity.
    assert result.similarity.scale == pytest.approx(1.0 / scale)
    np.testing.assert_allclose(result.similarity.rotation, rotation.T, atol=1e-10)


def test_known_perturbations_give_known_errors(rng):
    n = 12
    estimate_frame = random_poses(rng, n)
    # Reference = exact centres + offsets orthogonal to [1, x, y, z]: their sum and their
    # cross-covariance with the centred centres vanish, so the least-squares similarity is the
    # exact one and each image's error is its offset's length.
    centred = estimate_frame.centres - estimate_frame.centres.mean(axis=0)
    basis = np.column_stack([np.ones(n), centred])
    raw = rng.normal(size=(n, 3)) * 0.05
    offsets = raw - basis @ np.linalg.lstsq(basis, raw, rcond=None)[0]
    angles_deg = rng.uniform(0.1, 5.0, size=n)
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    tilt = Rotation.from_rotvec(np.radians(angles_deg)[:, None] * axes).as_matrix()
    reference = CameraPoses(names=estimate_frame.names, centres=estimate_frame.centres + offsets,
                            rotations=estimate_frame.rotations)
    scale, rotation, translation = random_similarity(rng)
    estimate = transformed(estimate_frame, scale, rotation, translation,
                           rotations=tilt @ estimate_frame.rotations)
    result = evaluate_reconstruction(estimate, reference)
    np.testing.assert_allclose(result.centre_errors_m, np.linalg.norm(offsets, axis=1), rtol=1e-8)
    np.testing.assert_allclose(result.rotation_errors_deg, angles_deg, rtol=1e-8)
    spread = reference.centres - reference.centres.mean(axis=0)
    assert result.nrmse == pytest.approx(np.sqrt(np.sum(offsets**2) / np.sum(spread**2)), rel=1e-8)
    assert result.median_centre_error_m == pytest.approx(np.median(np.linalg.norm(offsets, axis=1)))
    assert result.max_rotation_error_deg == pytest.approx(angles_deg.max())


def test_centres_only_estimate_has_no_rotation_errors(rng):
    truth = random_poses(rng, 6)
    estimate = CameraPoses.from_centres({n: 3.0 * c for n, c in zip(truth.names, truth.centres)})
    result = evaluate_reconstruction(estimate, truth)
    assert result.rotation_errors_deg is None and np.isnan(result.median_rotation_error_deg)
    assert result.max_centre_error_m < 1e-9
    assert result.to_dict()["rotation_error_deg"]["median"] is None


def test_pycolmap_reconstruction_against_its_transformed_copy():
    truth = synthetic_reconstruction()
    estimate = pycolmap.Reconstruction(truth)
    estimate.transform(pycolmap.Sim3d(0.3, pycolmap.Rotation3d(Rotation.from_rotvec([0.3, -1.0, 2.0])
                                                               .as_matrix()), np.array([4.0, -2.0, 7.0])))
    result = evaluate_reconstruction(estimate, truth)
    assert result.num_registered == truth.num_images()
    assert result.max_centre_error_m < 1e-9 and result.max_rotation_error_deg < 1e-5


def test_unregistered_images_are_counted_and_named():
    truth = synthetic_reconstruction()
    estimate = pycolmap.Reconstruction(truth)
    dropped = next(iter(estimate.images.values()))
    estimate.deregister_frame(dropped.frame_id)
    result = evaluate_reconstruction(estimate, truth)
    assert result.num_registered == truth.num_images() - 1
    assert result.unregistered_names == (dropped.name,)
    assert result.to_dict()["unregistered_images"] == [dropped.name]
    assert dropped.name in result.summary()


def test_names_with_folders_fall_back_to_file_names(rng):
    truth = random_poses(rng, 5)
    estimate = CameraPoses(names=tuple("images/" + n for n in truth.names), centres=truth.centres,
                           rotations=truth.rotations)
    result = evaluate_reconstruction(estimate, truth)
    assert result.num_registered == 5 and result.max_centre_error_m < 1e-12


def test_colmap_model_folder_reference_round_trip(tmp_path):
    truth = synthetic_reconstruction()
    truth.write(tmp_path)
    loaded = load_reference(tmp_path)
    assert loaded.names == CameraPoses.from_reconstruction(truth).names
    np.testing.assert_allclose(loaded.centres, CameraPoses.from_reconstruction(truth).centres)
    result = evaluate_reconstruction(tmp_path, tmp_path)
    assert result.max_centre_error_m < 1e-12


def test_strecha_and_middlebury_files_give_the_written_cameras(tmp_path, rng):
    truth = random_poses(rng, 4)
    strecha = write_strecha_scene(tmp_path / "scene", truth)
    par = write_middlebury_par(tmp_path / "temple_par.txt", truth)
    for path in (strecha, strecha / "gt_dense_cameras", par, tmp_path):
        loaded = load_reference(path)
        assert loaded.names == truth.names, path
        np.testing.assert_allclose(loaded.centres, truth.centres, atol=1e-9)
        np.testing.assert_allclose(loaded.rotations, truth.rotations, atol=1e-9)


def test_bad_input_raises_clear_errors(tmp_path, rng):
    truth = random_poses(rng, 5)
    with pytest.raises(FileNotFoundError, match="no reference"):
        load_reference(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no reconstruction"):
        evaluate_reconstruction(tmp_path / "missing", truth)
    with pytest.raises(ValueError, match="not a reference"):
        load_reference(tmp_path)
    with pytest.raises(ValueError, match="not a COLMAP model"):
        load_reconstruction(tmp_path)
    (tmp_path / "image.png").write_bytes(b"\x89PNG")
    with pytest.raises(ValueError, match="not a Middlebury"):
        load_reference(tmp_path / "image.png")
    other = CameraPoses(names=tuple("x" + n for n in truth.names), centres=truth.centres)
    with pytest.raises(ValueError, match="no image names in common"):
        evaluate_reconstruction(other, truth)
    two = CameraPoses(names=truth.names[:2], centres=truth.centres[:2])
    with pytest.raises(ValueError, match="only 2 images"):
        evaluate_reconstruction(two, truth)
    with pytest.raises(ValueError, match="unique"):
        CameraPoses(names=("a", "a"), centres=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        CameraPoses(names=("a",), centres=np.full((1, 3), np.nan))


def test_top_view_axes_span_the_plane_of_a_camera_ring():
    angles = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.column_stack([10 * np.cos(angles), 10 * np.sin(angles), 0.1 * np.sin(3 * angles)])
    axes = top_view_axes(ring)
    np.testing.assert_allclose(np.abs(axes[:, 2]), 0.0, atol=1e-3)
    np.testing.assert_allclose(axes @ axes.T, np.eye(2), atol=1e-12)


def test_plots_are_written_as_png(tmp_path, rng):
    truth = random_poses(rng, 6)
    result = evaluate_reconstruction(truth, truth)
    for path in (plot_evaluation(result, tmp_path / "eval.png"),
                 plot_top_view(tmp_path / "top.png", truth.centres)):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_evaluate_prints_errors_and_writes_plot_and_json(tmp_path, capsys):
    truth = synthetic_reconstruction()
    (tmp_path / "ref").mkdir()
    truth.write(tmp_path / "ref")
    estimate = pycolmap.Reconstruction(truth)
    estimate.transform(pycolmap.Sim3d(2.0, pycolmap.Rotation3d(np.eye(3)), np.array([1.0, 0.0, 0.0])))
    (tmp_path / "est").mkdir()
    estimate.write(tmp_path / "est")
    code = main(["--log_level", "WARNING", "evaluate", "--reconstruction", str(tmp_path / "est"),
                 "--reference", str(tmp_path / "ref"), "--plot_path", str(tmp_path / "p.png"),
                 "--json_path", str(tmp_path / "e.json")])
    assert code == 0
    out = capsys.readouterr().out
    assert f"registered: {truth.num_images()} / {truth.num_images()}" in out
    report = json.loads((tmp_path / "e.json").read_text())
    assert report["centre_error_m"]["max"] < 1e-9
    assert (tmp_path / "p.png").read_bytes()[:4] == b"\x89PNG"


def test_cli_evaluate_bad_input_is_one_sentence_and_nonzero(tmp_path, capsys):
    code = main(["evaluate", "--reconstruction", str(tmp_path / "none"), "--reference", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("colmap-sdr: error:") and len(err.strip().splitlines()) == 1


@pytest.mark.slow
@pytest.mark.parametrize("relative, count", [("strecha/fountain-P11", 11),
                                             ("strecha/Herz-Jesus-P25", 25),
                                             ("middlebury/templeSparseRing", 16)])
def test_shared_ground_truth_loads_and_aligns_to_itself(relative, count):
    path = DATASETS / relative
    if not path.exists():
        pytest.skip(f"{path} is not available")
    reference = load_reference(path)
    assert len(reference) == count
    scale, rotation, translation = 0.5, Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix(), np.ones(3)
    result = evaluate_reconstruction(transformed(reference, scale, rotation, translation), reference)
    assert result.num_registered == count and result.max_centre_error_m < 1e-9


def test_ransac_centre_errors_are_exact_on_the_right_cameras_and_repeatable():
    import pycolmap

    from colmap_sdr.evaluation.evaluate import ransac_centre_errors

    options = pycolmap.SyntheticDatasetOptions()
    options.num_frames_per_rig = 12
    options.num_points3D = 60
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    truth = pycolmap.synthesize_dataset(options)
    model = pycolmap.Reconstruction(truth)
    # The model in another frame (a similarity), one camera 40 units off.
    moved = pycolmap.Sim3d(2.5, pycolmap.Rotation3d(np.array([0.1, 0.2, 0.3, 0.9])), [1.0, -2.0, 3.0])
    model.transform(moved)
    frame_id = sorted(model.reg_frame_ids())[5]
    frame = model.frame(frame_id)
    pose = frame.rig_from_world
    frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, pose.translation + [40.0, 0.0, 0.0])
    first = ransac_centre_errors(model, truth, 1.0)
    assert first.size == 12
    assert np.sum(first > 1.0) == 1 and np.sort(first)[-2] < 1e-6
    # A model that drifts (each camera further off along z, as a bent street is) has many
    # alignments with about as many inliers: the errors must not depend on the RANSAC's draws.
    options.num_frames_per_rig = 40
    truth = pycolmap.synthesize_dataset(options)
    drifting = pycolmap.Reconstruction(truth)
    rng = np.random.default_rng(0)
    for k, frame_id in enumerate(sorted(drifting.reg_frame_ids())):
        frame = drifting.frame(frame_id)
        pose = frame.rig_from_world
        centre = -(pose.rotation.inverse() * pose.translation)
        centre = centre + [0.0, 0.0, 0.05 * k] + rng.normal(0, 0.05, 3)
        frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, -(pose.rotation * centre))
    runs = [ransac_centre_errors(drifting, truth, 0.5) for _ in range(6)]
    for errors in runs[1:]:
        np.testing.assert_array_equal(errors, runs[0])



@pytest.mark.parametrize(("text", "says"), [
    ("garbage\n", "does not start with the image count"),
    ("1\nimg.png " + "x " * 21 + "\n", "holds something other than numbers"),
    ("1\nimg.png " + "nan " * 21 + "\n", "holds no rotation and translation"),
    ("1\nimg.png " + "1 " * 9 + "0 " * 12 + "\n", "holds no rotation and translation"),
])
def test_a_malformed_parameter_file_is_named(tmp_path, text, says):
    # Named with the file and the line, not numpy's or the SVD's own words.
    path = tmp_path / "bad_par.txt"
    path.write_text(text)
    with pytest.raises(ValueError, match=says):
        load_reference(path)


def test_a_binary_file_named_like_a_parameter_file_is_named(tmp_path):
    path = tmp_path / "bad_par.txt"
    path.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(ValueError, match="is not a text file"):
        load_reference(path)
