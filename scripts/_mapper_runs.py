"""Shared plumbing of the mapper benchmarks (``bench_real.py``, ``bench_mapper_scale.py``): each
mapper runs in a fresh process on its own copy of the database.

:func:`run_mapper_on_copy` snapshots the database into a work folder, runs one mapper --
``"ours"`` (``colmap_sdr.pipeline.mapper.run_mapper`` + ``write_models``, i.e.
``colmap_sdr.global_mapping``), ``"glomap"`` (``pycolmap.global_mapping``), ``"incremental"``
(``pycolmap.incremental_mapping``) or ``"incremental-priors"`` (the same with
``use_prior_position``) -- in a spawned child process with random_seed 0, times only
the mapper call (models written included), and reads the models back. Optionally it also
measures memory (the child's process tree sampled with psutil, and the largest single process
by ``getrusage``), stops a run that exceeds a time limit, and sends the child's output and log
to a file.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue as queue_module
import re
import resource
import sqlite3
import subprocess
import sys
import time
from contextlib import closing
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
# Our mapper's StageTimer logs "stage <name> ... done in <seconds> s" after each stage.
_STAGE_LINE = re.compile(r"stage (\w+) \.\.\. done in ([0-9.]+) s")
# COLMAP's global mapper logs "<Stage> done in <seconds> seconds" (global_mapper.cc, INFO).
_GLOMAP_STAGE_LINE = re.compile(r"global_mapper\.cc:\d+\] ([A-Za-z ]+?) done in ([0-9.]+) seconds")


def one_line(exc: BaseException) -> str:
    """``Type: first line of the message``, at most 160 characters, for a table cell."""
    return f"{type(exc).__name__}: {(str(exc).strip().splitlines() or [''])[0]}"[:160]


def snapshot(database: Path, copy: Path) -> None:
    """A consistent copy of a SQLite database (the backup API), even while another reads it."""
    with closing(sqlite3.connect(f"file:{database}?mode=ro", uri=True)) as source, \
            closing(sqlite3.connect(copy)) as target:
        source.backup(target)


def code_version(commit: str | None) -> str:
    """Which ``colmap_sdr`` ran: an exported commit, or the working tree (HEAD, dirty or not)."""
    if commit:
        return f"colmap_sdr of commit {commit} (exported with git archive)"
    git = ["git", "-C", str(REPO_ROOT)]
    head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run([*git, "status", "--porcelain", "--", "colmap_sdr"],
                           capture_output=True, text=True).stdout.strip()
    return (f"colmap_sdr of the working tree at HEAD {head}"
            + (", with uncommitted changes" if dirty else ""))


def _max_rss_mib() -> float:
    """Largest resident set of this process or of any child it waited for, in MiB."""
    return max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
               resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss) / 1024


def run_one(mapper: str, database: str, images: str, output: str, threads: int, queue,
            log_path: str | None = None, blas_threads: int | None = None,
            ours_options: dict | None = None) -> None:
    """Child process: run one mapper, write its models to ``output/<k>``, report the seconds.

    Puts ``("ok", seconds, timings_s, max_rss_mib)`` or ``("failed", one line)`` on ``queue``;
    ``timings_s`` is our mapper's report of seconds per stage (empty for pycolmap's mappers).
    With ``log_path``, the child's stdout and stderr (pycolmap's log included) and Python's
    logging at INFO go to that file. With ``blas_threads``, BLAS runs that many threads in
    this process (threadpoolctl). ``ours_options`` replace our mapper's defaults
    (``MapperOptions.from_dict``: tables as nested dicts).
    """
    if log_path:
        log = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                            format="%(asctime)s %(name)s %(message)s")
    try:
        import pycolmap
        # Warnings and errors only; GLOMAP's INFO lines too when logged (its stage times).
        pycolmap.logging.minloglevel = 0 if log_path and mapper == "glomap" else 1
        limits = None
        if blas_threads:
            from threadpoolctl import threadpool_limits
            limits = threadpool_limits(blas_threads, user_api="blas")
        timings: dict[str, float] = {}
        if mapper == "ours":
            from colmap_sdr.colmap.output import write_models
            from colmap_sdr.pipeline.mapper import run_mapper
            from colmap_sdr.pipeline.options import MapperOptions
            options = MapperOptions.from_dict({"num_threads": threads, "random_seed": 0,
                                               **(ours_options or {})})
            start = time.perf_counter()
            result = run_mapper(database, images, options)
            write_models(result.reconstructions, output)
            timings = dict(result.report.timings_s)
            # The report beside the models (a benchmark reads the priors it rejected).
            import json
            Path(output, "report.json").write_text(json.dumps(result.report.to_dict(),
                                                              default=str))
        else:
            options = (pycolmap.GlobalPipelineOptions() if mapper == "glomap"
                       else pycolmap.IncrementalPipelineOptions())
            options.random_seed = 0
            options.num_threads = threads
            if mapper == "incremental-priors":
                # COLMAP's prior-aware incremental mapper: position priors in every bundle
                # adjustment, a robust loss on them, no normalisation.
                options.use_prior_position = True
                options.use_robust_loss_on_prior_position = True
            call = pycolmap.global_mapping if mapper == "glomap" else pycolmap.incremental_mapping
            start = time.perf_counter()
            call(database, images, output, options)
        seconds = time.perf_counter() - start
        if limits is not None:
            limits.restore_original_limits()
        queue.put(("ok", seconds, timings, _max_rss_mib()))
    except BaseException as exc:  # noqa: BLE001 - every failure becomes a row
        queue.put(("failed", one_line(exc)))
    finally:
        sys.stdout.flush()
        sys.stderr.flush()


@dataclass
class MapperRun:
    """What one mapper run gave."""

    models: list = field(default_factory=list)  # pycolmap.Reconstruction, largest first
    seconds: float | None = None  # the mapper call; None when it failed or timed out
    failure: str = ""  # empty, or one line saying why it failed
    timed_out: bool = False
    # Our mapper's seconds per stage (its report; after a timeout, the stages its log names).
    timings_s: dict[str, float] = field(default_factory=dict)
    peak_tree_rss_mib: float | None = None  # the child and its children, summed, sampled
    max_process_rss_mib: float | None = None  # the largest single process (getrusage)
    wall_seconds: float | None = None  # the child process, from start to exit


def _tree_rss_mib(process) -> float:
    """Resident memory of ``process`` and all its descendants, in MiB (0 for ones gone)."""
    import psutil

    total = 0
    try:
        members = [process, *process.children(recursive=True)]
    except psutil.Error:
        return 0.0
    for member in members:
        try:
            total += member.memory_info().rss
        except psutil.Error:
            pass
    return total / 2**20


def _kill_tree(process) -> None:
    """Kill the child and every process it started (our mapper's refinement child, pools)."""
    import psutil

    try:
        members = process.children(recursive=True)
    except psutil.Error:
        members = []
    for member in [*members, process]:
        try:
            member.kill()
        except psutil.Error:
            pass


def stage_seconds_from_log(log_path: Path) -> dict[str, float]:
    """Seconds per stage that our mapper's log file names (the stages that finished)."""
    seconds: dict[str, float] = {}
    if log_path.is_file():
        for name, value in _STAGE_LINE.findall(log_path.read_text(errors="replace")):
            seconds[name] = seconds.get(name, 0.0) + float(value)
    return seconds


def glomap_stage_seconds(log_path: Path) -> dict[str, float]:
    """COLMAP's global mapper's seconds per stage, as its log gives them (a stage name with
    underscores, e.g. ``rotation_averaging``)."""
    seconds: dict[str, float] = {}
    for line in Path(log_path).read_text(errors="replace").splitlines():
        match = _GLOMAP_STAGE_LINE.search(line)
        if match:
            name = match.group(1).strip().lower().replace(" ", "_")
            seconds[name] = seconds.get(name, 0.0) + float(match.group(2))
    return seconds


def run_mapper_on_copy(mapper: str, database: Path, images: Path, work: Path, threads: int, *,
                       timeout_s: float | None = None, measure_memory: bool = False,
                       log: bool = False, blas_threads: int | None = None,
                       ours_options: dict | None = None) -> MapperRun:
    """Run ``mapper`` in a child process on a private copy of ``database``.

    Parameters
    ----------
    mapper : str
        ``"ours"``, ``"glomap"``, ``"incremental"`` or ``"incremental-priors"``.
    database, images : Path
    work : Path
        The copy, the models and the log go to ``work/<mapper>/``.
    threads : int
    timeout_s : float, optional
        A run still going after this many seconds is killed (with its children) and comes back
        ``timed_out``.
    measure_memory : bool
        Sample the child's process tree every 0.2 s (psutil) and take the child's ``getrusage``.
    log : bool
        Send the child's output and log to ``work/<mapper>/mapper.log``.
    blas_threads : int, optional
        BLAS threads in the child (threadpoolctl); None leaves the default.
    ours_options : dict, optional
        MapperOptions fields of our mapper that replace its defaults.

    Returns
    -------
    MapperRun
    """
    import pycolmap

    folder = work / mapper if blas_threads is None else work / f"{mapper}-blas{blas_threads}"
    output = folder / "sparse"
    output.mkdir(parents=True)
    snapshot(database, folder / "database.db")
    log_path = folder / "mapper.log" if log else None
    context = multiprocessing.get_context("spawn")
    queue = context.Queue()
    child = context.Process(target=run_one, args=(
        mapper, str(folder / "database.db"), str(images), str(output), threads, queue,
        str(log_path) if log_path else None, blas_threads, ours_options))
    start = time.perf_counter()
    child.start()
    run = MapperRun()
    process = None
    if measure_memory:
        import psutil
        process = psutil.Process(child.pid)
        run.peak_tree_rss_mib = 0.0
    status = None
    poll_s = 0.2 if measure_memory else 5.0
    while status is None:
        try:
            status = queue.get(timeout=poll_s)
        except queue_module.Empty:
            if process is not None:
                run.peak_tree_rss_mib = max(run.peak_tree_rss_mib, _tree_rss_mib(process))
            if timeout_s is not None and time.perf_counter() - start > timeout_s:
                import psutil
                _kill_tree(process or psutil.Process(child.pid))
                status = ("timeout", f"stopped after {timeout_s:.0f} s")
            elif not child.is_alive():
                status = ("failed", f"child process exited with code {child.exitcode}")
    child.join()
    run.wall_seconds = time.perf_counter() - start
    if status[0] != "ok":
        run.failure, run.timed_out = status[1], status[0] == "timeout"
        if log_path is not None and mapper == "ours":
            run.timings_s = stage_seconds_from_log(log_path)
        return run
    run.seconds, run.timings_s, run.max_process_rss_mib = status[1], status[2], status[3]
    if log_path is not None and mapper == "glomap":
        run.timings_s = glomap_stage_seconds(log_path)
    if run.peak_tree_rss_mib is not None:
        run.peak_tree_rss_mib = max(run.peak_tree_rss_mib, run.max_process_rss_mib)
    folders = [p for p in output.iterdir() if p.is_dir() and p.name.isdigit()]
    run.models = sorted((pycolmap.Reconstruction(p) for p in folders),
                        key=lambda r: r.num_reg_images(), reverse=True)
    return run
