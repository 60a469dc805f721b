"""Output folders and what goes into them: refusing or clearing a folder, writing models in
COLMAP's binary format with a PLY of their points, and pycolmap's own log captured to a file."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator, Mapping
from pathlib import Path

import pycolmap

PYCOLMAP_VERSION: str = pycolmap.__version__  # for the run report

DATABASE_NAME = "database.db"

LOG_NAME = "pycolmap.log"

# Files of a run's report besides the models; --overwrite replaces exactly these and the model
# folders, nothing else the user keeps in the output folder.
REPORT_ENTRIES = ("report.json", "report.txt", "cameras.png", LOG_NAME)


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
    try:
        yield path
    finally:
        # An empty destination closes the file and stops file logging.
        glog.set_log_destination(glog.INFO, "")
        glog.alsologtostderr, glog.logtostderr = saved
        pieces = sorted(base.parent.glob(base.name + "*"))
        with path.open("ab") as target:
            for piece in pieces:
                target.write(piece.read_bytes())
                piece.unlink()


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
    if not overwrite and folder.is_dir() and any(folder.iterdir()):
        raise ValueError(
            f"the output folder {folder} is not empty; pass --overwrite to replace the "
            "results in it (a database there is kept and reused)"
        )
    return folder


def prepare_output(
    output_path: str | Path, *, overwrite: bool, model_folders: str = "sparse"
) -> Path:
    """Create the output folder, or clear what an earlier run wrote there when ``overwrite``.

    Parameters
    ----------
    output_path : str or Path
    overwrite : bool
        Allow a non-empty folder: the report files, the log and the model folders of an earlier
        run are removed; a database is kept (its features and matches are reused) and files the
        user put there are never touched.
    model_folders : str
        ``"sparse"``: models live in ``sparse/<k>/`` (``reconstruct``); ``""``: directly in
        ``<k>/`` (``mapper``, as ``colmap global_mapper`` writes them).

    Raises
    ------
    ValueError
        The folder holds files and ``overwrite`` is False, or the path is a file.
    """
    folder = check_output(output_path, overwrite=overwrite)
    if folder.is_dir() and any(folder.iterdir()):
        previous = [folder / name for name in REPORT_ENTRIES]
        if model_folders:
            previous.append(folder / model_folders)
        else:
            previous += [e for e in folder.iterdir() if e.is_dir() and e.name.isdigit()]
        for entry in previous:
            if entry.is_dir():
                shutil.rmtree(entry)
            elif entry.exists():
                entry.unlink()
    folder.mkdir(parents=True, exist_ok=True)
    return folder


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
