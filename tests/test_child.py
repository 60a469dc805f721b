"""pycolmap's C++ stages run in a child process (colmap.child): results and exceptions come
back, a crash in C++ becomes one sentence, Ctrl-C stops the child at once; a vocabulary tree is
read before any work."""

from __future__ import annotations

import copy
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from colmap_sdr.colmap.child import run_in_child
from colmap_sdr.colmap.features import check_vocab_tree
from colmap_sdr.errors import ReconstructionError

from helpers import mapper_options, write_noise_images

COMMAND = [sys.executable, "-m", "colmap_sdr.cli", "--log_level", "WARNING"]


def test_the_result_and_the_exception_come_back():
    assert run_in_child(divmod, 17, 5, what="arithmetic") == (3, 2)
    with pytest.raises(ValueError, match="invalid literal"):
        run_in_child(int, "seventeen", what="parsing")


def test_a_crash_in_the_child_is_one_sentence():
    with pytest.raises(ReconstructionError, match=r"stopped during aborting \(SIGABRT\)"):
        run_in_child(os.abort, what="aborting")


def test_ctrl_c_stops_a_child_that_ignores_it(tmp_path):
    # The child sleeps 60 s and ignores SIGINT (as a C++ call does in effect); the parent
    # must stop it and pass the KeyboardInterrupt on within a few seconds.
    script = tmp_path / "waiter.py"
    script.write_text(textwrap.dedent("""
        import time
        from colmap_sdr.colmap.child import run_in_child
        try:
            run_in_child(time.sleep, 60, what="sleeping")
        except KeyboardInterrupt:
            print("interrupted")
    """))
    process = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    # Signal once the child runs (on a loaded machine the imports alone can take seconds).
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not subprocess.run(
            ["pgrep", "-P", str(process.pid)], capture_output=True).stdout.strip():
        time.sleep(0.2)
    time.sleep(0.5)
    process.send_signal(signal.SIGINT)
    start = time.monotonic()
    out, _ = process.communicate(timeout=30)
    assert out.strip() == "interrupted"
    assert time.monotonic() - start < 5


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (an orphan is reaped by init, later)."""
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux's parent-death signal")
def test_a_child_ends_when_its_parent_is_killed(tmp_path):
    # SIGKILL gives the parent no chance to stop its child, which ignores SIGINT and would
    # sleep its 60 s through (an orphaned bundle adjustment ran on for 20 minutes).
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent("""
        import time
        from colmap_sdr.colmap.child import run_in_child
        run_in_child(time.sleep, 60, what="sleeping")
    """))
    process = subprocess.Popen([sys.executable, str(script)])
    deadline = time.monotonic() + 60
    child = ""
    while time.monotonic() < deadline and not (child := subprocess.run(
            ["pgrep", "-P", str(process.pid)], capture_output=True, text=True).stdout.strip()):
        time.sleep(0.2)
    assert child, "the child did not start"
    process.kill()
    process.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _running(int(child)):
        time.sleep(0.1)
    alive = _running(int(child))
    if alive:
        os.kill(int(child), signal.SIGKILL)
    assert not alive


def write_vocab_tree(path: Path) -> Path:
    index = pycolmap.VisualIndex.create(128, 64)
    options = pycolmap.VisualIndex.BuildOptions()
    options.num_visual_words, options.num_iterations, options.num_rounds = 16, 2, 1
    descriptors = np.random.default_rng(0).random((2000, 128)).astype(np.float32)
    index.build(options, pycolmap.FeatureDescriptorsFloat(pycolmap.FeatureExtractorType.SIFT,
                                                          descriptors))
    index.write(path)
    return path


def test_vocabulary_trees_are_read_before_use(tmp_path):
    check_vocab_tree(write_vocab_tree(tmp_path / "tree.bin"))
    legacy = tmp_path / "legacy.bin"
    legacy.write_bytes(np.random.default_rng(1).bytes(5000))
    with pytest.raises(ValueError, match="is not a vocabulary tree this pycolmap .* legacy flann"):
        check_vocab_tree(legacy)


def test_a_bad_vocabulary_tree_is_one_sentence_before_extraction(tmp_path):
    images = write_noise_images(tmp_path / "images")
    tree = tmp_path / "tree.bin"
    tree.write_bytes(b"not a tree")
    output = tmp_path / "out"
    run = subprocess.run([*COMMAND, "reconstruct", images, "--output_path", output,
                          "--matcher", "vocabtree", "--vocab_tree_path", tree],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("colmap-sdr: error:") and "is not a vocabulary tree" in last
    # Refused before anything is written: no database, no lock, log or unfinished-run marker.
    assert not output.exists() or list(output.iterdir()) == []


@pytest.mark.parametrize(("signum", "expected"), [(signal.SIGINT, KeyboardInterrupt),
                                                  (signal.SIGTERM, LookupError)])
def test_a_signal_swallowed_inside_the_block_is_delivered_after_it(signum, expected):
    """A call that catches the exception the signal raised (as pycolmap's bundle adjustment
    did) does not lose the signal: the previous handler gets it when the block ends."""
    from colmap_sdr.colmap.signals import signals_kept

    def on_sigterm(number, frame):
        raise LookupError("terminated")

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    went_on = []
    try:
        with pytest.raises(expected):
            with signals_kept():
                try:
                    signal.raise_signal(signum)
                    time.sleep(0.1)
                except KeyboardInterrupt:
                    pass  # swallowed, as inside pycolmap
                went_on.append(True)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert went_on == [True]
    assert signal.getsignal(signal.SIGTERM) is previous


def test_the_refinement_runs_in_a_child_whose_log_reaches_the_caller(tmp_path, caplog):
    # Bundle adjustment is one C++ call per round (tens of seconds on a few hundred images);
    # only in another process can Ctrl-C stop it at once. Its log lines come back as records.
    from colmap_sdr.pipeline.mapper import run_mapper

    from helpers import synthesize

    synthesize(tmp_path / "database.db", point2d_stddev_px=0.5)
    with caplog.at_level(logging.INFO, logger="colmap_sdr"):
        result = run_mapper(tmp_path / "database.db", tmp_path,
                            mapper_options(refine_in_child_min_correspondences=0))
    rounds = [r for r in caplog.records if r.getMessage().startswith("bundle adjustment round")]
    assert rounds and all(r.process != os.getpid() for r in rounds)
    assert {r.name for r in rounds} == {"colmap_sdr.colmap.model_refinement"}
    assert result.report.timings_s["bundle_adjustment"] > 0  # the child's timer came back
    assert result.reconstructions[0].num_reg_images() == 12


def test_a_small_refinement_runs_in_the_mappers_process(tmp_path, caplog):
    # 12 images and a few thousand correspondences: every pycolmap call lasts hundredths of a
    # second, and waiting for the child's start-up would be most of the refinement's time.
    from colmap_sdr.pipeline.mapper import run_mapper

    from helpers import synthesize

    synthesize(tmp_path / "database.db", point2d_stddev_px=0.5)
    with caplog.at_level(logging.INFO, logger="colmap_sdr"):
        small = run_mapper(tmp_path / "database.db", tmp_path)
    rounds = [r for r in caplog.records if r.getMessage().startswith("bundle adjustment round")]
    assert rounds and all(r.process == os.getpid() for r in rounds)
    assert small.report.timings_s["bundle_adjustment"] > 0
    assert small.reconstructions[0].num_reg_images() == 12


def test_ctrl_c_while_the_refinement_runs_stops_its_child(tmp_path):
    # The child's call (a stand-in for a bundle-adjustment round) ignores SIGINT and sleeps;
    # Ctrl-C must reach the caller within seconds and leave no process behind.
    script = tmp_path / "refiner.py"
    script.write_text(textwrap.dedent("""
        import os, sys, time
        from colmap_sdr.colmap.child import started_child
        with started_child() as child:
            child.run(print, "ready", what="warming up")
            try:
                child.run(time.sleep, 60, what="triangulation and bundle adjustment")
            except KeyboardInterrupt:
                print("interrupted", child._process is None, flush=True)
    """))
    process = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    children = subprocess.run(["pgrep", "-P", str(process.pid)], capture_output=True,
                              text=True).stdout.split()
    assert len(children) == 1  # one child served both calls
    process.send_signal(signal.SIGINT)
    start = time.monotonic()
    out, _ = process.communicate(timeout=30)
    assert out.strip() == "interrupted True"
    assert time.monotonic() - start < 5
    assert not os.path.exists(f"/proc/{children[0]}")


def test_a_dead_child_is_replaced_at_the_next_call():
    from colmap_sdr.colmap.child import started_child

    with started_child() as child:
        with pytest.raises(ReconstructionError, match="SIGABRT"):
            child.run(os.abort, what="aborting")
        assert child.run(divmod, 9, 4, what="arithmetic") == (2, 1)


def test_reconstructions_travel_between_processes_exactly(tmp_path):
    from helpers import synthesize

    truth = synthesize(tmp_path / "database.db", point2d_stddev_px=0.5)
    # copy.copy pickles and unpickles here; the child's result comes back the same way.
    back = run_in_child(copy.copy, truth, what="copying")
    assert back.num_reg_images() == truth.num_reg_images()
    assert back.num_points3D() == truth.num_points3D()
    for image_id, image in truth.images.items():
        assert np.array_equal(back.images[image_id].cam_from_world().matrix(),
                              image.cam_from_world().matrix())
    assert back.compute_mean_reprojection_error() == truth.compute_mean_reprojection_error()


def test_the_child_imports_the_colmap_sdr_of_its_parent(tmp_path, monkeypatch):
    # A benchmark that runs an exported commit puts it first on sys.path; the refinement's
    # child must run that code too, not the installed package (it did not: the refinement of
    # every "--commit" run was the working tree's).
    import colmap_sdr
    from colmap_sdr.colmap.child import started_child

    # Another colmap_sdr first on the interpreter's own path: the child must not take it.
    (tmp_path / "colmap_sdr").mkdir()
    (tmp_path / "colmap_sdr" / "__init__.py").write_text("raise ImportError('the other one')\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    monkeypatch.chdir(tmp_path)  # and in the working directory, which "python -c" puts first
    with started_child() as child:
        found = child.run(eval, "__import__('colmap_sdr').__file__", what="a lookup")
    assert Path(found).resolve() == Path(colmap_sdr.__file__).resolve()


def test_a_vocabulary_tree_without_its_matcher_is_one_sentence(tmp_path):
    # Exhaustive matching reads no tree: a path given with it (a typo, or --matcher left out)
    # would be ignored without a word.
    images = write_noise_images(tmp_path / "images")
    run = subprocess.run([*COMMAND, "reconstruct", images, "--output_path", tmp_path / "out",
                          "--vocab_tree_path", tmp_path / "no_such_tree.bin"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert "--vocab_tree_path is read only by --matcher vocabtree" in last
    assert not (tmp_path / "out").exists()
