"""Output folders and what goes into them: checking a folder, writing models in COLMAP's binary
format with a PLY of their points, pycolmap's own log captured to a file, and the manifest of
what a run wrote, so that ``--overwrite`` replaces exactly that and never a user's file.

A run owns only what an earlier run of colmap-sdr listed in the folder's manifest (or what a run
that failed there left, :data:`UNFINISHED_NAME`). Any other file where the run would write its
results is refused before any work (:func:`~.manifest.files_in_the_way`). The new results are written into
a scratch folder first and moved into place together (:class:`~.staging.StagedResults`), so the earlier
ones are replaced only once every new file is complete, and are put back if a move fails.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import pycolmap

from ..errors import ReconstructionError
from .manifest import (LOG_NAME, MANIFEST_NAME, MODEL_FILES, UNFINISHED_NAME,
                       _model_folder_holding, _refuse_files_in_the_way, _unfinished_files,
                       model_files_in, record_log_start)
from .scratch import SCRATCH_NAME

PYCOLMAP_VERSION: str = pycolmap.__version__  # for the run report

DATABASE_NAME = "database.db"


# Held by the run writing into the folder: a second run into the same folder is refused.
LOCK_NAME = ".colmap-sdr.lock"


# glog's destination is process-wide state; this mirrors it, so that a child process running a
# pycolmap stage (colmap.child) can log to the same file.
_active_log_bases: list[str] = []


def active_log_base() -> str | None:
    """The glog file base of the innermost :func:`pycolmap_log_to` block, or None."""
    return _active_log_bases[-1] if _active_log_bases else None


@contextlib.contextmanager
def pycolmap_log_to(path: str | Path) -> Iterator[Path]:
    """Send pycolmap's (glog) log to the file ``path`` instead of the terminal, for the block.

    glog names a log file ``<base><date>-<time>.<pid>``; the file is closed and renamed to
    ``path`` when the block ends. Errors still reach stderr (glog's stderrthreshold).
    """
    path = Path(path)
    glog = pycolmap.logging
    base = path.with_name(f".{path.name}.")
    saved = glog.alsologtostderr, glog.logtostderr
    glog.logtostderr = False
    glog.alsologtostderr = False
    glog.set_log_destination(glog.INFO, str(base))
    # The INFO file holds every severity; no separate WARNING/ERROR files.
    glog.set_log_destination(glog.WARNING, "")
    glog.set_log_destination(glog.ERROR, "")
    _active_log_bases.append(str(base))
    try:
        yield path
    finally:
        _active_log_bases.pop()
        # An empty destination closes the file and stops file logging.
        glog.set_log_destination(glog.INFO, "")
        glog.alsologtostderr, glog.logtostderr = saved
        pieces = sorted(base.parent.glob(base.name + "*"))
        with path.open("ab") as target:
            for piece in pieces:
                target.write(piece.read_bytes())
                piece.unlink()


@contextlib.contextmanager
def output_lock(folder: Path, run_files: tuple[str, ...] = (LOG_NAME,)) -> Iterator[None]:
    """Hold ``folder`` for this run (a file lock); a second run into it is refused at once.

    In a folder without earlier results the run is marked unfinished until
    :func:`write_manifest` records its results: ``run_files``, the names of what the run writes
    before them (its database, pycolmap's log), are then all a failed run leaves, and the same
    command is accepted again without ``overwrite``. A file of those names that is there already
    and no earlier run left (a database the user put there) is not claimed.

    Raises
    ------
    ReconstructionError
        Another run holds the folder.
    """
    from filelock import FileLock, Timeout

    lock = FileLock(folder / LOCK_NAME, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise ReconstructionError(
            f"another colmap-sdr run is writing to {folder}; wait for it to end or choose "
            "another output folder"
        ) from None
    try:
        if not (folder / MANIFEST_NAME).exists():
            earlier = _unfinished_files(folder)[1:]
            created = (n for n in run_files if not os.path.lexists(folder / n))
            names = sorted({*earlier, *created})
            (folder / UNFINISHED_NAME).write_text(json.dumps({"files": names}, indent=1) + "\n")
        yield
        # The log is complete once the run's blocks inside this one have ended.
        record_log_start(folder)
    finally:
        lock.release()


def check_models_folder(output_path: str | Path, *, overwrite: bool) -> Path:
    """Refuse a folder for ``global_mapping``'s models (``output_path/<k>/``) that is no folder,
    or that holds a COLMAP model already, unless ``overwrite``; changes nothing.

    Raises
    ------
    ValueError
        The path (or a folder above it) is a file or a dangling symbolic link, or a digit-named
        folder in it holds a COLMAP model file and ``overwrite`` is False.
    """
    folder = Path(output_path)
    _refuse_non_folder(folder, "output_path")
    if not overwrite:
        held = model_files_in(folder)
        if held:
            raise ValueError(f"output_path {folder} already holds a COLMAP model ({held[0]}); "
                             "choose another folder, or pass overwrite=True to replace it")
    return folder


def check_output(
    output_path: str | Path,
    *,
    overwrite: bool,
    model_folders: str = "sparse",
    image_path: str | Path | None = None,
) -> Path:
    """Refuse an output folder the run cannot write its results to alone; changes nothing.

    Parameters
    ----------
    output_path : str or Path
    overwrite : bool
        Allow a folder with the results of an earlier run.
    model_folders : str
        Where the models go, as for :func:`prepare_output`.
    image_path : str or Path, optional
        The image folder the run lists (``reconstruct``): the output folder may be neither it
        nor inside it, where the run would read its own outputs as images.

    Returns
    -------
    Path
        The output folder.

    Raises
    ------
    ValueError
        The path (or a folder above it) is a file or a dangling symbolic link; the output folder
        is or lies inside the image folder; the folder is not empty and ``overwrite`` is False;
        or a file no earlier run wrote is where the results go (:func:`~.manifest.files_in_the_way`).
    """
    folder = Path(output_path)
    _refuse_non_folder(folder, "--output_path")
    if image_path is not None:
        images, resolved = Path(image_path).resolve(), folder.resolve()
        if resolved == images or images in resolved.parents:
            where = ("is the image folder" if resolved == images
                     else f"lies inside the image folder {image_path}")
            raise ValueError(
                f"the output folder {folder} {where}, whose files (with its subfolders) are the "
                "run's images; choose an output folder outside it"
            )
    # Besides the lock and scratch folder, glog's pieces of a killed run's log (merged into the
    # log by the next run) and what an unfinished run left do not count.
    leftovers = {LOCK_NAME, SCRATCH_NAME, *_unfinished_files(folder)} if folder.is_dir() else set()
    if not overwrite and folder.is_dir() and any(
        e.name not in leftovers and not e.name.startswith(f".{LOG_NAME}.") for e in folder.iterdir()
    ):
        raise ValueError(
            f"the output folder {folder} is not empty; pass --overwrite to replace the "
            "results in it (a database there is kept and reused)"
        )
    _refuse_files_in_the_way(folder, model_folders)
    return folder


def _refuse_non_folder(folder: Path, name: str) -> None:
    """Raise ValueError, naming the argument ``name``, when a folder cannot be made at
    ``folder``: the path itself or the first folder above it is a file or a symbolic link to
    none."""
    for path in (folder, *folder.parents):
        if path.is_dir():
            return
        if path.is_symlink():
            target = os.readlink(path)
            what = (f"a symbolic link to the file {target}" if path.exists()
                    else f"a dangling symbolic link to {target}")
        elif os.path.lexists(path):
            what = "a file"
        else:
            continue
        where = f"{folder} is" if path == folder else f"{folder} cannot be made: {path} is"
        raise ValueError(f"{name} {where} {what}, not a folder")


def prepare_output(
    output_path: str | Path,
    *,
    overwrite: bool,
    model_folders: str = "sparse",
    inputs: Mapping[str, str | Path] | None = None,
) -> Path:
    """Check the output folder and create it; nothing in it is removed yet.

    The results of an earlier run are replaced only once the new ones are written
    (:meth:`StagedResults.commit`), so a run that fails or is refused keeps them.

    Parameters
    ----------
    output_path : str or Path
    overwrite : bool
        Allow a non-empty folder.
    model_folders : str
        ``"sparse"``: models live in ``sparse/<k>/`` (``reconstruct``); ``""``: directly in
        ``<k>/`` (``mapper``, as ``colmap global_mapper`` writes them).
    inputs : mapping of str to path, optional
        The run's inputs by what the user calls them ("image folder", "database"): none may lie
        where models are written or replaced.

    Raises
    ------
    ValueError
        As :func:`check_output`, or an input lies inside the models' folders.
    """
    folder = check_output(output_path, overwrite=overwrite, model_folders=model_folders)
    root = (folder / model_folders) if model_folders else folder
    if model_folders:
        # OUT/sparse a file or a link to nothing: said now, not after the whole run.
        _refuse_non_folder(root, "the models' folder")
    for what, path in (inputs or {}).items():
        inside = _model_folder_holding(Path(path), root, nested=bool(model_folders))
        if inside is not None:
            raise ValueError(
                f"the {what} {path} lies inside {inside}, where colmap-sdr writes its models; "
                "choose another output folder"
            )
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def model_files(models_path: Path, indices: Iterable[int]) -> list[Path]:
    """The files the model writers left in ``models_path/<k>/`` for the given models."""
    return [models_path / str(k) / name for k in indices for name in sorted(MODEL_FILES)
            if (models_path / str(k) / name).is_file()]


def export_models(
    reconstructions: Mapping[int, pycolmap.Reconstruction], models_path: Path
) -> None:
    """Write model ``k`` to ``models_path/k/`` (COLMAP binary) with its points as ``points.ply``."""
    write_models(dict(reconstructions), models_path)
    for index, reconstruction in reconstructions.items():
        reconstruction.export_PLY(models_path / str(index) / "points.ply")


def write_models(
    reconstructions: dict[int, pycolmap.Reconstruction], output_path: str | Path
) -> None:
    """Write model ``k`` to ``output_path/k/`` (COLMAP binary), creating the folders."""
    output_path = Path(output_path)
    for index, reconstruction in reconstructions.items():
        folder = output_path / str(index)
        folder.mkdir(parents=True, exist_ok=True)
        reconstruction.write(folder)
