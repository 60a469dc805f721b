"""The run report of ``reconstruct`` and ``mapper``: JSON, a short text summary and a top-view plot.

``report.json`` holds every count the stages produced (images skipped and why, database
counts, the mapper's per-stage report with rotation outliers, rigid component sizes, the SDR's
spectral gap and certificate, reprojection errors, left-out images, timings); ``report.txt``
the few lines a user reads first; ``cameras.png`` the main model's camera centres seen from
above.
"""

from __future__ import annotations

import enum
import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pycolmap

from ..evaluation.evaluate import CameraPoses, plot_top_view
from .mapper import MapperResult

logger = logging.getLogger(__name__)


def _json_ready(value: Any) -> Any:
    """Replace NaN and infinities (invalid JSON) by None, recursively; paths and enums become
    strings."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, enum.Enum):
        return value.value
    return value


def build_report(
    mapper_result: MapperResult,
    *,
    inputs: Mapping[str, Any],
    database: Mapping[str, Any] | None = None,
    skipped_files: list[tuple[str, str]] | None = None,
    timings_s: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """Collect one run's report as a JSON-ready dict.

    Parameters
    ----------
    mapper_result : MapperResult
        What :func:`colmap_sdr.mapper.run_mapper` returned.
    inputs : mapping
        Paths and settings of the run (image folder, database, output folder, options).
    database : mapping, optional
        Counts of the feature stage (``reconstruct`` only).
    skipped_files : list of (name, reason), optional
        Files of the image folder that were not used.
    timings_s : mapping, optional
        Seconds of the whole run's stages in order (the mapper's own stages are in its report).

    Returns
    -------
    dict
    """
    from .. import __version__

    models = []
    for index, reconstruction in mapper_result.reconstructions.items():
        models.append({
            "index": index,
            "num_reg_images": int(reconstruction.num_reg_images()),
            "num_points3D": int(reconstruction.num_points3D()),
            "mean_track_length": float(reconstruction.compute_mean_track_length()),
            "mean_reprojection_error_px": float(reconstruction.compute_mean_reprojection_error()),
        })
    report = {
        "colmap_sdr_version": __version__,
        "pycolmap_version": pycolmap.__version__,
        "inputs": dict(inputs),
        "skipped_files": [{"file": name, "reason": reason} for name, reason in skipped_files or []],
        "database": dict(database or {}),
        "mapper": mapper_result.report.to_dict(),
        "models": models,
        "timings_s": dict(timings_s or {}),
    }
    return _json_ready(report)


def report_text(report: Mapping[str, Any]) -> str:
    """The short summary a user reads first (a few lines, no trailing newline)."""
    mapper = report["mapper"]
    lines = []
    if report["database"]:
        db = report["database"]
        lines.append(
            f"images: {db['num_images']} in the database ({db['num_extracted']} extracted, "
            f"{db['num_reused']} reused), {len(report['skipped_files'])} files skipped, "
            f"{db['num_verified_pairs']} verified pairs"
        )
    lines.append(
        f"view graph: {mapper['num_images']} images, {mapper['num_verified_pairs']} pairs; "
        f"rotations kept {mapper['num_rotation_nodes']} cameras, removed "
        f"{mapper['rotation_outlier_edges']} outlier pairs"
    )
    lines.append(
        f"lines: {mapper['num_lines']} ({mapper['num_degenerate_lines']} degenerate); "
        f"rigid components: {', '.join(map(str, mapper['rigid_component_sizes'][:8])) or 'none'}"
    )
    for model in mapper["models"]:
        gap = model["spectral_gap"]
        certified = {True: "certified", False: "not certified", None: "no certificate"}[
            model["certified"]]
        lines.append(
            f"model {model['index']}: {model['num_reg_images']} images, {model['num_points3D']} "
            f"points, reprojection error {_number(model['mean_reprojection_error_px'])} px, "
            f"locations {model['location_method']} {model['location_status']}, spectral gap "
            f"{_number(gap)} ({certified})"
        )
    if mapper["left_out_images"]:
        lines.append(f"left out {len(mapper['left_out_images'])} images:")
        lines += [f"  {e['image_name']}: {e['reason']}" for e in mapper["left_out_images"]]
    lines.append("time (s): " + ", ".join(
        f"{name} {_number(seconds, '.1f')}" for name, seconds in report["timings_s"].items()
    ))
    return "\n".join(lines)


def _number(value: float | None, spec: str = ".4g") -> str:
    return "n/a" if value is None else format(value, spec)


def write_report(
    output_path: str | Path,
    report: Mapping[str, Any],
    reconstructions: Mapping[int, pycolmap.Reconstruction],
) -> dict[str, Path]:
    """Write ``report.json``, ``report.txt`` and ``cameras.png`` into ``output_path``.

    Returns
    -------
    dict of str to Path
        The files written, by kind ("json", "text", "plot"; no plot without a model).
    """
    folder = Path(output_path)
    written = {"json": folder / "report.json", "text": folder / "report.txt"}
    written["json"].write_text(json.dumps(report, indent=2) + "\n")
    written["text"].write_text(report_text(report) + "\n")
    if reconstructions:
        main = reconstructions[min(reconstructions)]
        poses = CameraPoses.from_reconstruction(main)
        if len(poses) >= 1:
            written["plot"] = plot_top_view(
                folder / "cameras.png", poses.centres,
                title=f"model {min(reconstructions)}: {len(poses)} cameras, top view",
            )
    logger.info("report written to %s", written["json"])
    return written
