"""Position priors benchmark (issue 14): our mapper with and without priors beside COLMAP's
global mapper (GLOMAP) and COLMAP's incremental mapper with its prior-aware options, on the
same synthetic databases with priors.

Three camera layouts (:mod:`colmap_sdr.evaluation.synthetic_layouts`: a free-flying set, a
lawnmower drone strip and a straight forward-driving path, scenes about 100 m across, 80
frames each) and per layout five prior settings: noise of 0.5, 2 and 5 m, and 2 m with 5 % and
20 % of the priors replaced by gross errors (20 to 50 m off in a random direction). One
collection per layout (cached under ``data/priors-<layout>/``), one copy of it per setting
with its Cartesian priors (their covariance written), one copy per mapper run.

GLOMAP and our mapper with the priors ignored do not read them, so their rows do not depend on
the setting: running them at one setting per layout (``--settings 2:0``) is enough.

Figures per run: registered images and models; the metric centre error against the truth
without any alignment (the priors' frame is the truth's) and after a least-squares
similarity (the only one that means anything for a mapper that is not metric); the priors we
rejected and how many of them were gross; the mapper's seconds. The section "Position priors"
of BENCHMARKS.md is rewritten with every row measured so far (``data/priors-results.json``).

    python scripts/bench_priors.py                        # everything (about 50 minutes)
    python scripts/bench_priors.py --layouts road --mappers ours ours-nopriors --settings 2:0.2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, write_section  # noqa: E402
from _mapper_runs import REPO_ROOT, code_version, run_mapper_on_copy, snapshot  # noqa: E402

LAYOUTS = ("free", "strip", "road")
# (prior noise in metres, fraction of gross prior errors)
SETTINGS = ((0.5, 0.0), (5.0, 0.0), (2.0, 0.0), (2.0, 0.05), (2.0, 0.2))
# Every row measured, by (layout, noise, fraction, mapper): a partial rerun replaces its own
# rows and the section shows them all.
RESULTS = REPO_ROOT / "data" / "priors-results.json"
MAPPERS = ("ours", "ours-clean", "ours-nopriors", "glomap", "incremental-priors")
LABELS = {"ours": "colmap-sdr (priors)",
          "ours-clean": "colmap-sdr (priors, the gross ones deleted first)",
          "ours-nopriors": "colmap-sdr (priors ignored)",
          "glomap": "GLOMAP", "incremental-priors": "incremental (use_prior_position)"}


def parse_setting(text: str) -> tuple[float, float]:
    """``NOISE:FRACTION`` of ``--settings``, e.g. ``2:0.2``."""
    noise, _, fraction = text.partition(":")
    try:
        return float(noise), float(fraction or 0.0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} but expected NOISE_M:GROSS_FRACTION") from None


@dataclass
class Row:
    layout: str
    noise_m: float
    gross: float
    mapper: str
    registered: str
    models: int
    metric_median: float | None
    metric_max: float | None
    aligned_median: float | None
    rejected: str
    seconds: float | None
    failure: str = ""


def collection(layout: str) -> tuple[Path, np.ndarray]:
    """The layout's cached database (no priors) and true centres (row k: image id k + 1)."""
    from colmap_sdr.evaluation.synthetic_layouts import write_layout_collection

    folder = REPO_ROOT / "data" / f"priors-{layout}"
    database, truth = folder / "database.db", folder / "centres.json"
    if not (database.is_file() and truth.is_file()):
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        written = write_layout_collection(database, {"layout": layout})
        truth.write_text(json.dumps(written.centres.tolist()))
        print(f"{layout}: {written.num_verified_pairs} verified pairs", flush=True)
    return database, np.array(json.loads(truth.read_text()))


def errors(model, centres: np.ndarray) -> tuple[float, float, float]:
    """Median and max metric centre error (no alignment) and the median after a similarity."""
    import pycolmap

    ids = np.array(sorted(model.reg_image_ids()))
    estimate = np.array([model.image(int(i)).projection_center() for i in ids])
    truth = centres[ids - 1]
    metric = np.linalg.norm(estimate - truth, axis=1)
    sim = pycolmap.estimate_sim3d(estimate, truth)
    aligned = (np.linalg.norm(estimate @ (sim.scale * sim.rotation.matrix()).T
                              + np.asarray(sim.translation) - truth, axis=1)
               if sim is not None else np.full(len(ids), np.nan))
    return float(np.median(metric)), float(metric.max()), float(np.median(aligned))


def rejected_text(work: Path, gross: np.ndarray) -> str:
    """``rejected (of them gross) / gross`` from our report, for our rows."""
    report = work / "sparse" / "report.json"
    if not report.is_file():
        return ""
    models = json.loads(report.read_text())["models"]
    names = [name for m in models for name in (m.get("priors") or {}).get("rejected_images", [])]
    ids = np.array([int(name.removesuffix(".jpg")[-4:]) for name in names], dtype=np.int64)
    hit = int(gross[ids - 1].sum()) if ids.size else 0
    return f"{ids.size} ({hit}) / {int(gross.sum())}"


def bench(layout: str, noise: float, fraction: float, mappers: list[str], threads: int,
          scratch: Path) -> list[Row]:
    from colmap_sdr.evaluation.synthetic_layouts import write_position_priors

    source, centres = collection(layout)
    setting = scratch / f"{layout}-{noise}-{fraction}"
    setting.mkdir()
    database = setting / "database.db"
    snapshot(source, database)
    # Seeded by the noise alone: the same noise at every gross fraction.
    gross = write_position_priors(database, centres, noise, fraction,
                                  np.random.default_rng(int(1000 * noise)))
    images = setting / "images"
    images.mkdir()
    rows = []
    for mapper in mappers:
        kind = "ours" if mapper.startswith("ours") else mapper
        options = {"refinement": {"extract_colors": False}}
        if mapper == "ours-nopriors":
            options["priors"] = {"use_priors": False}
        work = setting / mapper
        source = database
        if mapper == "ours-clean":
            # The reference of "rejected without hurting": the same priors, the gross ones
            # gone (the best the kept priors allow).
            source = setting / "clean.db"
            snapshot(database, source)
            _delete_priors(source, np.flatnonzero(gross) + 1)
        run = run_mapper_on_copy(kind, source, images, work, threads,
                                 ours_options=options if kind == "ours" else None)
        registered, metric = "", (None, None, None)
        if run.models:
            metric = errors(run.models[0], centres)
            registered = (f"{run.models[0].num_reg_images()} / "
                          f"{sum(m.num_reg_images() for m in run.models)} / {len(centres)}")
        rows.append(Row(layout, noise, fraction, mapper, registered, len(run.models), *metric,
                        rejected_text(work / kind, gross) if mapper.startswith("ours") else "",
                        run.seconds, run.failure))
        print(f"{layout} {noise} m {fraction:.0%} {mapper}: {registered} metric "
              f"{metric[0]} aligned {metric[2]} {run.seconds} s {run.failure}", flush=True)
    return rows


def _delete_priors(database: Path, image_ids: np.ndarray) -> None:
    """Delete the pose priors of ``image_ids`` (all of them written back but those)."""
    import pycolmap

    with pycolmap.Database.open(str(database)) as db:
        priors = db.read_all_pose_priors()
        db.clear_pose_priors()
        for prior in priors:
            if prior.corr_data_id.id not in set(image_ids.tolist()):
                db.write_pose_prior(prior)


def _cell(value: float | None, spec: str = ".3g") -> str:
    return "-" if value is None else format(value, spec)


def table(rows: list[Row]) -> str:
    header = ["layout", "prior noise m", "gross priors", "mapper",
              "registered (largest / all / images)", "models", "metric err median m",
              "metric err max m", "aligned err median m", "rejected (gross) / gross", "s"]
    return markdown_table(header, [
        [r.layout, r.noise_m, f"{r.gross:.0%}", LABELS[r.mapper], r.registered or r.failure,
         r.models, _cell(r.metric_median), _cell(r.metric_max), _cell(r.aligned_median),
         r.rejected or "-", _cell(r.seconds, ".1f")] for r in rows])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=LAYOUTS)
    parser.add_argument("--mappers", nargs="+", default=list(MAPPERS), choices=MAPPERS)
    parser.add_argument("--settings", nargs="+", type=parse_setting, default=list(SETTINGS),
                        metavar="NOISE_M:GROSS_FRACTION")
    parser.add_argument("--num_threads", type=int, default=os.cpu_count())
    parser.add_argument("--no_write", action="store_true", help="print only")
    args = parser.parse_args()
    import pycolmap
    pycolmap.logging.minloglevel = 1
    version = code_version(None)
    known = {} if args.no_write or not RESULTS.is_file() else {
        (r["layout"], r["noise_m"], r["gross"], r["mapper"]): Row(**r)
        for r in json.loads(RESULTS.read_text())}
    with tempfile.TemporaryDirectory(prefix="bench_priors_") as scratch:
        for layout in args.layouts:
            for noise, fraction in args.settings:
                for row in bench(layout, noise, fraction, args.mappers, args.num_threads,
                                 Path(scratch)):
                    known[(row.layout, row.noise_m, row.gross, row.mapper)] = row
            # After each layout: a run stopped later keeps the rows it made.
            rows = sorted(known.values(), key=_order)
            print(table(rows), flush=True)
            if not args.no_write:
                RESULTS.write_text(json.dumps([dataclasses.asdict(r) for r in rows], indent=1))
                write_section("position-priors", "Position priors", _body(rows, version,
                                                                           args.num_threads))


def _order(row: Row) -> tuple:
    return (LAYOUTS.index(row.layout), row.gross, row.noise_m, MAPPERS.index(row.mapper))


def _body(rows: list[Row], version: str, threads: int) -> str:
    return (
        "Synthetic databases with Cartesian position priors "
        "(`colmap_sdr.evaluation.synthetic_layouts`: 80 frames, one PINHOLE camera with a "
        "focal prior, 0.7 px keypoint noise, 25 % outlier matches, 20 retrieval partners per "
        "image; priors are the true centres plus isotropic Gaussian noise, their covariance "
        "written, a fraction replaced by gross errors 20 to 50 m off). Each mapper ran in a "
        f"child process on its own copy, random_seed 0, {threads} threads. Metric "
        "error: the model's centres against the truth as they are (the priors' frame is the "
        "truth's); aligned: after the least-squares similarity of the registered centres. "
        "'rejected (gross) / gross': the priors our mapper rejected, how many of those were "
        "gross errors, and the gross ones there were. 'gross ones deleted first': the same "
        "database with the gross priors deleted, the reference for the error the kept priors "
        "allow. GLOMAP and the priors-ignored rows do not depend on the priors and ran at "
        f"2 m only. {version}.\n\n" + table(rows))


if __name__ == "__main__":
    main()
