"""Refinement variants on one real set (issue 13): the mapper's stage 6 alone, run again with
changed refinement settings on the same located models.

The numerical stages (view graph to locations) run once per set and code version; their
refinement job (:class:`colmap_sdr.colmap.refinement_job.RefinementJob`) is cached in
``data/<set>/refinement_job-<commit>.pkl``. Each variant then runs
:func:`colmap_sdr.colmap.refinement_job.refine_models` on that job in a fresh process, and is
timed per step and scored against the ground truth (largest model, similarity-aligned).

Usage::

    python scripts/bench_refinement.py                                   # dino, default variants
    python scripts/bench_refinement.py --set fountain-P11 --variants "" "ba_refinements=3"

A variant is a space-separated list of ``field=value`` of
:class:`colmap_sdr.colmap.model_refinement.RefineSettings` (values in JSON); "" is the default settings.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import multiprocessing
import os
import pickle
import queue as queue_module
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, write_section  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DATASETS = REPO_ROOT.parent / "shared" / "datasets"

# set -> (image folder, ground truth loader name); databases are those of bench_real.py.
SETS = {
    "dino": (DATASETS / "middlebury/dino", "middlebury"),
    "templeSparseRing": (DATASETS / "middlebury/templeSparseRing", "middlebury"),
    "fountain-P11": (DATASETS / "strecha/fountain-P11/images", "strecha"),
    "Herz-Jesus-P25": (DATASETS / "strecha/Herz-Jesus-P25/images", "strecha"),
}
DEFAULT_VARIANTS = ["ba_function_tolerance=1e-6", "", "ba_function_tolerance=1e-5 ba_refinements=3"]
STEPS = ("triangulation", "positioning", "bundle_adjustment", "resection")


def parse_variant(text: str) -> dict[str, object]:
    changes = {}
    for item in text.split():
        key, _, value = item.partition("=")
        changes[key] = json.loads(value)
    return changes


def ground_truth(name: str):
    from colmap_sdr.evaluation.datasets import load_middlebury_ground_truth, load_strecha_ground_truth
    from colmap_sdr.evaluation.poses import CameraPoses

    folder, kind = SETS[name]
    if kind == "middlebury":
        (par,) = folder.glob("*_par.txt")
        return CameraPoses.from_poses(load_middlebury_ground_truth(par))
    return CameraPoses.from_poses(load_strecha_ground_truth(folder.parent))


def build_job(name: str, path: Path) -> None:
    """The numerical stages of the mapper on the set's database, their job pickled to ``path``."""
    from colmap_sdr.colmap.calibration import calibrated_database
    from colmap_sdr.pipeline.mapper import (
        line_stage, location_stage, rigidity_stage, rotation_stage, view_graph_stage,
    )
    from colmap_sdr.pipeline.options import MapperOptions
    from colmap_sdr.pipeline.refinement_stage import refinement_job

    database = REPO_ROOT / "data" / name / "database.db"
    options = MapperOptions.from_dict({"refinement": {"extract_colors": False}})
    with calibrated_database(database, random_seed=options.random_seed) as calibration:
        if calibration.database_path != database:
            raise SystemExit(f"{name}: its cameras need focal calibration; not supported here")
    view_graph = view_graph_stage(database, options)
    rotations = rotation_stage(view_graph, options)
    lines = line_stage(view_graph, rotations, options)
    rigidity = rigidity_stage(lines, view_graph.num_nodes, options)
    locations = location_stage(view_graph, lines, rigidity, options)
    job = refinement_job(database, SETS[name][0], view_graph, rotations, locations, options)
    path.write_bytes(pickle.dumps(job))


def run_variant(job_path: Path, name: str, changes: dict[str, object], queue) -> None:
    """One refinement of the cached job with ``changes``; its figures go on ``queue``."""
    from colmap_sdr.colmap.refinement_job import refine_models
    from colmap_sdr.evaluation.evaluate import evaluate_reconstruction

    job = pickle.loads(job_path.read_bytes())
    job = dataclasses.replace(job, settings=dataclasses.replace(job.settings, **changes))
    start = time.perf_counter()
    outcome = refine_models(job)
    seconds = time.perf_counter() - start
    model = outcome.models[0].reconstruction
    errors = evaluate_reconstruction(model, ground_truth(name))
    queue.put({
        "registered": int(model.num_reg_images()), "points": int(model.num_points3D()),
        "reprojection_px": float(model.compute_mean_reprojection_error()),
        "centre_m": float(np.median(errors.centre_errors_m)),
        "rotation_deg": float(np.median(errors.rotation_errors_deg)),
        "seconds": seconds, "steps": outcome.seconds,
    })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", default="dino", choices=list(SETS))
    parser.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS)
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    commit = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True, check=True).stdout.strip()
    # The job depends on the working tree, not only the commit: an uncommitted change of the
    # stages or of RefineSettings needs a job of its own.
    diff = subprocess.run(["git", "-C", str(REPO_ROOT), "diff", "HEAD", "--", "colmap_sdr"],
                          capture_output=True, check=True).stdout
    tree = commit + (f"-{hashlib.sha1(diff).hexdigest()[:7]}" if diff else "")
    job_path = REPO_ROOT / "data" / args.set / f"refinement_job-{tree}.pkl"
    if not job_path.is_file():
        print(f"{args.set}: numerical stages ...", flush=True)
        build_job(args.set, job_path)
    rows = []
    context = multiprocessing.get_context("spawn")  # a fresh process per variant
    for text in args.variants:
        changes = parse_variant(text)
        queue = context.Queue()
        process = context.Process(target=run_variant, args=(job_path, args.set, changes, queue))
        process.start()
        figures = None
        while figures is None:
            try:
                figures = queue.get(timeout=1.0)
            except queue_module.Empty:
                if not process.is_alive():
                    raise SystemExit(f"variant {text!r}: its process ended with exit code "
                                     f"{process.exitcode} before reporting") from None
        process.join()
        steps = figures["steps"]
        rows.append([
            text or "(defaults)", figures["registered"], figures["points"],
            f"{figures['reprojection_px']:.3f}", f"{1000 * figures['centre_m']:.3f}",
            f"{figures['rotation_deg']:.4f}",
            *(f"{steps.get(step, 0.0):.1f}" for step in STEPS), f"{figures['seconds']:.1f}",
        ])
        print(rows[-1], flush=True)
    header = ["variant", "registered", "points", "reproj px", "centre err median mm",
              "rot err median deg", *(f"{step} s" for step in STEPS), "refinement s"]
    table = markdown_table(header, rows)
    print(table)
    if args.no_write:
        return
    load = os.getloadavg()[0]
    body = (
        f"Code at {commit}; load average {load:.1f} at the end"
        + (" (above 2 on these 2 cores: other jobs shared the machine and the seconds are "
           "noisy)" if load > 2 else "") + ".\n\n"
        f"The numerical stages ran once on `data/{args.set}/database.db`; each variant refined "
        "the same located models in a fresh process (`refine_models`: triangulation, "
        "repositioning where the location problem asked for it, bundle-adjustment rounds with "
        "resection between them). Errors of the largest model against the ground truth after a "
        "similarity alignment.\n\n" + table + "\n"
    )
    write_section(f"refinement-{args.set}", f"Refinement variants on {args.set} (issues 13 and 25)", body)


if __name__ == "__main__":
    main()
