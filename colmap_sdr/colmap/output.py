"""Output folders and what goes into them: checking a folder, writing models in COLMAP's binary
format with a PLY of their points, pycolmap's own log captured to a file, and the manifest of
what a run wrote, so that ``--overwrite`` replaces exactly that and never a user's file.

A run owns only what an earlier run of colmap-sdr listed in the folder's manifest (or what a run
that failed there left, :data:`UNFINISHED_NAME`). Any other file where the run would write its
results is refused before any work (:func:`files_in_the_way`). The new results are written into
a scratch folder first and moved into place together (:class:`StagedResults`), so the earlier
ones are replaced only once every new file is complete, and are put back if a move fails.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import sqlite3
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

import pycolmap

from ..errors import ReconstructionError
from .scratch import SCRATCH_NAME, scratch_directory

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
    finally:
        lock.release()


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
        or a file no earlier run wrote is where the results go (:func:`files_in_the_way`).
    """
    folder = Path(output_path)
    obstacle = _not_a_folder(folder)
    if obstacle:
        path, what = obstacle
        where = f"{folder} is" if path == folder else f"{folder} cannot be made: {path} is"
        raise ValueError(f"--output_path {where} {what}, not a folder")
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


def _not_a_folder(folder: Path) -> tuple[Path, str] | None:
    """What keeps a folder from being made at ``folder``: the path itself or the first folder
    above it that is a file or a symbolic link to none ("a file", "a dangling symbolic link to
    <target>"), or None."""
    for path in (folder, *folder.parents):
        if path.is_dir():
            return None
        if path.is_symlink():
            target = os.readlink(path)
            if path.exists():
                return path, f"a symbolic link to the file {target}"
            return path, f"a dangling symbolic link to {target}"
        if os.path.lexists(path):
            return path, "a file"
    return None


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
# Where these go, another COLMAP model's files (binary or text) would mix two models in one
# folder: a model folder holding any of them that no earlier run wrote is in the way.
COLMAP_MODEL_FILES = MODEL_FILES | {"cameras.txt", "images.txt", "points3D.txt", "rigs.txt",
                                    "frames.txt"}
# The list of files a run wrote, kept in the output folder: the next --overwrite removes exactly
# these (and the folders they leave empty), never a file the user put there.
MANIFEST_NAME = ".colmap-sdr-outputs.json"
# Endings of the hidden names a file takes beside its place while results are moved in: an
# earlier result set aside, a new one copied from another file system.
ASIDE_SUFFIX = ".colmap-sdr-old"
INCOMING_SUFFIX = ".colmap-sdr-new"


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


def _relative_name(path: Path, folder: Path) -> str:
    """``path`` relative to ``folder``, lexically (a symbolic link inside is not resolved)."""
    return Path(os.path.relpath(os.path.abspath(path), os.path.abspath(folder))).as_posix()


def owned_files(folder: Path, *, model_folders: str = "sparse") -> set[str]:
    """The names (relative to ``folder``) of the files earlier runs of colmap-sdr left there:
    those its manifest lists (:func:`previous_outputs`) and those an unfinished run left."""
    listed = previous_outputs(folder, model_folders=model_folders)
    names = {_relative_name(p, folder) for p in listed}
    return names | set(_unfinished_files(folder))


def files_in_the_way(folder: Path, *, model_folders: str = "sparse") -> list[Path]:
    """Files where a run writes its results that no earlier run of colmap-sdr wrote.

    A run writes the report entries (:data:`REPORT_ENTRIES`) into ``folder`` and its models into
    digit-named folders of the models' folder, as many as it finds. Any such report entry, and
    any COLMAP model file (:data:`COLMAP_MODEL_FILES`) in such a model folder, that
    :func:`owned_files` does not list is the user's.

    Returns
    -------
    list of Path
        Sorted; empty when nothing is in the way (or the folder does not exist).
    """
    if not folder.is_dir():
        return []
    candidates = [folder / name for name in REPORT_ENTRIES]
    root = (folder / model_folders) if model_folders else folder
    if root.is_dir():
        for entry in sorted(root.iterdir()):
            if entry.name.isdigit() and entry.is_dir():
                candidates += sorted(p for p in entry.iterdir() if p.name in COLMAP_MODEL_FILES)
    owned = owned_files(folder, model_folders=model_folders)
    return [p for p in candidates
            if os.path.lexists(p) and _relative_name(p, folder) not in owned]


def _refuse_files_in_the_way(folder: Path, model_folders: str) -> None:
    """Raise ValueError naming the first of :func:`files_in_the_way`, if any."""
    blocking = files_in_the_way(folder, model_folders=model_folders)
    if blocking:
        what, be, lie, it = (
            (f"{blocking[0]} and {len(blocking) - 1} more files", "are", "lie", "them")
            if len(blocking) > 1 else (str(blocking[0]), "is", "lies", "it"))
        raise ValueError(
            f"{what} {be} not from an earlier colmap-sdr run but {lie} where this run writes its "
            f"results, and --overwrite replaces only an earlier run's files; move {it} away or "
            "choose another output folder"
        )


def write_manifest(folder: Path, files: Iterable[Path], *, finished: bool = True) -> Path:
    """Record the files this run wrote in ``folder`` (paths relative to it).

    ``finished``: the run is complete (its folder needs ``overwrite`` again); False while it
    moves its results in.
    """
    # Lexical paths, not resolved ones: a file written through a symbolic link in the folder is
    # listed by its path in the folder.
    names = sorted({_relative_name(f, folder) for f in files})
    path = folder / MANIFEST_NAME
    path.write_text(json.dumps({"files": names}, indent=1) + "\n")
    if finished:
        (folder / UNFINISHED_NAME).unlink(missing_ok=True)
    return path


class StagedResults:
    """A run's new results, written into a scratch folder laid out as the output folder, then
    moved into it together by :meth:`commit` (made by :func:`staged_results`)."""

    def __init__(self, folder: Path, staging: Path, model_folders: str) -> None:
        self.folder = folder
        self.staging = staging
        self.model_folders = model_folders

    @property
    def models_path(self) -> Path:
        """Where to write the models (``<k>/`` in it), as :func:`export_models` does."""
        return (self.staging / self.model_folders) if self.model_folders else self.staging

    def final_path(self, staged: Path) -> Path:
        """Where the file written at ``staged`` goes in the output folder."""
        return self.folder / Path(staged).relative_to(self.staging)

    def commit(self, also_owned: Iterable[Path] = ()) -> list[Path]:
        """Replace the earlier run's results by the staged files, all or none.

        The earlier results (:func:`previous_outputs`) are set aside under hidden names beside
        them, the new files moved into place and the earlier ones deleted only then; when a
        move fails, what was moved is undone and the error raised. Until the moves are done,
        the manifest lists both sets, so a run killed meanwhile leaves only files the next
        ``overwrite`` knows as its own. The manifest then lists the new files and
        ``also_owned`` (the log, written after).

        Returns
        -------
        list of Path
            The new files in the output folder.

        Raises
        ------
        OSError
            A file could not be moved (nothing is then changed), or the staged files were
            written on a full disk: pycolmap's model writer does not report a failed write.
        ValueError
            A file no earlier run wrote appeared where the results go.
        """
        folder = self.folder
        staged = sorted(p for p in self.staging.rglob("*") if p.is_file())
        full = full_disk([folder, self.staging])
        if full is not None:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(full))
        _refuse_files_in_the_way(folder, self.model_folders)
        new = {self.final_path(p): p for p in staged}
        old = [p for p in previous_outputs(folder, model_folders=self.model_folders)
               if os.path.lexists(p) and not p.is_dir()]
        aside = [(p, p.with_name(f".{p.name}{ASIDE_SUFFIX}")) for p in old]
        incoming = [t.with_name(f".{t.name}{INCOMING_SUFFIX}") for t in new]
        manifest = folder / MANIFEST_NAME
        saved = manifest.read_bytes() if manifest.is_file() else None
        write_manifest(folder, [*old, *(a for _, a in aside), *new, *incoming, *also_owned],
                       finished=False)
        moved: list[tuple[Path, Path]] = []
        placed: list[Path] = []
        made: list[Path] = []
        try:
            for path, hidden in aside:
                os.replace(path, hidden)
                moved.append((path, hidden))
            for target, source in new.items():
                made += _make_folders(target.parent, folder)
                _move(source, target)
                placed.append(target)
        except BaseException:
            undone = _undo(placed, made, moved)
            if undone:
                with contextlib.suppress(OSError):
                    if saved is None:
                        manifest.unlink()
                    else:
                        manifest.write_bytes(saved)
            raise
        for _, hidden in moved:
            hidden.unlink()
        _remove_emptied_folders(folder, old, self.model_folders)
        write_manifest(folder, [*new, *also_owned])
        return list(new)


def _make_folders(folder: Path, top: Path) -> list[Path]:
    """Create ``folder`` and its missing parents below ``top``; those created, top-down."""
    missing = []
    while not folder.is_dir() and folder != top and top in folder.parents:
        missing.append(folder)
        folder = folder.parent
    for path in reversed(missing):
        path.mkdir()
    return missing[::-1]


def _move(source: Path, target: Path) -> None:
    """Move ``source`` to ``target`` (replacing it): a rename, or across file systems (the
    models' folder a symbolic link to another disk) a copy beside the target renamed onto it,
    so that the target is whole or untouched."""
    try:
        os.replace(source, target)
    except OSError as exc:
        if exc.errno != errno.EXDEV:
            raise
        incoming = target.with_name(f".{target.name}{INCOMING_SUFFIX}")
        try:
            shutil.copyfile(source, incoming)
            os.replace(incoming, target)
        finally:
            incoming.unlink(missing_ok=True)


def _undo(placed: list[Path], made: list[Path], moved: list[tuple[Path, Path]]) -> bool:
    """Take the new files out again and put the earlier ones back; whether all went back."""
    for target in reversed(placed):
        with contextlib.suppress(OSError):
            target.unlink()
    for path in reversed(made):
        with contextlib.suppress(OSError):
            path.rmdir()
    complete = True
    for path, hidden in reversed(moved):
        try:
            os.replace(hidden, path)
        except OSError:
            complete = False
    return complete


def _remove_emptied_folders(folder: Path, removed: list[Path], model_folders: str) -> None:
    """Remove the folders that the files ``removed`` left empty, and empty model folders."""
    for parent in sorted({p.parent for p in removed}, key=lambda p: len(p.parts), reverse=True):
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
            if (entry.name.isdigit() and entry.is_dir() and not entry.is_symlink()
                    and not any(entry.iterdir())):
                entry.rmdir()


@contextlib.contextmanager
def staged_results(folder: Path, *, model_folders: str = "sparse") -> Iterator[StagedResults]:
    """A :class:`StagedResults` for ``folder`` whose scratch folder is removed when the block
    ends (committed or not).

    The scratch folder is the run's (inside the output folder while it holds it:
    :func:`colmap_sdr.colmap.scratch.scratch_folder_in`), so the moves are renames.
    """
    with scratch_directory("colmap_sdr_results_") as staging:
        yield StagedResults(folder, Path(staging), model_folders)


# ------------------------------------------------------------------------------------------
# a full disk

# A write that fails for want of space fills its file system to the last block (the kernel
# writes what fits first), so less than this left after a failure means the disk is full.
FULL_DISK_BYTES = 1 << 20


def full_disk(paths: Iterable[str | Path | None]) -> Path | None:
    """The first of ``paths`` (None entries skipped) on a file system that is full, or None.

    Full: less free space than :data:`FULL_DISK_BYTES`, or than a hundredth of a smaller file
    system. A path that does not exist is taken by its nearest existing folder.
    """
    for path in paths:
        if path is None:
            continue
        probe = Path(path)
        while not probe.exists() and probe.parent != probe:
            probe = probe.parent
        try:
            stat = os.statvfs(probe)
        except OSError:
            continue
        # Root may write into the blocks a file system reserves for it (ext4: 5 %).
        free = (stat.f_bfree if _is_root() else stat.f_bavail) * stat.f_frsize
        if free < min(FULL_DISK_BYTES, stat.f_blocks * stat.f_frsize / 100):
            return Path(path)
    return None


def _is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


_SQLITE_FULL = 13


@contextlib.contextmanager
def full_disk_named(folder: Path) -> Iterator[None]:
    """Turn a failed write for want of space in the block into ``OSError(ENOSPC)`` naming the
    path: Python's own writes name none, a copy names its source first, SQLite says "database
    or disk is full". The path is the file written when known (``folder`` for a file in its
    scratch folder), else the first full one of ``folder`` and the system's temporary folder,
    else ``folder``."""
    try:
        yield
    except OSError as exc:
        if exc.errno != errno.ENOSPC:
            raise
        path = exc.filename2 or exc.filename or _full_or(folder)
        # A private copy in the run's scratch folder is no path the user knows.
        scratch = os.path.abspath(folder / SCRATCH_NAME)
        if os.path.abspath(path).startswith(scratch + os.sep):
            path = folder
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from exc
    except sqlite3.Error as exc:
        full = getattr(exc, "sqlite_errorcode", None) == _SQLITE_FULL or "disk is full" in str(exc)
        if not full:
            raise
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(_full_or(folder))) from exc


def _full_or(folder: Path) -> Path:
    return full_disk([folder, tempfile.gettempdir()]) or folder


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
