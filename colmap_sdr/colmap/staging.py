"""A run's new results written into a scratch folder laid out as the output folder, then moved
into it together (:class:`StagedResults`), so that the earlier results are replaced only once
every new file is complete, and are put back if a move fails."""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from collections.abc import Iterable, Iterator
from pathlib import Path

from .disk_space import full_disk
from .manifest import MANIFEST_NAME, _refuse_files_in_the_way, previous_outputs, write_manifest
from .scratch import scratch_directory

# Endings of the hidden names a file takes beside its place while results are moved in: an
# earlier result set aside, a new one copied from another file system.
ASIDE_SUFFIX = ".colmap-sdr-old"
INCOMING_SUFFIX = ".colmap-sdr-new"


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
