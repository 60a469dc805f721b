"""Distributed SDR benchmarks (seed section 3): the seed's Table 3 and a scaling table.

    python scripts/bench_distributed.py --part table3   # n = 200, max_patch_size 70, 9 cells
    python scripts/bench_distributed.py --part scale    # n = 1000 .. 10000, seconds per stage
    python scripts/bench_distributed.py                 # both

Each part prints its table and rewrites its own section of BENCHMARKS.md (keys "table3" and
"distributed-scale") after every finished cell or size, so an interrupted run still records
exactly what ran; ``--no_record`` only prints.

Readings of the seed where it is silent:
* Table 3 uses the Table 2 setup for n = 200 (section 5.1): one fixed graph
  ``random_rigid_graph(200, n/4, 3n/100)``, new locations and noise (5.1) in every trial, here
  with sigma and p together (the table's rows and columns). NRMSE (5.2) of the distributed
  result is taken over the nodes it located (``result.dropped`` is reported beside it).
* Scale: the issue asks for average degree 20 to 40 and names no graph model. ``--graph knn``
  (the default) joins every camera to its nearest neighbours among standard-normal locations,
  as cameras that see the same part of a scene are matched; ``--graph er`` draws an
  Erdos-Renyi graph (``random_rigid_graph`` with minimum degree 3), which has no sparse cuts.
  Every size runs in a fresh process (and the full SDR in another), so that peak memory is that
  size's alone; a size that runs past ``--timeout_s`` is recorded as such.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _benchmarks import markdown_table, peak_rss_mib, write_section  # noqa: E402

from colmap_sdr import estimate_locations, nrmse  # noqa: E402
from colmap_sdr.locations.distributed import DistributedOptions, estimate_locations_distributed  # noqa: E402
from colmap_sdr.core.graph import degrees, require_connected  # noqa: E402
from colmap_sdr.motion.rigidity import maximal_rigid_components  # noqa: E402
from colmap_sdr.locations.synthetic import noisy_directions, random_rigid_graph  # noqa: E402

# The seed's Table 3: (sigma, p) -> (Full, Dist.) NRMSE, n = 200, N_max = 70.
SEED_TABLE3 = {
    (0.01, 0.01): (0.1089, 0.1175), (0.01, 0.02): (0.1255, 0.1342), (0.01, 0.05): (0.1957, 0.1852),
    (0.02, 0.01): (0.1174, 0.1207), (0.02, 0.02): (0.1381, 0.1364), (0.02, 0.05): (0.2064, 0.1960),
    (0.05, 0.01): (0.1426, 0.1385), (0.05, 0.02): (0.1490, 0.1523), (0.05, 0.05): (0.2137, 0.2058),
}
STAGES = ("partition", "rigid_patches", "patch_sdrs", "signs", "stitching")


def located_nrmse(locations: np.ndarray, truth: np.ndarray) -> float:
    """NRMSE (5.2) over the rows the distributed solver located (not NaN)."""
    kept = ~np.isnan(locations).any(axis=1)
    return nrmse(locations[kept], truth[kept])


def distributed_options(max_patch_size: int, num_workers: int | None) -> DistributedOptions:
    return DistributedOptions(
        max_patch_size=max_patch_size, num_workers=num_workers, show_progress=False
    )


def table3(trials: int, seed: int, max_patch_size: int, num_workers: int | None, record: bool = True) -> None:
    rng = np.random.default_rng(seed)
    n = 200
    edges = random_rigid_graph(n, n / 4, 3 * n // 100, rng)
    options = distributed_options(max_patch_size, num_workers)
    rows: list[list[object]] = []
    for cell, ((sigma, p), (seed_full, seed_dist)) in enumerate(SEED_TABLE3.items()):
        full, dist, patches, dropped, full_s, dist_s, certified = [], [], [], [], [], [], 0
        for _ in range(trials):
            truth = rng.standard_normal((n, 3))
            directions = noisy_directions(truth, edges, sigma, p, rng)
            start = time.perf_counter()
            result = estimate_locations(edges, directions, n)
            full_s.append(time.perf_counter() - start)
            certified += bool(result.certified)
            full.append(nrmse(result.locations, truth))
            start = time.perf_counter()
            distributed = estimate_locations_distributed(edges, directions, n, options)
            dist_s.append(time.perf_counter() - start)
            dist.append(located_nrmse(distributed.locations, truth))
            patches.append(len(distributed.patches))
            dropped.append(int(distributed.dropped.size))
        rows.append([
            sigma, p, f"{np.mean(full):.4f}", f"{seed_full:.4f}", f"{np.mean(dist):.4f}",
            f"{seed_dist:.4f}", f"{np.mean(dist) / np.mean(full):.2f}",
            f"{np.mean(patches):.1f} ({min(patches)}-{max(patches)})", f"{np.mean(dropped):.1f}",
            f"{certified}/{trials}", f"{np.mean(full_s):.2f}", f"{np.mean(dist_s):.2f}",
        ])
        print(rows[-1], flush=True)
        header = ["sigma", "p", "Full", "seed Full", "Dist.", "seed Dist.", "Dist./Full",
                  "patches mean (range)", "dropped nodes", "Full certified", "Full s", "Dist. s"]
        body = (
            f"n = {n}, one fixed graph (m = {len(edges)}, average degree "
            f"{2 * len(edges) / n:.1f}, minimum degree {degrees(n, edges).min()}), new locations "
            f"and noise (5.1) with both sigma and p in each of {trials} trials per cell. "
            "Full = `estimate_locations` defaults (certified low-rank SDR) on the whole graph; "
            f"Dist. = `estimate_locations_distributed` with max_patch_size = {max_patch_size} "
            f"({options.executor} executor, num_workers = {num_workers or 'all cores'}). NRMSE "
            "(5.2) averaged over the trials; Dist. over the nodes it located ('dropped nodes' "
            "is the mean count it left out). 'seed' columns: the seed's Table 3. Times are "
            "wall seconds per solve, the distributed one including its process pool's start.\n\n"
            f"Cells done: {cell + 1} of {len(SEED_TABLE3)}.\n\n" + markdown_table(header, rows)
        )
        if record:
            write_section("table3", "Seed Table 3: full vs distributed SDR", body)
    print(markdown_table(header, rows))


def knn_graph(truth: np.ndarray, average_degree: float) -> np.ndarray:
    """Edges joining every point to its nearest neighbours, about ``average_degree`` per node.

    A symmetrised k-nearest-neighbour graph has between k and 2k neighbours per node; k is
    chosen so that the mean lands near the target (the mean is about 1.2 k for standard-normal
    points in R^3: 18.8 at n = 1000 and 17.7 at n = 10000 for k = 15).
    """
    k = max(3, int(round(average_degree / 1.2)))
    _, neighbours = cKDTree(truth).query(truth, k=k + 1)
    pairs = np.stack([np.repeat(np.arange(len(truth)), k), neighbours[:, 1:].ravel()], axis=1)
    pairs.sort(axis=1)
    return np.unique(pairs, axis=0).astype(np.int64)


def scale_instance(n: int, graph: str, average_degree: float, seed: int):
    """Graph, truth and noisy lines (sigma = 0.02, p = 0.02) of one scaling size."""
    rng = np.random.default_rng(seed + n)
    truth = rng.standard_normal((n, 3))
    if graph == "er":
        edges = random_rigid_graph(n, average_degree, 3, rng)
    else:
        edges = knn_graph(truth, average_degree)
        require_connected(n, edges)
        rigid = maximal_rigid_components(n, edges)[0]
        if rigid.size < n:
            raise RuntimeError(f"the {graph} graph of n={n} is not parallel rigid ({rigid.size})")
    directions = noisy_directions(truth, edges, 0.02, 0.02, rng)
    return edges, truth, directions


def scale_child(args: argparse.Namespace) -> None:
    """One size, one method, in this fresh process; prints one JSON line."""
    start = time.perf_counter()
    edges, truth, directions = scale_instance(args.n, args.graph, args.average_degree, args.seed)
    setup_s = time.perf_counter() - start
    out: dict[str, object] = {"m": int(len(edges)), "setup_s": setup_s}
    start = time.perf_counter()
    if args.child == "full":
        result = estimate_locations(edges, directions, args.n)
        out.update(nrmse=nrmse(result.locations, truth), status=result.status.name,
                   certified=result.certified)
    else:
        options = distributed_options(args.max_patch_size, args.workers)
        result = estimate_locations_distributed(edges, directions, args.n, options)
        out.update(
            nrmse=located_nrmse(result.locations, truth), status=result.status.name,
            patches=len(result.patches), dropped=int(result.dropped.size),
            patch_sizes=[int(len(p)) for p in result.patches],
            timings={k: float(result.timings.get(k, float("nan"))) for k in STAGES},
        )
    out["seconds"] = time.perf_counter() - start
    out["peak_mib"] = peak_rss_mib()
    # Pool workers are waited for when the executor shuts down: the largest one's peak.
    out["worker_peak_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    print("RESULT " + json.dumps(out), flush=True)


def run_child(args: argparse.Namespace, n: int, method: str) -> dict | str:
    """Run one size in a fresh process group; its result, or why there is none."""
    command = [
        sys.executable, __file__, "--child", method, "--n", str(n), "--graph", args.graph,
        "--average_degree", str(args.average_degree), "--seed", str(args.seed),
        "--max_patch_size", str(args.max_patch_size),
    ]
    if args.workers is not None:
        command += ["--workers", str(args.workers)]
    # A session of its own, so that a timed-out run's pool workers go with it.
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=args.timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        return f"not finished in {args.timeout_s:.0f} s"
    for line in stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[len("RESULT "):])
    last = (stderr.strip().splitlines() or ["no output"])[-1]
    return f"failed (exit {proc.returncode}): {last[:200]}"


def scale(args: argparse.Namespace) -> None:
    rows: list[list[object]] = []
    header = ["n", "m", "patches (sizes)", "dropped", *[f"{s} s" for s in STAGES], "Dist. total s",
              "Dist. NRMSE", "peak RSS MiB main + largest worker", "Full s", "Full NRMSE",
              "Full peak MiB", "Dist./Full NRMSE"]
    for n in args.sizes:
        dist = run_child(args, n, "dist")
        full = run_child(args, n, "full") if n <= args.full_max_n else "not run (n > --full_max_n)"
        print(n, dist, full, flush=True)
        row: list[object] = [n]
        if isinstance(dist, dict):
            sizes = dist["patch_sizes"]
            row += [
                dist["m"], f"{dist['patches']} ({min(sizes)}-{max(sizes)})", dist["dropped"],
                *[f"{dist['timings'][s]:.1f}" for s in STAGES], f"{dist['seconds']:.1f}",
                f"{dist['nrmse']:.4f}",
                f"{dist['peak_mib']:.0f} + {dist['worker_peak_mib']:.0f}",
            ]
        else:
            row += ["", dist, "", *[""] * len(STAGES), "", "", ""]
        if isinstance(full, dict):
            row += [f"{full['seconds']:.1f}", f"{full['nrmse']:.4f}", f"{full['peak_mib']:.0f}"]
            ratio = dist["nrmse"] / full["nrmse"] if isinstance(dist, dict) else float("nan")
            row.append(f"{ratio:.2f}")
        else:
            row += [full, "", "", ""]
        rows.append(row)
        workers = args.workers or f"{os.cpu_count()} (all cores)"
        body = (
            f"Noise (5.1) sigma = 0.02, p = 0.02; graph `{args.graph}` with average degree about "
            f"{args.average_degree:g} (see the script's docstring), max_patch_size = "
            f"{args.max_patch_size}, process-pool executor with {workers} workers on this "
            f"{os.cpu_count()}-core machine, one BLAS thread per patch SDR (`threads_per_patch` "
            "= 1; the figures of 2026-12-13, with every worker's BLAS on all cores, were up to 6x "
            "slower from the oversubscription). Each method of each size ran in a fresh process "
            f"(time limit {args.timeout_s:.0f} s); peak RSS is that process's (Python and "
            "libraries included) plus the largest single pool worker's (workers run at once, "
            "so the total is at most main + workers x largest). Stage seconds are "
            "`DistributedResult.timings`; 'Dist. total s' is the whole call. Full = "
            "`estimate_locations` defaults on the whole graph. NRMSE (5.2); the distributed "
            "one over the located nodes. Targets of issue 6: n = 5000 in under 10 minutes and "
            "8 GB; distributed NRMSE within 10 % of the full SDR where both ran.\n\n"
            + markdown_table(header, rows)
        )
        if not args.no_record:
            write_section("distributed-scale", "Distributed SDR scaling", body)
    print(markdown_table(header, rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=["table3", "scale", "all"], default="all")
    parser.add_argument("--trials", type=int, default=10, help="Table 3 trials per cell")
    parser.add_argument("--seed", type=int, default=2015)
    parser.add_argument("--max_patch_size", type=int, default=None,
                        help="default 70 for table3 (the seed's), 150 for scale")
    parser.add_argument("--workers", type=int, default=None, help="pool workers (all cores)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000, 5000, 10000])
    parser.add_argument("--graph", choices=["knn", "er"], default="knn")
    parser.add_argument("--average_degree", type=float, default=20.0)
    parser.add_argument("--full_max_n", type=int, default=2000,
                        help="largest n at which the full SDR runs beside the distributed one")
    parser.add_argument("--timeout_s", type=float, default=1800.0,
                        help="time limit of one method at one size")
    parser.add_argument("--no_record", action="store_true",
                        help="print the tables only; BENCHMARKS.md is left as it is")
    parser.add_argument("--child", choices=["dist", "full"], default=None, help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        args.max_patch_size = args.max_patch_size or 150
        scale_child(args)
        return
    if args.part in ("table3", "all"):
        table3(args.trials, args.seed, args.max_patch_size or 70, args.workers, not args.no_record)
    if args.part in ("scale", "all"):
        args.max_patch_size = args.max_patch_size or 150
        scale(args)


if __name__ == "__main__":
    main()
