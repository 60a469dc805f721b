"""What a run owns in its output folder: the names of its files, the manifest listing what it
wrote, and the files in the way of its results (another model, a user's report), which a run
refuses instead of replacing."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

LOG_NAME = "pycolmap.log"

# Files of a run's report besides the models.
REPORT_ENTRIES = ("report.json", "report.txt", "cameras.png", LOG_NAME)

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


def previous_outputs(folder: Path, *, model_folders: str = "sparse") -> list[Path]:
    """The files an earlier run of colmap-sdr wrote in ``folder``.

    Read from the folder's manifest; a folder written before manifests existed is recognised by
    content: its ``report.json`` names colmap-sdr and the number of models, and only the model
    files of those model folders and the report entries count.
    """
    manifest = folder / MANIFEST_NAME
    if manifest.is_file():
        try:
            record = json.loads(manifest.read_text())
            names = record["files"]
        except (ValueError, KeyError, TypeError, UnicodeDecodeError):
            raise ValueError(
                f"{manifest} is damaged, so colmap-sdr cannot tell its own files from yours; "
                "remove the old results by hand or choose another output folder"
            ) from None
        digests = _recorded_digests(record)
        # A hand-edited manifest may not point outside the folder ("..", absolute paths). A
        # file whose content is no longer what the run wrote there is the user's now (a
        # report copied over ours), and so is one reached through a symbolic link a run never
        # makes (a model folder replaced by a link to a model elsewhere, even to a copy of
        # this one): only the models' folder itself may be a link (OUT/sparse on another
        # disk), followed as writing followed it.
        return [folder / name for name in names
                if isinstance(name, str) and _lexically_inside(name)
                and not _through_a_link(folder, name, model_folders)
                and _holds_what_was_written(folder / name, digests.get(name))]
    try:
        report = json.loads((folder / "report.json").read_text())
        num_models = int(report["mapper"]["num_models"]) if "colmap_sdr_version" in report else 0
    except (OSError, ValueError, KeyError, TypeError):
        return []
    root = (folder / model_folders) if model_folders else folder
    files = [folder / name for name in REPORT_ENTRIES]
    files += [root / str(k) / name for k in range(num_models) for name in sorted(MODEL_FILES)]
    return [f for f in files if f.is_file()]


def _digest(path: Path, length: int | None = None) -> str | None:
    """SHA-256 of the file at ``path`` (a link followed), or of its first ``length`` bytes;
    None when it is no readable file, or shorter than ``length``."""
    try:
        with open(path, "rb") as file:
            if length is None:
                return hashlib.file_digest(file, "sha256").hexdigest()
            start = file.read(length)
    except OSError:
        return None
    return hashlib.sha256(start).hexdigest() if len(start) == length else None


def _recorded_digests(record: object) -> dict[str, tuple[int | None, str]]:
    """The content digests a finished run recorded in its manifest ``record`` (none before
    they were): name to (None, digest of the file) or, for the log, (length, digest of its
    start)."""
    try:
        digests = {name: (None, d) for name, d in record.get("sha256", {}).items()}
        length, digest = record.get("log_start", (None, None))
    except (ValueError, AttributeError, TypeError):
        return {}
    if isinstance(length, int) and isinstance(digest, str):
        digests[LOG_NAME] = (length, digest)
    return digests


def _holds_what_was_written(path: Path, recorded: tuple[int | None, str] | None) -> bool:
    return recorded is None or _digest(path, recorded[0]) == recorded[1]


def _through_a_link(folder: Path, name: str, model_folders: str) -> bool:
    """Whether a folder between ``folder`` and its entry ``name`` is a symbolic link other
    than the models' folder (``folder/model_folders``)."""
    parent = folder
    for part in Path(name).parts[:-1]:
        parent = parent / part
        if parent.is_symlink() and not (model_folders and parent == folder / model_folders):
            return True
    return False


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


def model_files_in(root: Path) -> list[Path]:
    """The COLMAP model files (:data:`COLMAP_MODEL_FILES`) in the digit-named folders of
    ``root``, sorted; empty when ``root`` is no folder."""
    if not root.is_dir():
        return []
    return [p for entry in sorted(root.iterdir()) if entry.name.isdigit() and entry.is_dir()
            for p in sorted(entry.iterdir()) if p.name in COLMAP_MODEL_FILES]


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
    root = (folder / model_folders) if model_folders else folder
    candidates = [folder / name for name in REPORT_ENTRIES]
    candidates += model_files_in(root)
    owned = owned_files(folder, model_folders=model_folders)
    # A model folder that is a symbolic link is the user's (a run makes real folders): the run
    # would write, or delete, through it.
    links = sorted(e for e in root.iterdir() if e.name.isdigit() and e.is_symlink()) \
        if root.is_dir() else []
    return links + [p for p in candidates if os.path.lexists(p)
                    and _relative_name(p, folder) not in owned
                    and not any(link in p.parents for link in links)]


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
    record: dict[str, object] = {"files": names}
    if finished:
        # What each file holds, so that a file put later under one of these names (a user's
        # report) is not taken for this run's. Not while the results move in (the names then
        # hold either set), and not the log, which is written after (record_log_start).
        digests = {name: _digest(folder / name) for name in names if name != LOG_NAME}
        record["sha256"] = {name: d for name, d in digests.items() if d is not None}
    path = folder / MANIFEST_NAME
    path.write_text(json.dumps(record, indent=1) + "\n")
    if finished:
        (folder / UNFINISHED_NAME).unlink(missing_ok=True)
    return path


def record_log_start(folder: Path) -> None:
    """Add to a finished run's manifest what its log holds now: a later run appends to the
    log, so a log that does not start so is the user's (a file put under its name)."""
    manifest, log = folder / MANIFEST_NAME, folder / LOG_NAME
    try:
        record = json.loads(manifest.read_text())
        listed = LOG_NAME in record["files"] and "sha256" in record
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
        return
    if listed and log.is_file():
        length = log.stat().st_size
        record["log_start"] = [length, _digest(log, length)]
        manifest.write_text(json.dumps(record, indent=1) + "\n")
