"""The seed's Table 4 (section 5.3) side by side with COLMAP's two mappers.

For each of fountain-P11 and Herz-Jesus-P25, one database (``data/<scene>/database.db``, built by
``scripts/build_strecha_database.py``: SIFT, exhaustive matching, verification with relative
poses, one shared PINHOLE camera from ``K.txt``) is mapped by

- ``colmap_sdr.pipeline.mapper`` with the SDR (2.6) and, as the baseline, with LS (2.2) locations;
- ``pycolmap.global_mapping`` (GLOMAP);
- ``pycolmap.incremental_mapping``.

Each run gets its own copy of the database in a temporary folder, so no run can modify the shared
one (its SHA-256 is checked before and after). The largest model of each run is aligned to the
Strecha ground truth by the least-squares similarity of the camera centres
(``colmap_sdr.evaluation.evaluate``); the table gives registered images, centre errors in metres, rotation
errors in degrees, the NRMSE (5.2) and the mapper wall time (matching excluded, model writing
included for all three). The rows "before BA" evaluate the location stage's raw centres
(``MapperResult.sdr_locations``). The seed's Table 4 figures are printed beside ours.

Run from the repository root, under the shared benchmark lock::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_table4.py
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, peak_rss_mib, write_section  # noqa: E402

from colmap_sdr.evaluation.evaluate import (  # noqa: E402
    CameraPoses,
    EvaluationResult,
    evaluate_reconstruction,
    load_reference,
)
from colmap_sdr.locations import LocationOptions  # noqa: E402
from colmap_sdr.colmap.output import write_models  # noqa: E402
from colmap_sdr.pipeline.mapper import MapperResult, run_mapper  # noqa: E402
from colmap_sdr.pipeline.options import MapperOptions  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
STRECHA_ROOT = REPO_ROOT.parent / "shared" / "datasets" / "strecha"
SCENES = ("fountain-P11", "Herz-Jesus-P25")

# Seed Table 4, location errors in metres (SDR, LS and Bundler, an incremental mapper).
SEED_TABLE4_M = {
    "fountain-P11": {"sdr": 0.0002, "ls": 0.0048, "bundler": 0.0072},
    "Herz-Jesus-P25": {"sdr": 0.0053, "ls": 0.0054, "bundler": 0.0308},
}


@dataclass
class Run:
    """One mapper run: its best model's evaluation, model count and wall time."""

    label: str
    evaluation: EvaluationResult | None
    num_models: int
    seconds: float | None
    seed_m: float | None = None
    note: str = ""


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def timed_on_copy(database: Path, work: Path, name: str,
                  mapper: Callable[[Path, Path], object]) -> tuple[object, float]:
    """Run ``mapper(database_copy, output_folder)`` on a private copy; return its value and seconds."""
    folder = work / name
    folder.mkdir()
    copy = folder / "database.db"
    shutil.copyfile(database, copy)
    output = folder / "sparse"
    output.mkdir()
    start = time.perf_counter()
    value = mapper(copy, output)
    return value, time.perf_counter() - start


def largest(reconstructions: dict[int, pycolmap.Reconstruction]) -> pycolmap.Reconstruction | None:
    if not reconstructions:
        return None
    return max(reconstructions.values(), key=lambda r: r.num_reg_images())


def evaluate_models(label: str, reconstructions: dict[int, pycolmap.Reconstruction], seconds: float,
                    reference: CameraPoses, seed_m: float | None = None) -> Run:
    best = largest(reconstructions)
    evaluation = evaluate_reconstruction(best, reference) if best is not None else None
    return Run(label, evaluation, len(reconstructions), seconds, seed_m)


def ours(database: Path, work: Path, image_path: Path, reference: CameraPoses, method: str,
         seed_m: float) -> list[Run]:
    """Our mapper (run_mapper + write_models = global_mapping), after and before bundle adjustment."""
    options = MapperOptions(locations=LocationOptions(method=method))

    def mapper(copy: Path, output: Path) -> MapperResult:
        result = run_mapper(copy, image_path, options)
        write_models(result.reconstructions, output)
        return result

    result, seconds = timed_on_copy(database, work, f"ours_{method}", mapper)
    label = "SDR (2.6)" if method == "sdr" else "LS (2.2)"
    after = evaluate_models(f"colmap-sdr, {label} + BA", result.reconstructions, seconds, reference, seed_m)
    report = result.report
    # The spectral gap certifies the SDR only; LS has no relaxation to certify.
    gap = f"spectral gap {report.spectral_gap:.4f}, " if method == "sdr" else ""
    after.note = (f"{gap}reproj {report.mean_reprojection_error_px:.2f} px, "
                  f"locations {report.timings_s.get('locations', float('nan')):.2f} s")
    # Raw centres of the main model only: other models live in their own frames (and a camera
    # shared by two rigid components keeps the later one's centre), so with several models the
    # main model's registered images stand for its rigid component.
    raw = result.sdr_locations
    if report.num_models > 1:
        main_model = result.reconstructions[0]
        names = {main_model.image(i).name for i in main_model.reg_image_ids()}
        raw = {n: c for n, c in raw.items() if n in names}
    raw = CameraPoses.from_centres(raw)
    before = Run(f"colmap-sdr, {label} locations before BA", evaluate_reconstruction(raw, reference),
                 report.num_models, None, seed_m)
    return [after, before]


def pycolmap_runs(database: Path, work: Path, image_path: Path, reference: CameraPoses,
                  seed_bundler_m: float, skip_incremental: bool) -> list[Run]:
    global_options = pycolmap.GlobalPipelineOptions()
    global_options.random_seed = 0
    recs, seconds = timed_on_copy(database, work, "glomap", lambda copy, out: pycolmap.global_mapping(
        copy, image_path, out, global_options))
    runs = [evaluate_models("pycolmap.global_mapping (GLOMAP)", recs, seconds, reference)]
    if not skip_incremental:
        incremental_options = pycolmap.IncrementalPipelineOptions()
        incremental_options.random_seed = 0
        recs, seconds = timed_on_copy(database, work, "incremental",
                                      lambda copy, out: pycolmap.incremental_mapping(
                                          copy, image_path, out, incremental_options))
        runs.append(evaluate_models("pycolmap.incremental_mapping", recs, seconds, reference,
                                    seed_bundler_m))
    return runs


def scene_runs(scene: str, skip_incremental: bool) -> list[Run]:
    database = REPO_ROOT / "data" / scene / "database.db"
    if not database.exists():
        raise FileNotFoundError(f"{database} is missing: run scripts/build_strecha_database.py")
    image_path = STRECHA_ROOT / scene / "images"
    reference = load_reference(STRECHA_ROOT / scene)
    seed = SEED_TABLE4_M[scene]
    digest = sha256(database)
    with tempfile.TemporaryDirectory(prefix=f"bench_table4_{scene}_") as folder:
        work = Path(folder)
        runs = ours(database, work, image_path, reference, "sdr", seed["sdr"])
        runs += ours(database, work, image_path, reference, "ls", seed["ls"])
        runs += pycolmap_runs(database, work, image_path, reference, seed["bundler"], skip_incremental)
    if sha256(database) != digest:
        raise RuntimeError(f"{database} changed during the benchmark")
    return runs


def row(scene: str, run: Run) -> list[object]:
    e = run.evaluation
    seconds = "" if run.seconds is None else f"{run.seconds:.1f}"
    seed = "" if run.seed_m is None else f"{run.seed_m:.4f}"
    if e is None:
        return [scene, run.label, "0", run.num_models, "", "", "", "", "", "", seconds, seed, run.note]
    rotation = ("" if e.rotation_errors_deg is None
                else f"{e.median_rotation_error_deg:.3f} / {e.max_rotation_error_deg:.3f}")
    return [scene, run.label, f"{e.num_registered}/{e.num_reference_images}", run.num_models,
            f"{e.median_centre_error_m:.5f}", f"{e.mean_centre_error_m:.5f}",
            f"{e.max_centre_error_m:.5f}", rotation, f"{e.nrmse:.5f}", seconds, seed, run.note]


def verdicts(scene: str, runs: list[Run]) -> list[str]:
    """The issue's three targets, checked on the measured numbers."""
    by_label = {run.label: run for run in runs}
    sdr = by_label["colmap-sdr, SDR (2.6) + BA"]
    glomap = by_label["pycolmap.global_mapping (GLOMAP)"]
    others = [r for r in runs if r.label.startswith("pycolmap") and r.evaluation is not None]
    lines = []
    if sdr.evaluation is None:
        return [f"{scene}: our mapper produced no model"]
    registered = sdr.evaluation.num_registered == sdr.evaluation.num_reference_images
    lines.append(f"{scene}: all images registered: {'yes' if registered else 'NO'} "
                 f"({sdr.evaluation.num_registered}/{sdr.evaluation.num_reference_images})")
    if others:
        best = min(others, key=lambda r: r.evaluation.mean_centre_error_m)
        ok = (sdr.evaluation.mean_centre_error_m <= best.evaluation.mean_centre_error_m
              and sdr.evaluation.median_centre_error_m <= min(
                  r.evaluation.median_centre_error_m for r in others))
        lines.append(
            f"{scene}: centre error no worse than the better pycolmap mapper: {'yes' if ok else 'NO'} "
            f"(ours mean {sdr.evaluation.mean_centre_error_m:.6f} m, median "
            f"{sdr.evaluation.median_centre_error_m:.6f} m; best is {best.label}, mean "
            f"{best.evaluation.mean_centre_error_m:.6f} m, median "
            f"{best.evaluation.median_centre_error_m:.6f} m)")
    if glomap.seconds is not None:
        lines.append(f"{scene}: wall time no more than GLOMAP's: "
                     f"{'yes' if sdr.seconds <= glomap.seconds else 'NO'} "
                     f"({sdr.seconds:.1f} s vs {glomap.seconds:.1f} s)")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="+", default=list(SCENES), choices=SCENES)
    parser.add_argument("--skip_incremental", action="store_true",
                        help="leave out pycolmap.incremental_mapping (the slowest run)")
    parser.add_argument("--verbose_pycolmap", action="store_true", help="keep pycolmap's INFO log")
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    if not args.verbose_pycolmap:
        pycolmap.logging.minloglevel = 1  # warnings and errors only

    rows, checks = [], []
    for scene in args.scenes:
        runs = scene_runs(scene, args.skip_incremental)
        rows += [row(scene, run) for run in runs]
        checks += verdicts(scene, runs)
    header = ["scene", "mapper", "registered", "models", "centre err median m", "mean m", "max m",
              "rot err median / max deg", "NRMSE (5.2)", "mapper s", "seed Table 4 m", "notes"]
    body = (
        "Seed section 5.3, Table 4, beside COLMAP's mappers on the same database per scene "
        "(`data/<scene>/database.db`: SIFT, exhaustive matching, verified relative poses, one "
        "shared PINHOLE camera from K.txt; every run on its own copy). Errors of the largest model "
        "after the least-squares similarity of its camera centres to the Strecha ground truth "
        "(`colmap_sdr.evaluation.evaluate`). Mapper wall time excludes matching and includes writing the "
        "models; one run each, pycolmap mappers with default options and random_seed 0; "
        f"{os.cpu_count()} cores shared with other jobs. The seed column is Table 4's figure for "
        "that method (SDR, LS, and Bundler beside the incremental mapper); the seed does not say "
        "whether its figure is a mean or a median.\n\n"
        + markdown_table(header, rows)
        + "\n\nTargets (issue 5):\n\n" + "\n".join(f"- {line}" for line in checks)
        + f"\n\nPeak RSS {peak_rss_mib():.0f} MiB; load average at the end "
        + " / ".join(f"{v:.1f}" for v in os.getloadavg()) + " (1 / 5 / 15 min)."
    )
    print(body)
    if not args.no_write:
        write_section("table4", "Seed Table 4: Strecha scenes against GLOMAP and incremental", body)


if __name__ == "__main__":
    main()
