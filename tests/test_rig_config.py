"""Setting rigs up: ``reconstruct`` with a rig configuration in COLMAP's rig_configurator JSON
format (issue 28): one camera per folder, rigs and frames written before matching, a metric
model from the known sensor poses; bad configurations are one sentence before any work."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest

from colmap_sdr import reconstruct
from colmap_sdr.evaluation.evaluate import evaluate_reconstruction
from colmap_sdr.evaluation.poses import CameraPoses
from colmap_sdr.pipeline.reconstruct import run_reconstruct

FOLDERS = {1: "left", 2: "right"}


@pytest.fixture(scope="module")
def stereo_images(tmp_path_factory):
    """A rendered stereo rig of 8 frames in left/ and right/ (pycolmap's synthetic images),
    the rig configuration with the right camera's known pose, and the truth."""
    root = tmp_path_factory.mktemp("stereo")
    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_cameras_per_rig, options.num_frames_per_rig = 1, 2, 8
    options.num_points3D = 300
    options.camera_width, options.camera_height = 800, 600
    options.camera_params = [1000.0, 400.0, 300.0, 0.0]
    options.sensor_from_rig_translation_stddev = 0.3
    truth = pycolmap.synthesize_dataset(options)
    rendered = root / "rendered"
    rendered.mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), truth, rendered)
    images = root / "images"
    names = {}
    for image in truth.images.values():
        frame = image.name.split("_")[1]
        target = images / FOLDERS[image.camera_id] / frame
        target.parent.mkdir(parents=True, exist_ok=True)
        (rendered / image.name).rename(target)
        names[image.name] = f"{FOLDERS[image.camera_id]}/{frame}"
    pose = truth.rig(1).sensor_from_rig(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 2))
    x, y, z, w = pose.rotation.quat
    config = root / "rig.json"
    config.write_text(json.dumps([{"cameras": [
        {"image_prefix": "left/", "ref_sensor": True},
        {"image_prefix": "right/", "cam_from_rig_rotation": [w, x, y, z],
         "cam_from_rig_translation": list(pose.translation)}]}]))
    return images, config, truth, names


def test_reconstruct_takes_a_rig_configuration(stereo_images, tmp_path):
    images, config, truth, names = stereo_images
    out = tmp_path / "out"
    run = run_reconstruct(images, out, {"extraction": {"rig_config_path": str(config)},
                                        "mapper": {"refinement": {"extract_colors": False}}})
    with pycolmap.Database.open(out / "database.db") as database:
        frames = database.read_all_frames()
        assert len(database.read_all_cameras()) == 2  # one per folder
    assert len(frames) == 8 and all(len(frame.data_ids) == 2 for frame in frames)
    model = run.reconstructions[0]
    assert model.num_reg_images() == 16
    renamed = pycolmap.Reconstruction(truth)
    for image in renamed.images.values():
        image.name = names[image.name]
    errors = evaluate_reconstruction(model, CameraPoses.from_reconstruction(renamed))
    assert errors.similarity.scale == pytest.approx(1.0, abs=0.02)  # metric, from the rig
    rigs = run.report["mapper"]["models"][0]["rigs"]
    assert rigs["calibration"] == "database, held" and rigs["metric"]
    expected = truth.rig(1).sensor_from_rig(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 2))
    (found,) = model.rigs[next(iter(model.rigs))].non_ref_sensors.values()
    np.testing.assert_allclose(found.translation, expected.translation, atol=1e-6)
    assert "rigs: 8 frames of 2 sensors, calibration database, held, metric" in (
        out / "report.txt").read_text()


@pytest.mark.parametrize("text, message", [
    (None, "does not exist"),
    ("{not json", "is not JSON"),
    ('{"cameras": []}', "a list of rigs"),
    ('[{"cameras": [{"image_prefix": "left/"}]}]', "exactly one camera"),
    ('[{"cameras": [{"ref_sensor": true}]}]', 'needs an "image_prefix"'),
    ('[{"cameras": [{"image_prefix": "left/", "ref_sensor": true}, {"image_prefix": "right/", '
     '"cam_from_rig_rotation": [0, 0, 0, 0], "cam_from_rig_translation": [1, 0, 0]}]}]',
     "unit quaternion"),
    ('[{"cameras": [{"image_prefix": "left/", "ref_sensor": true}, {"image_prefix": "right/", '
     '"cam_from_rig_rotation": [1, 0, 0], "cam_from_rig_translation": [1, 0, 0]}]}]',
     "expected 4 finite numbers"),
    ('[{"cameras": [{"image_prefix": "left/", "ref_sensor": true}, {"image_prefix": "right/", '
     '"cam_from_rig_rotation": [1, 0, 0, 0]}]}]', "gives only one of"),
])
def test_a_bad_rig_configuration_is_one_sentence_before_any_work(stereo_images, tmp_path,
                                                                  text, message):
    images = stereo_images[0]
    config = tmp_path / "rig.json"
    if text is not None:
        config.write_text(text)
    out = tmp_path / "out"
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        reconstruct(images, out, {"extraction": {"rig_config_path": str(config)}})
    assert not out.exists() or not any(out.iterdir())


def test_a_rig_configuration_that_fits_no_image_is_one_sentence(stereo_images, tmp_path):
    images = stereo_images[0]
    config = tmp_path / "rig.json"
    config.write_text(json.dumps([{"cameras": [{"image_prefix": "left/", "ref_sensor": True},
                                               {"image_prefix": "middle/"}]}]))
    with pytest.raises(ValueError, match="does not fit the images"):
        reconstruct(images, tmp_path / "out", {"extraction": {"rig_config_path": str(config)}})


def test_the_command_line_takes_a_rig_configuration(stereo_images, tmp_path, capsys):
    from colmap_sdr.cli import main

    images, config = stereo_images[:2]
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    assert main(["--log_level", "WARNING", "reconstruct", str(images), "--output_path",
                 str(tmp_path / "refused"), "--rig_config_path", str(bad)]) != 0
    err = capsys.readouterr().err
    assert "a list of rigs" in err and len(err.strip().splitlines()) == 1
    assert main(["--log_level", "WARNING", "reconstruct", str(images), "--output_path",
                 str(tmp_path / "out"), "--rig_config_path", str(config)]) == 0
    with pycolmap.Database.open(tmp_path / "out" / "database.db") as database:
        assert sum(len(frame.data_ids) == 2 for frame in database.read_all_frames()) == 8
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["mapper"]["models"][0]["rigs"]["metric"]
