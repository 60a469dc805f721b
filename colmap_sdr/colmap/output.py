"""Output folders and what goes into them: checking a folder, writing models in COLMAP's binary
format with a PLY of their points, pycolmap's own log captured to a file, and the manifest of
what a run wrote, so that ``--overwrite`` replaces exactly that and never a user's file."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import pycolmap

from ..errors import ReconstructionError
from .scratch import SCRATCH_NAME

PYCOLMAP_VERSION: str = pycolmap.__version__  # for the run report

DATABASE_NAME = "database.db"

LOG_NAME = "pycolmap.log"

# Held by the run writing into the folder: a second run into the same folder is refused.
LOCK_NAME = ".colmap-sdr.lock"

# Files of a run's report besides the models.
REPORT_ENTRIES = ("report.json", "report.txt", "cameras.png", LOG_NAME)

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
    command is accepted again without ``overwrite``.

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
            names = sorted({*_unfinished_files(folder)[1:], *run_files})
            (folder / UNFINISHED_NAME).write_text(json.dumps({"files": names}, indent=1) + "\n")
        yield
    finally:
        lock.release()


def check_output(output_path: str | Path, *, overwrite: bool) -> Path:
    """Refuse an output path that is a file, or a non-empty folder without ``overwrite``;
    changes nothing.

    Raises
    ------
    ValueError
        As said.
    """
    folder = Path(output_path)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"--output_path {folder} is a file, not a folder")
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
    return folder


# Written when a run starts in a folder without earlier results, removed when it succeeds: a run
# that fails leaves only the files listed there (its database, pycolmap's log), and the same
# command is then accepted without --overwrite and resumes.
UNFINISHED_NAME = ".colmap-sdr-unfinished.json"


def _unfinished_files(folder: Path) -> tuple[str, ...]:
    """The names an unfinished run left in ``folder`` (with the marker itself), or ()."""
    try:
        names = json.loads((folder / UNFINISHED_NAME).read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
        return ()
    if not isinstance(names, list):
        return ()
    return (UNFINISHED_NAME, *(n for n in names if isinstance(n, str) and "/" not in n))


def prepare_output(
    output_path: str | Path,
    *,
    overwrite: bool,
    model_folders: str = "sparse",
    inputs: Mapping[str, str | Path] | None = None,
) -> Path:
    """Check the output folder and create it; nothing in it is removed yet.

    The results of an earlier run are replaced only once the new ones are ready
    (:func:`replace_previous_outputs`), so a run that fails or is refused keeps them.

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
        The folder holds files and ``overwrite`` is False, the path is a file, or an input lies
        inside the models' folders.
    """
    folder = check_output(output_path, overwrite=overwrite)
    root = (folder / model_folders) if model_folders else folder
    for what, path in (inputs or {}).items():
        inside = _model_folder_holding(Path(path), root, nested=bool(model_folders))
        if inside is not None:
            raise ValueError(
                f"the {what} {path} lies inside {inside}, where colmap-sdr writes its models; "
                "choose another output folder"
            )
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _model_folder_holding(path: Path, root: Path, *, nested: bool) -> Path | None:
    """The models' folder that holds ``path`` (or is it), or None: all of ``root`` when models
    live in a folder of their own (``sparse/``), else the digit-named model folder of ``root``."""
    path, root = path.resolve(), root.resolve()
    if nested:
        return root if path == root or root in path.parents else None
    for parent in (path, *path.parents):
        if parent.parent == root and parent.name.isdigit():
            return parent
    return None


# Files COLMAP's writer and our PLY export put in a model folder; nothing else is ever removed
# from one.
MODEL_FILES = frozenset(
    {"cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin", "points.ply"}
)
# The list of files a run wrote, kept in the output folder: the next --overwrite removes exactly
# these (and the folders they leave empty), never a file the user put there.
MANIFEST_NAME = ".colmap-sdr-outputs.json"


def previous_outputs(folder: Path, *, model_folders: str = "sparse") -> list[Path]:
    """The files an earlier run of colmap-sdr wrote in ``folder``.

    Read from the folder's manifest; a folder written before manifests existed is recognised by
    content: its ``report.json`` names colmap-sdr and the number of models, and only the model
    files of those model folders and the report entries count.
    """
    manifest = folder / MANIFEST_NAME
    if manifest.is_file():
        try:
            names = json.loads(manifest.read_text())["files"]
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            raise ValueError(
                f"{manifest} is damaged, so colmap-sdr cannot tell its own files from yours; "
                "remove the old results by hand or choose another output folder"
            ) from None
        # A hand-edited manifest may not point outside the folder ("..", absolute paths); a
        # symbolic link in it (OUT/sparse on another disk) is followed, as writing followed it.
        return [folder / name for name in names
                if isinstance(name, str) and _lexically_inside(name)]
    try:
        report = json.loads((folder / "report.json").read_text())
        num_models = int(report["mapper"]["num_models"]) if "colmap_sdr_version" in report else 0
    except (OSError, ValueError, KeyError, TypeError):
        return []
    root = (folder / model_folders) if model_folders else folder
    files = [folder / name for name in REPORT_ENTRIES]
    files += [root / str(k) / name for k in range(num_models) for name in sorted(MODEL_FILES)]
    return [f for f in files if f.is_file()]


def _lexically_inside(name: str) -> bool:
    parts = Path(name).parts
    return bool(parts) and not Path(name).is_absolute() and ".." not in parts


def replace_previous_outputs(folder: Path, *, model_folders: str = "sparse") -> int:
    """Remove the files an earlier run wrote in ``folder`` and the folders they leave empty.

    Returns
    -------
    int
        Files removed.
    """
    files = previous_outputs(folder, model_folders=model_folders)
    for path in files:
        if path.is_file() or path.is_symlink():
            path.unlink()
    for parent in sorted({p.parent for p in files}, key=lambda p: len(p.parts), reverse=True):
        while parent != folder and folder in parent.parents:
            # A symbolic link (OUT/sparse elsewhere) stays, as does a folder with content.
            if parent.is_symlink() or not parent.is_dir() or any(parent.iterdir()):
                break
            parent.rmdir()
            parent = parent.parent
    # Empty model folders hold nothing to lose, and a stale one would read as a model.
    root = (folder / model_folders) if model_folders else folder
    if root.is_dir():
        for entry in root.iterdir():
            if entry.name.isdigit() and entry.is_dir() and not entry.is_symlink() and not any(entry.iterdir()):
                entry.rmdir()
    (folder / MANIFEST_NAME).unlink(missing_ok=True)
    return len(files)


def write_manifest(folder: Path, files: Iterable[Path]) -> Path:
    """Record the files this run wrote in ``folder`` (paths relative to it)."""
    # Lexical paths, not resolved ones: a file written through a symbolic link in the folder is
    # listed by its path in the folder.
    base = os.path.abspath(folder)
    names = sorted({Path(os.path.relpath(os.path.abspath(f), base)).as_posix() for f in files})
    path = folder / MANIFEST_NAME
    path.write_text(json.dumps({"files": names}, indent=1) + "\n")
    # The run is complete: its folder now needs --overwrite again.
    (folder / UNFINISHED_NAME).unlink(missing_ok=True)
    return path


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
