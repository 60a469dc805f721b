"""From an image folder, or a database COLMAP made, to written models and a report.

``reconstruct`` builds ``OUT/database.db`` (:func:`colmap_sdr.colmap.features.build_database`:
SIFT, matching, verification with relative poses), runs the global mapper
(:func:`colmap_sdr.pipeline.mapper.run_mapper`), and writes each model to ``OUT/sparse/<k>/`` in
COLMAP's binary format with a PLY of its points, plus the run report (``report.json``,
``report.txt``, ``cameras.png``). pycolmap's own log goes to ``OUT/pycolmap.log``.
``map_database`` is the drop-in for ``colmap global_mapper``: the user's database is checked first
(:func:`colmap_sdr.colmap.database.check_database`) and never written. Each checks its arguments
once, before anything is written; ``run_reconstruct`` and ``run_map_database`` do the same and
also return the report they wrote (the CLI prints it).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..colmap.database import check_database
from ..colmap.scratch import scratch_folder_in
from ..colmap.features import (
    DatabaseSummary,
    ImageListing,
    build_database,
    check_image_count,
    database_image_names,
    list_images,
)
from ..colmap.disk_space import full_disk_named
from ..colmap.rigs import check_rig_config
from ..colmap.manifest import LOG_NAME
from ..colmap.output import (
    DATABASE_NAME,
    check_output,
    export_models,
    output_lock,
    prepare_output,
    pycolmap_log_to,
)
from ..colmap.provenance import record_path, unchanged_images
from ..colmap.staging import staged_results
from ..colmap.vocab_tree import check_vocab_tree
from ..core.options import check_bool, check_path, coerce_options
from ..locations.distributed.executors import check_executor
from .mapper import run_checked_mapper
from .options import MapperOptions, ReconstructOptions
from .report import build_report, write_report

if TYPE_CHECKING:
    import pycolmap

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOutput:
    """What one ``reconstruct`` or ``map_database`` run wrote."""

    reconstructions: dict[int, pycolmap.Reconstruction]  # models largest first
    report: dict[str, Any]  # as written to report.json
    files: dict[str, Path]  # the report's files by kind ("json", "text", "plot")


def _map_and_report(
    database_path: Path,
    image_path: Path,
    folder: Path,
    model_folders: str,
    options: MapperOptions,
    *,
    recorded_options: ReconstructOptions | MapperOptions,
    start: float,
    timings_s: dict[str, float] | None = None,
    listing: ImageListing | None = None,
    summary: DatabaseSummary | None = None,
) -> RunOutput:
    """Run the mapper, export the models and write the report (pycolmap's log already captured;
    the arguments checked).

    ``recorded_options`` are the run's options as the report names them.
    """
    result = run_checked_mapper(database_path, image_path, options)
    export_start = time.perf_counter()
    models_path = folder / model_folders if model_folders else folder
    # Every new file is written aside first; the earlier results are replaced only once all
    # are, so a run that fails keeps them.
    with staged_results(folder, model_folders=model_folders) as staged:
        export_models(result.reconstructions, staged.models_path)
        timings = {**(timings_s or {}), "mapper": result.report.timings_s["total"],
                   "export": time.perf_counter() - export_start}
        database = None
        if summary is not None:
            database = {k: v for k, v in dataclasses.asdict(summary).items()
                        if k not in ("path", "extraction_s", "matching_s")}
        report = build_report(
            result,
            inputs={"image_path": image_path, "output_path": folder,
                    "database_path": database_path,
                    "options": dataclasses.asdict(recorded_options)},
            database=database,
            skipped_files=list(listing.skipped) if listing else None,
            timings_s={**timings, "total": time.perf_counter() - start},
        )
        written = write_report(staged.staging, report, result.reconstructions)
        staged.commit(also_owned=[folder / LOG_NAME])
        written = {kind: staged.final_path(path) for kind, path in written.items()}
    logger.info("report written to %s", written["json"])
    logger.info("%d model(s) written to %s ... done in %.1f s",
                len(result.reconstructions), models_path, time.perf_counter() - start)
    return RunOutput(reconstructions=result.reconstructions, report=report, files=written)


def reconstruct(
    image_path: str | Path,
    output_path: str | Path,
    options: ReconstructOptions | Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> dict[int, pycolmap.Reconstruction]:
    """Reconstruct cameras and points from a folder of images.

    Parameters
    ----------
    image_path : str or Path
        Folder of images (subfolders included); other files are skipped with a warning.
    output_path : str or Path
        Receives ``database.db``, ``sparse/<k>/`` (COLMAP binary with ``points.ply``),
        ``report.json``, ``report.txt``, ``cameras.png`` and ``pycolmap.log``.
    options : ReconstructOptions or dict, optional
        A dict is read by :meth:`ReconstructOptions.from_dict`.
    overwrite : bool
        Replace the results of an earlier run in ``output_path`` (only the files its manifest
        lists, once the new ones are all written), reusing its database.

    Returns
    -------
    dict of int to pycolmap.Reconstruction
        Models largest first, as ``pycolmap.global_mapping`` returns them.

    Raises
    ------
    FileNotFoundError
        No image folder.
    ValueError
        A non-empty output folder without ``overwrite``, a file no earlier run wrote where the
        results go, an output folder that is or lies inside the image folder, or ``overwrite``
        not True or False.
    OSError
        A file could not be written; ``errno.ENOSPC`` (its path the file or folder) on a full
        disk.
    ReconstructionError
        Too few usable images, no verified pair, or no rigid component of enough cameras.

    Examples
    --------
    >>> models = reconstruct("images", "out")  # doctest: +SKIP
    >>> models[0].num_reg_images()  # doctest: +SKIP
    """
    return run_reconstruct(image_path, output_path, options, overwrite=overwrite).reconstructions


def run_reconstruct(
    image_path: str | Path,
    output_path: str | Path,
    options: ReconstructOptions | Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> RunOutput:
    """:func:`reconstruct`, returning the report it wrote beside the models."""
    check_path(image_path, "image_path")
    check_path(output_path, "output_path")
    check_bool({"overwrite": overwrite}, "overwrite")
    options = coerce_options(options, ReconstructOptions)
    # A Dask cluster the run cannot reach is refused before any image is read.
    check_executor(options.mapper.distributed, None)
    start = time.perf_counter()
    image_path = Path(image_path)
    if not image_path.is_dir():
        raise FileNotFoundError(f"no image folder at {image_path}")
    # Every check that needs no pycolmap work comes before anything is written.
    database_path = check_output(output_path, overwrite=overwrite,
                                 image_path=image_path) / DATABASE_NAME
    listing = list_images(image_path, known=unchanged_images(
        database_path, image_path, database_image_names(database_path)))
    check_image_count(len(listing.names), image_path, options.mapper.min_num_images)
    if options.matching.matcher == "vocabtree":
        check_vocab_tree(options.matching.vocab_tree_path)
    if options.extraction.rig_config_path:
        check_rig_config(options.extraction.rig_config_path)
    # A failed run leaves its database (with its record and SQLite's side files) and the log;
    # the same command then resumes from them.
    run_files = (DATABASE_NAME, record_path(database_path).name, LOG_NAME,
                 *(DATABASE_NAME + side for side in ("-journal", "-wal", "-shm")))
    folder = prepare_output(output_path, overwrite=overwrite, inputs={"image folder": image_path})
    with full_disk_named(folder), output_lock(folder, run_files), scratch_folder_in(folder), \
            pycolmap_log_to(folder / LOG_NAME):
        summary = build_database(
            image_path, database_path, options.extraction, options.matching,
            min_num_images=options.mapper.min_num_images, image_names=listing.names,
            random_seed=options.mapper.random_seed,
        )
        # Its records, once (the mapper reads it unchecked): a database reused from an earlier
        # run may hold any of them.
        check_database(database_path)
        return _map_and_report(
            database_path, image_path, folder, "sparse", options.mapper,
            recorded_options=options, start=start, listing=listing, summary=summary,
            timings_s={"extraction": summary.extraction_s, "matching": summary.matching_s},
        )


def map_database(
    database_path: str | Path,
    image_path: str | Path,
    output_path: str | Path,
    options: MapperOptions | Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> dict[int, pycolmap.Reconstruction]:
    """``colmap global_mapper`` on a database COLMAP made: models in ``output_path/<k>/``.

    Like :func:`colmap_sdr.pipeline.mapper.global_mapping`, plus the checks a user-supplied database
    needs (:func:`check_database`), a refusal to write into a non-empty folder without
    ``overwrite``, ``points.ply`` per model, the report and pycolmap's log in ``output_path``.
    The database is never modified.

    Raises
    ------
    FileNotFoundError
        No database or image folder.
    ValueError
        Not a COLMAP database pycolmap reads, a record it cannot use, fewer images than
        ``min_num_images``, a non-empty output folder without ``overwrite``, a file no earlier
        run wrote where the results go, or ``overwrite`` not True or False.
    OSError
        As :func:`reconstruct`.
    ReconstructionError
        The database is locked, or the mapper cannot go on.
    """
    return run_map_database(database_path, image_path, output_path, options,
                            overwrite=overwrite).reconstructions


def run_map_database(
    database_path: str | Path,
    image_path: str | Path,
    output_path: str | Path,
    options: MapperOptions | Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> RunOutput:
    """:func:`map_database`, returning the report it wrote beside the models."""
    start = time.perf_counter()
    for value, name in ((database_path, "database_path"), (image_path, "image_path"),
                        (output_path, "output_path")):
        check_path(value, name)
    check_bool({"overwrite": overwrite}, "overwrite")
    options = coerce_options(options, MapperOptions)
    database_path, image_path = Path(database_path), Path(image_path)
    check_database(database_path, min_num_images=options.min_num_images)
    if not image_path.is_dir():
        raise FileNotFoundError(f"no image folder at {image_path}")
    check_executor(options.distributed, None)
    folder = prepare_output(
        output_path, overwrite=overwrite, model_folders="",
        inputs={"database": database_path, "image folder": image_path},
    )
    with full_disk_named(folder), output_lock(folder), scratch_folder_in(folder), \
            pycolmap_log_to(folder / LOG_NAME):
        return _map_and_report(
            database_path, image_path, folder, "", options, recorded_options=options,
            start=start,
        )
