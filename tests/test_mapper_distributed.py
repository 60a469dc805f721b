"""The mapper's switch to the distributed SDR (seed section 3, Table 1 step 9') and the CLI's
--scheduler flag, on a synthetic database whose view graph is a band (each image matched to
its nearest few in sequence), so that small patches with 1-hop overlaps exist."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_sdr import LocationOptions, MapperOptions, estimate_locations, run_mapper
from colmap_sdr.cli import build_parser, main
from colmap_sdr.pipeline.presets import reconstruct_flag_overrides
from colmap_sdr.locations.distributed import DistributedOptions
from colmap_sdr.locations.distributed import executors
from colmap_sdr.pipeline.presets import build_options
from helpers import delete_pairs, errors, mapper_options, synthesize

NUM_IMAGES = 20
BANDWIDTH = 4  # images i and j are matched when |i - j| <= BANDWIDTH


@pytest.fixture(scope="module")
def band_scene(tmp_path_factory) -> tuple[Path, pycolmap.Reconstruction]:
    folder = tmp_path_factory.mktemp("band_scene")
    database = folder / "database.db"
    truth = synthesize(database, num_frames=NUM_IMAGES, point2d_stddev_px=0.5)
    ids = sorted(truth.images)
    far = [(a, b) for a, b in itertools.combinations(ids, 2)
           if abs(ids.index(a) - ids.index(b)) > BANDWIDTH]
    delete_pairs(database, far)
    return database, truth


def distributed(max_patch_size: int) -> DistributedOptions:
    return DistributedOptions(max_patch_size=max_patch_size, executor="serial", show_progress=False)


def test_large_rigid_model_goes_to_the_distributed_sdr(band_scene, tmp_path):
    database, truth = band_scene
    result = run_mapper(database, tmp_path, MapperOptions(distributed=distributed(10)))
    model = result.report.models[0]
    assert model.location_method == "sdr-distributed"
    assert model.num_patches >= 2
    assert model.location_status == "SOLVED"
    assert model.certified is True and model.spectral_gap > 0.9
    assert result.report.num_reg_images == NUM_IMAGES and result.report.left_out_images == []
    rotation, centre = errors(result.reconstructions[0], truth)
    extent = np.ptp([im.projection_center() for im in truth.images.values()], axis=0).max()
    assert rotation.max() < 0.2
    assert centre.max() < 0.02 * extent

    # The stitched SDR centres alone (no bundle adjustment) are a similarity of the truth, with
    # the sign set by cheirality: no reflection is left.
    names = sorted(result.sdr_locations)
    assert len(names) == NUM_IMAGES
    sdr = np.array([result.sdr_locations[name] for name in names])
    true = np.array([truth.find_image_with_name(name).projection_center() for name in names])
    sdr_c, true_c = sdr - sdr.mean(0), true - true.mean(0)
    u, s, vt = np.linalg.svd(true_c.T @ sdr_c)
    assert np.linalg.det(u @ vt) > 0
    scale = s.sum() / (sdr_c**2).sum()
    residual = np.linalg.norm(scale * sdr_c @ (u @ vt).T - true_c, axis=1)
    assert residual.max() < 0.05 * np.linalg.norm(true_c, axis=1).max()


def test_small_models_and_the_ls_baseline_stay_on_one_solve(band_scene, tmp_path):
    database, _ = band_scene
    for options in (
        MapperOptions(distributed=distributed(NUM_IMAGES)),
        MapperOptions(distributed=distributed(10), locations=LocationOptions(method="ls")),
    ):
        model = run_mapper(database, tmp_path, options).report.models[0]
        assert model.num_patches == 0
        assert model.location_method == options.locations.method


def test_distributed_options_from_a_config_table():
    options = MapperOptions.from_dict({"distributed": {"max_patch_size": 70, "executor": "serial"}})
    assert options.distributed.max_patch_size == 70 and options.distributed.executor == "serial"
    with pytest.raises(ValueError, match="unknown option distributed.patch_count"):
        MapperOptions.from_dict({"distributed": {"patch_count": 3}})
    with pytest.raises(ValueError, match="max_patch_size"):
        MapperOptions.from_dict({"distributed": {"max_patch_size": 1}})


def test_reconstruct_scheduler_flag_selects_the_dask_executor(tmp_path):
    parser = build_parser()
    flags = ["reconstruct", str(tmp_path), "--output_path", str(tmp_path / "out")]
    args = parser.parse_args([*flags, "--scheduler", "tcp://10.0.0.1:8786"])
    options = build_options(args.preset, args.config, reconstruct_flag_overrides(vars(args))).mapper
    assert options.distributed.executor == "dask"
    assert options.distributed.scheduler_address == "tcp://10.0.0.1:8786"
    args = parser.parse_args(flags)
    options = build_options(args.preset, args.config, reconstruct_flag_overrides(vars(args))).mapper
    assert options.distributed.executor == "process"


def test_mapper_cli_solves_the_patches_on_a_dask_scheduler(band_scene, tmp_path, capsys):
    distributed_ = pytest.importorskip("dask.distributed")
    database, truth = band_scene
    config = tmp_path / "patches.toml"
    config.write_text("[mapper.distributed]\nmax_patch_size = 10\nshow_progress = false\n")
    with distributed_.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                   dashboard_address=None) as cluster:
        code = main(["--log_level", "WARNING", "mapper", "--database_path", str(database),
                     "--image_path", str(tmp_path), "--output_path", str(tmp_path / "out"),
                     "--config", str(config), "--scheduler", cluster.scheduler_address])
        # The patch SDRs went through that scheduler, not a local pool.
        assert len(cluster.scheduler.transition_log) > 0
    assert code == 0, capsys.readouterr().err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    models = report["mapper"]["models"]
    assert models[0]["location_method"] == "sdr-distributed" and models[0]["num_patches"] >= 2
    reconstruction = pycolmap.Reconstruction(tmp_path / "out" / "0")
    assert reconstruction.num_reg_images() == NUM_IMAGES
    rotation, _ = errors(reconstruction, truth)
    assert rotation.max() < 0.2


def third_patch_fails():
    """A patch solver whose third call fails (the third of four patches, at an end of the
    band), the others solved by estimate_locations."""
    calls = []

    def solve(edges, directions, num_nodes, options):
        calls.append(num_nodes)
        if len(calls) == 3:
            raise RuntimeError("lost worker")
        return estimate_locations(edges, directions, num_nodes, options)

    return solve


def test_cameras_outside_every_usable_patch_leave_the_model(band_scene, tmp_path, monkeypatch):
    # One patch's SDR (the third of four, at an end of the band) fails with no retry: its
    # cameras that no other patch covers are NaN in the distributed result and must be
    # reported as left out, not posed.
    database, truth = band_scene
    # The mapper passes no patch solver: the default one, estimate_locations, is replaced where
    # the patch SDRs look it up (the serial executor runs them in this process).
    monkeypatch.setattr(executors, "estimate_locations", third_patch_fails())
    # Not cut into smaller patches (max_split_depth 0): the failed patch's cameras stay out.
    options = mapper_options(distributed=dataclasses.replace(distributed(10), max_retries=0,
                                                            max_split_depth=0),
                            register_left_out=False)
    result = run_mapper(database, tmp_path, options)
    left_out = [e for e in result.report.left_out_images
                if "outside every usable patch" in e["reason"]]
    assert left_out, "the failed patch covered no camera alone; the test needs another scene"
    assert result.report.models[0].location_status == "PARTIAL"
    assert result.report.num_reg_images == NUM_IMAGES - len(left_out)
    registered = {result.reconstructions[0].image(k).name
                  for k in result.reconstructions[0].reg_image_ids()}
    assert registered.isdisjoint(e["image_name"] for e in left_out)
    assert set(result.sdr_locations) == registered
    rotation, _ = errors(result.reconstructions[0], truth)
    assert rotation.max() < 0.2


def test_cameras_outside_every_usable_patch_are_registered_by_resection(band_scene, tmp_path,
                                                                       monkeypatch):
    # The same failed patch; with resection (the default) its cameras join the model.
    database, truth = band_scene
    monkeypatch.setattr(executors, "estimate_locations", third_patch_fails())
    options = MapperOptions(distributed=dataclasses.replace(distributed(10), max_retries=0,
                                                            max_split_depth=0))
    result = run_mapper(database, tmp_path, options)
    assert result.report.left_out_images == []
    assert result.report.num_reg_images == NUM_IMAGES
    by = {e["image_name"]: e["posed_by"] for e in result.report.posed_images}
    resected = {name for name, how in by.items() if how == "resection"}
    assert resected and resected.isdisjoint(result.sdr_locations)
    assert {how for name, how in by.items() if name not in resected} == {"sdr-distributed"}
    rotation, _ = errors(result.reconstructions[0], truth)
    assert rotation.max() < 0.2


def test_a_failed_patch_is_solved_again_as_smaller_patches(band_scene, tmp_path, monkeypatch):
    # The same failed patch with the default max_split_depth: its nodes are cut into smaller
    # patches that solve, and every camera is posed by the distributed SDR.
    database, truth = band_scene
    monkeypatch.setattr(executors, "estimate_locations", third_patch_fails())
    options = MapperOptions(distributed=dataclasses.replace(distributed(10), max_retries=0))
    result = run_mapper(database, tmp_path, options)
    assert result.report.left_out_images == []
    assert result.report.models[0].location_status == "SOLVED"
    by = {e["image_name"]: e["posed_by"] for e in result.report.posed_images}
    assert set(by.values()) == {"sdr-distributed"} and len(by) == NUM_IMAGES
    rotation, _ = errors(result.reconstructions[0], truth)
    assert rotation.max() < 0.2


def test_patch_graph_components_become_models_and_merge_by_resection(band_scene, tmp_path,
                                                                     monkeypatch):
    # The partition forced to two halves sharing one camera, and no extension: the patch
    # graph stays in two components, each located in its own frame. Without resection they are
    # two models; with it (the default) the larger registers the other's cameras.
    from colmap_sdr.locations.distributed import estimate as distributed_estimate

    database, truth = band_scene
    halves = [np.arange(0, 12), np.arange(11, NUM_IMAGES)]
    monkeypatch.setattr(distributed_estimate, "partition_graph", lambda *args, **kwargs: halves)
    split = dataclasses.replace(distributed(10), disconnected_patch_graph="largest")
    apart = run_mapper(database, tmp_path, mapper_options(distributed=split,
                                                         register_left_out=False))
    assert [m.num_reg_images() for m in apart.reconstructions.values()] == [12, 8]
    assert apart.report.left_out_images == []
    for model in apart.reconstructions.values():
        rotation, centre = errors(model, truth)
        assert rotation.max() < 0.2
    merged = run_mapper(database, tmp_path, MapperOptions(distributed=split))
    assert len(merged.reconstructions) == 1
    assert merged.reconstructions[0].num_reg_images() == NUM_IMAGES
    rotation, _ = errors(merged.reconstructions[0], truth)
    assert rotation.max() < 0.2
