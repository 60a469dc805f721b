"""The run report of ``reconstruct`` and ``mapper``: JSON, a short text summary and a top-view
plot (the mapper's own part is built by :mod:`.mapper_report`).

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
from typing import TYPE_CHECKING, Any

from ..colmap.output import PYCOLMAP_VERSION
from ..version import __version__
from ..colmap.statistics import model_statistics
from ..evaluation.plots import PngUnavailable, plot_top_view
from ..evaluation.poses import CameraPoses
from .results import MapperResult

if TYPE_CHECKING:
    import pycolmap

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


def prior_text(model: dict) -> str:
    """One line of the report's text for a model's priors ("" without priors)."""
    entry = model.get("priors") or {}
    if not entry:
        return ""
    if not entry["used"]:
        return f"  priors: {entry['num_priors']}, not used ({entry['message']})"
    origin = entry.get("origin_wgs84")
    frame = (f"ENU about {origin[0]:.7f}, {origin[1]:.7f}, {origin[2]:.2f} m" if origin
             else entry["frame"])
    rejected = entry["rejected_images"]
    return (f"  priors: {entry['num_priors']} in {frame}; {entry['num_rejected']} rejected"
            f"{' (' + ', '.join(rejected[:5]) + (', ...' if len(rejected) > 5 else '') + ')' if rejected else ''}"
            f"; residual median {_metres(entry['residual_median_m'])}, max "
            f"{_metres(entry['residual_max_m'])}")


def rig_text(model: dict) -> str:
    """One line of the report's text for a model's rigs ("" without rigs of several sensors)."""
    entry = model.get("rigs") or {}
    if not entry:
        return ""
    sensors = entry["sensors"]
    moved = max((s["centre_moved_m"] for s in sensors if s["centre_moved_m"] is not None),
                default=None)
    return (f"  rigs: {entry['num_frames']} frames of {entry['num_sensors']} sensors, "
            f"calibration {entry['calibration']}, "
            f"{'metric' if entry['metric'] else 'not metric'}; sensor poses moved by at most "
            f"{entry['largest_rotation_moved_deg']:.3g} deg"
            + (f" and {moved:.3g} m" if moved is not None else
               f", their centres' directions by "
               f"{max((s['centre_direction_moved_deg'] for s in sensors), default=0.0):.3g} deg"))


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g} m"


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
        What :func:`colmap_sdr.pipeline.mapper.run_mapper` returned.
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
    models = []
    for index, reconstruction in mapper_result.reconstructions.items():
        counts = model_statistics(reconstruction)
        models.append({
            "index": index,
            "num_reg_images": counts.num_reg_images,
            "num_points3D": counts.num_points3D,
            "mean_track_length": counts.mean_track_length,
            "mean_reprojection_error_px": counts.mean_reprojection_error_px,
        })
    report = {
        "colmap_sdr_version": __version__,
        "pycolmap_version": PYCOLMAP_VERSION,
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
    lines += _skipped_text(report.get("skipped_files") or [])
    lines.append(
        f"view graph: {mapper['num_images']} images, {mapper['num_verified_pairs']} pairs; "
        f"rotations kept {mapper['num_rotation_nodes']} cameras, removed "
        f"{mapper['rotation_outlier_edges']} outlier pairs"
    )
    calibration = mapper.get("focal_calibration") or {}
    if calibration.get("outcome") not in (None, "not needed", "disabled"):
        focal = ", ".join(f"{_number(c.get('focal_before_px'), '.0f')} -> "
                          f"{_number(c.get('focal_after_px'), '.0f')} px"
                          for c in calibration.get("cameras", [])[:4])
        lines.append(f"focal calibration ({len(calibration.get('cameras', []))} cameras without "
                     f"a prior): {calibration['outcome']}{f'; {focal}' if focal else ''}")
    lines.append(
        f"lines: {mapper['num_lines']} ({mapper['num_degenerate_lines']} degenerate); "
        f"rigid components: {', '.join(map(str, mapper['rigid_component_sizes'][:8])) or 'none'}"
    )
    for model in mapper["models"]:
        gap = model["spectral_gap"]
        certified = {True: "certified", False: "not certified", None: "no certificate"}[
            model["certified"]]
        resected = model.get("num_resected") or 0
        lines.append(
            f"model {model['index']}: {model['num_reg_images']} images"
            f"{f' ({resected} by resection)' if resected else ''}, {model['num_points3D']} "
            f"points, reprojection error {_number(model['mean_reprojection_error_px'])} px, "
            + (f"centres from the points ({'; '.join(model['location_problems'])})"
               if model["location_method"] == "points" else
               # The rig relaxation is tight by construction: a linear system, no gap to show.
               f"frame centres by the rig relaxation {model['location_status']}"
               if model["location_method"] == "rig" else
               f"locations {model['location_method']} {model['location_status']}, spectral gap "
               f"{_number(gap)} ({certified})")
            + ("; centres solved again from the points" if model.get("repositioned")
               and model["location_method"] != "points" else "")
            + f"; {verdict_text(model)}"
        )
        lines += [text for text in (prior_text(model), rig_text(model)) if text]
    lines += [f"warning: {warning}" for warning in mapper.get("warnings", [])]
    if mapper["left_out_images"]:
        lines.append(f"left out {len(mapper['left_out_images'])} images:")
        lines += [f"  {e['image_name']}: {e['reason']}" for e in mapper["left_out_images"]]
    lines.append("time (s): " + ", ".join(
        f"{name} {_number(seconds, '.1f')}" for name, seconds in report["timings_s"].items()
    ))
    return "\n".join(lines)


# Skipped files the summary names; report.json lists every one.
_MAX_SKIPPED_LINES = 20


def _skipped_text(skipped: list[Mapping[str, str]]) -> list[str]:
    """The summary's lines naming the files of the image folder that were not used."""
    if not skipped:
        return []
    lines = [f"skipped {len(skipped)} files:"]
    lines += [f"  {entry['file']}: {entry['reason']}" for entry in skipped[:_MAX_SKIPPED_LINES]]
    if len(skipped) > _MAX_SKIPPED_LINES:
        lines.append(f"  ... and {len(skipped) - _MAX_SKIPPED_LINES} more (report.json lists "
                     "every one)")
    return lines


def verdict_text(model: Mapping[str, Any]) -> str:
    """``"good"``, or ``"SUSPECT: <problems>"`` for one model of a report."""
    if model.get("verdict", "good") == "good":
        return "good"
    return "SUSPECT: " + "; ".join(model.get("problems", []))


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
            try:
                written["plot"] = plot_top_view(
                    folder / "cameras.png", poses.centres,
                    title=f"model {min(reconstructions)}: {len(poses)} cameras, top view",
                )
            except PngUnavailable as exc:
                logger.warning("cameras.png not written: %s", exc)
    return written
