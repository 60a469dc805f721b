"""The distributed SDR through Dask against the local process pool on a mapper-scale collection
(issue 13: "the Dask path gives the same model as the local pool at 2000 frames").

The collection is the one ``scripts/bench_mapper_scale.py`` wrote to ``data/scale-<N>/``
(run that first). The mapper's stages up to the locations run once (view graph, rotations,
lines, rigidity, default options); then the location stage runs twice on the same lines: with
the default process pool (``executor = "process"``, all cores) and with ``executor = "dask"``
on a ``dask.distributed.LocalCluster`` of ``--workers`` worker processes with one thread
each (what ``--scheduler`` gives the mapper, started here). Compared per located model:
cameras, the location result's status, patches, and the largest difference of the two
centre sets relative to their spread (the same frame: both come from the same stitching of
the same patch results, so equal patch SDRs give equal centres). The refinement after this
stage reads only these centres and the database, and is deterministic for equal input
(``tests/test_reproducible.py``; bit for bit with one thread, to round-off with more), so
equal centres give the same model.

Usage, from the repository root (under the shared benchmark lock)::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_dask.py --size 2000
    python scripts/bench_dask.py --size 500 --no_write

Prints a table and writes it to BENCHMARKS.md, section "Dask against the local pool".
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, write_section  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
TABLE_HEADER = ["frames", "path", "location stage s", "models (cameras)", "statuses",
                "patches", "max centre difference / spread"]


def located_stages(database: Path):
    """The view graph, lines and rigid models of ``database`` under the default options."""
    from colmap_sdr.pipeline.mapper import (line_stage, rigidity_stage, rotation_stage,
                                            view_graph_stage)
    from colmap_sdr.pipeline.options import MapperOptions

    options = MapperOptions()
    view_graph = view_graph_stage(database, options)
    rotations = rotation_stage(view_graph, options)
    lines = line_stage(view_graph, rotations, options)
    rigidity = rigidity_stage(lines, view_graph.num_nodes, options)
    return options, view_graph, lines, rigidity


def timed_locations(view_graph, lines, rigidity, options, client=None):
    from colmap_sdr.pipeline.stages import location_stage

    start = time.perf_counter()
    stage = location_stage(view_graph, lines, rigidity, options, client=client)
    return stage, time.perf_counter() - start


def describe(stage) -> tuple[str, str, str]:
    cameras = ", ".join(str(m.nodes.size) for m in stage.models)
    statuses = ", ".join(m.result.status.name for m in stage.models)
    patches = ", ".join(str(len(getattr(m.result, "patches", ()) or ())) for m in stage.models)
    return f"{len(stage.models)} ({cameras})", statuses, patches


def centre_difference(a, b) -> float:
    """Largest centre difference of two location stages' models over their spread; inf when
    they located different cameras or models."""
    if len(a.models) != len(b.models):
        return float("inf")
    worst = 0.0
    for x, y in zip(a.models, b.models):
        if not np.array_equal(x.nodes, y.nodes):
            return float("inf")
        spread = np.sqrt(np.mean(np.sum((x.centres - x.centres.mean(axis=0)) ** 2, axis=1)))
        worst = max(worst, float(np.max(np.abs(x.centres - y.centres)) / spread))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=2000, help="frames of the collection")
    parser.add_argument("--workers", type=int, default=2, help="Dask worker processes")
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    database = REPO_ROOT / "data" / f"scale-{args.size}" / "database.db"
    if not database.is_file():
        sys.exit(f"no collection at {database}: run scripts/bench_mapper_scale.py --sizes "
                 f"{args.size} first")
    from dask.distributed import Client, LocalCluster

    start = time.perf_counter()
    options, view_graph, lines, rigidity = located_stages(database)
    print(f"stages up to the lines: {time.perf_counter() - start:.1f} s", flush=True)
    pool, pool_s = timed_locations(view_graph, lines, rigidity, options)
    dask_options = dataclasses.replace(
        options, distributed=dataclasses.replace(options.distributed, executor="dask"))
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.WARNING) as cluster, Client(cluster) as client:
        dask, dask_s = timed_locations(view_graph, lines, rigidity, dask_options, client=client)
    difference = centre_difference(pool, dask)
    rows = [[args.size, "process pool", f"{pool_s:.1f}", *describe(pool), ""],
            [args.size, f"Dask LocalCluster ({args.workers} workers x 1 thread)",
             f"{dask_s:.1f}", *describe(dask), f"{difference:.2e}"]]
    table = markdown_table(TABLE_HEADER, rows)
    print(table)
    if args.no_write:
        return
    body = "\n".join([
        f"The location stage of the mapper (default options) on the {args.size}-frame "
        "collection of the mapper-at-scale benchmark, run twice on the same lines: the local "
        "process pool and the Dask executor on a LocalCluster (what `--scheduler` uses). "
        "The difference is the largest centre coordinate difference over the centres' RMS "
        "spread; the refinement after this stage is deterministic for equal centres (bit "
        "for bit with one thread, to round-off with more), so 0 means the same model.",
        "",
        table,
    ])
    write_section("dask-equivalence", "Dask against the local pool (issue 13)", body)


if __name__ == "__main__":
    main()
