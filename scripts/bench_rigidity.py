"""Benchmark of the parallel rigidity stage: is_parallel_rigid and maximal_rigid_components.

Graphs in R^3 with n = 200, 1000, 5000 nodes: Erdos-Renyi graphs of mean degree 20 and 40,
a sparse case near the rigidity threshold (every new node joins two random earlier ones, mean
degree 4: rigid, but removing one edge at a 2-valent node makes it flexible), the same with
5% of its edges removed (flexible, many components), and two mean-degree-20 blocks sharing one
node (flexible, dense). Each measurement runs in a fresh process so that its peak resident
memory is its own. Targets (issue 3, 2 cores): the test at n = 5000 under 5 s; all components
at n = 1000 under 10 s and at n = 5000 under 2 minutes.

Run from the repository root, one timing benchmark at a time:
    flock /tmp/colmap_sdr_bench.lock python scripts/bench_rigidity.py
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import time

import numpy as np

from _benchmarks import markdown_table, peak_rss_mib, write_section

SIZES = (200, 1000, 5000)
DIM = 3


def erdos_renyi(num_nodes: int, mean_degree: float, rng: np.random.Generator) -> np.ndarray:
    """Uniform random simple graph with num_nodes * mean_degree / 2 edges."""
    target = int(num_nodes * mean_degree / 2)
    keys = np.empty(0, dtype=np.int64)
    while keys.size < target:
        pairs = rng.integers(0, num_nodes, size=(2 * target, 2))
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        lo, hi = pairs.min(axis=1), pairs.max(axis=1)
        keys = np.unique(np.concatenate([keys, lo * num_nodes + hi]))
    keys = rng.permutation(keys)[:target]
    return np.stack([keys // num_nodes, keys % num_nodes], axis=1)


def two_valent_growth(num_nodes: int, rng: np.random.Generator) -> np.ndarray:
    """Each new node joins two distinct random earlier nodes (a Henneberg-type graph)."""
    earlier = np.arange(2, num_nodes)
    first = (rng.random(num_nodes - 2) * earlier).astype(np.int64)
    second = (rng.random(num_nodes - 2) * (earlier - 1)).astype(np.int64)
    second += second >= first
    return np.concatenate([[[0, 1]], np.stack([first, earlier], 1), np.stack([second, earlier], 1)])


def make_graph(case: str, num_nodes: int, seed: int) -> tuple[int, np.ndarray]:
    rng = np.random.default_rng(seed)
    if case == "random, mean degree 20":
        return num_nodes, erdos_renyi(num_nodes, 20, rng)
    if case == "random, mean degree 40":
        return num_nodes, erdos_renyi(num_nodes, 40, rng)
    if case == "sparse 2-valent growth":
        return num_nodes, two_valent_growth(num_nodes, rng)
    if case == "sparse 2-valent growth, 5% edges removed":
        edges = two_valent_growth(num_nodes, rng)
        keep = rng.permutation(len(edges))[: int(0.95 * len(edges))]
        return num_nodes, edges[np.sort(keep)]
    if case == "two degree-20 blocks sharing a node":
        half = num_nodes // 2
        first = erdos_renyi(half + 1, 20, rng)
        second = erdos_renyi(num_nodes - half, 20, rng) + half
        return num_nodes, np.concatenate([first, second])
    raise ValueError(f"unknown case {case!r}")


CASES = (
    "random, mean degree 20",
    "random, mean degree 40",
    "sparse 2-valent growth",
    "sparse 2-valent growth, 5% edges removed",
    "two degree-20 blocks sharing a node",
)


def measure(case: str, num_nodes: int, what: str, seed: int) -> dict:
    """One measurement in this process: seconds, peak RSS and the answer."""
    from colmap_sdr import is_parallel_rigid, maximal_rigid_components
    from colmap_sdr.motion.rigidity import RIGID_EIGENVALUE_MIN, rigidity_eigenvalue

    n, edges = make_graph(case, num_nodes, seed)
    base_mib = peak_rss_mib()
    start = time.perf_counter()
    if what == "test":
        messages: list[str] = []
        handler = logging.Handler()
        handler.emit = lambda record: messages.append(record.getMessage())
        log = logging.getLogger("colmap_sdr.motion.rigidity")
        log.addHandler(handler)
        log.setLevel(logging.INFO)
        answer: object = [bool(is_parallel_rigid(n, edges, dim=DIM, random_seed=seed)), messages]
    elif what == "eigenvalue":
        if np.bincount(edges.ravel(), minlength=n).min() == 0:
            answer = "isolated node"
        else:
            value = rigidity_eigenvalue(n, edges, DIM, seed)
            answer = "unconverged" if value is None else f"{value:.2e}"
    else:
        comps = maximal_rigid_components(n, edges, dim=DIM)
        answer = [len(comps), int(comps[0].size) if comps else 0]
    seconds = time.perf_counter() - start
    return {
        "seconds": seconds,
        "peak_mib": peak_rss_mib(),
        "base_mib": base_mib,
        "answer": answer,
        "edges": int(len(edges)),
        "threshold": RIGID_EIGENVALUE_MIN,
    }


def run_child(case: str, num_nodes: int, what: str, seed: int) -> dict:
    # One BLAS thread: the stage is sparse products and Python, and a multi-threaded OpenBLAS
    # on a shared, loaded 2-core machine made the small dense solves 4-10x slower.
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, __file__, "--child", case, str(num_nodes), what, str(seed)],
        check=True, capture_output=True, text=True, env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md")
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        case, n, what, seed = args.child
        print(json.dumps(measure(case, int(n), what, int(seed))))
        return

    header = [
        "graph (R^3)", "n", "m", "rigid", "smallest eigenvalue of W", "test decided by",
        "test s", "test +MiB",
        "components", "largest", "components s", "components +MiB",
    ]
    rows = []
    for case in CASES:
        for n in args.sizes:
            if case.startswith("two degree-20") and n != max(args.sizes):
                continue
            eig = run_child(case, n, "eigenvalue", args.seed)
            test = run_child(case, n, "test", args.seed)
            comps = run_child(case, n, "components", args.seed)
            count, largest = comps["answer"]
            rigid, messages = test["answer"]
            assert rigid == (count == 1 and largest == n), (case, n)
            log = " ".join(messages)
            if "pebble game" in log:
                path = "pebble game"
            elif "extensions alone" in log:
                path = "peeling"
            elif "smallest eigenvalue" in log:
                path = "eigenvalue"
            else:
                path = "degree/count check"
            rows.append([
                case, n, test["edges"], "yes" if rigid else "no", eig["answer"], path,
                f"{test['seconds']:.2f}", f"{test['peak_mib'] - test['base_mib']:.0f}",
                count, largest,
                f"{comps['seconds']:.2f}", f"{comps['peak_mib'] - comps['base_mib']:.0f}",
            ])
            print(markdown_table(header, rows[-1:]).splitlines()[-1], flush=True)
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    table = markdown_table(header, rows)
    print()
    print(table)
    body = (
        f"{table}\n\n"
        "Each measurement is one run in a fresh process; +MiB is how far the call raised that "
        "process's peak resident memory above its peak before the call (the interpreter with "
        f"colmap_sdr and its graph imported: about {test['base_mib']:.0f} MiB). `test` is "
        "`is_parallel_rigid`: nodes of degree 2 to 3d-1 are peeled (Henneberg), and an "
        f"eigenvalue above {test['threshold']:.0e} on the remaining core means rigid; "
        "below it (flexible graphs, and nearly flexible rigid ones) the exact pebble game "
        "decides, so a flexible verdict costs about as much as `maximal_rigid_components`. "
        "The eigenvalue column is the smallest eigenvalue of the degree-normalized W of "
        "Appendix A on the whole graph (before peeling). Targets on 2 cores: the test at "
        "n = 5000 under 5 s, all components at n = 1000 under 10 s and at n = 5000 under "
        f"2 min. BLAS runs on one thread. Load average (1, 5, 15 min) at the end of the run: "
        f"{load}; the machine is shared, so times are upper bounds."
    )
    if not args.no_write:
        write_section("rigidity", "Parallel rigidity (issue 3)", body)


if __name__ == "__main__":
    main()
