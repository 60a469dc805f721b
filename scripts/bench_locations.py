"""Location-solver benchmarks: the seed's Table 2 and Figure 5, and a scaling table.

    python scripts/bench_locations.py --part table2     # n = 100, 200; 10 trials per cell
    python scripts/bench_locations.py --part figure5    # n = 50; spectral gap and NRMSE vs sigma
    python scripts/bench_locations.py --part scaling    # n = 100 .. 1000; seconds, memory
    python scripts/bench_locations.py                   # all three

Each part prints its table and rewrites its own section of BENCHMARKS.md.

Readings of the seed where it is silent (section 5.1):
* Graphs: "random parallel rigid graphs with average degree n/4 and minimum degree 3n/100" is
  read as an Erdos-Renyi graph with that average degree in which one random node keeps only
  3n/100 of its edges (``colmap_sdr.locations.synthetic.random_rigid_graph``); one graph per n is fixed,
  and locations and noise are redrawn in every trial, as the seed says.
* NRMSE (5.2) after a least-squares fit of translation, scale and sign.
* Figure 5: densities theta = 2m / (n (n - 1)) of Erdos-Renyi graphs, redrawn until parallel rigid.
* Scaling: sigma = 0.01, p = 0 (the issue names no noise level for it), minimum degree 3.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _benchmarks import markdown_table, peak_rss_mib, write_section  # noqa: E402

from colmap_sdr import AdmmOptions, LocationOptions, estimate_locations, nrmse  # noqa: E402
from colmap_sdr.motion.rigidity import is_parallel_rigid  # noqa: E402
from colmap_sdr.locations.synthetic import (  # noqa: E402
    erdos_renyi_edges,
    noisy_directions,
    random_rigid_graph,
)

# The seed's Table 2 (SDR, LS) for n = 100 and n = 200.
SEED_TABLE2 = {
    ("sigma", 0.01): {100: (0.0209, 0.0417), 200: (0.0178, 0.0525)},
    ("sigma", 0.05): {100: (0.0752, 1.1947), 200: (0.0368, 1.0760)},
    ("sigma", 0.1): {100: (0.1936, 1.2704), 200: (0.1453, 1.3870)},
    ("p", 0.01): {100: (0.1049, 1.1584), 200: (0.1189, 1.1063)},
    ("p", 0.02): {100: (0.1481, 1.1994), 200: (0.1333, 1.1226)},
    ("p", 0.05): {100: (0.2458, 1.2248), 200: (0.2064, 1.3848)},
}


def run_trial(edges: np.ndarray, n: int, sigma: float, p: float, rng: np.random.Generator) -> dict:
    truth = rng.standard_normal((n, 3))
    directions = noisy_directions(truth, edges, sigma, p, rng)
    sdr = estimate_locations(edges, directions, n, LocationOptions())
    ls = estimate_locations(edges, directions, n, LocationOptions(method="ls"))
    return {
        "sdr": nrmse(sdr.locations, truth),
        "ls": nrmse(ls.locations, truth),
        "seconds": sdr.seconds,
        "gap": sdr.spectral_gap,
        "certified": bool(sdr.certified),
    }


def table2(trials: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    graphs = {n: random_rigid_graph(n, n / 4, 3 * n // 100, rng) for n in (100, 200)}
    rows = []
    for (kind, level), seed_values in SEED_TABLE2.items():
        row: list[object] = [f"{kind} = {level}"]
        for n, edges in graphs.items():
            sigma, p = (level, 0.0) if kind == "sigma" else (0.0, level)
            results = [run_trial(edges, n, sigma, p, rng) for _ in range(trials)]
            mean = {k: float(np.mean([r[k] for r in results])) for k in ("sdr", "ls", "seconds", "gap")}
            certified = sum(r["certified"] for r in results)
            seed_sdr, seed_ls = seed_values[n]
            ratio = mean["sdr"] / seed_sdr
            row += [
                f"{mean['sdr']:.4f}",
                f"{seed_sdr:.4f}",
                f"{ratio:.2f}",
                f"{mean['ls']:.4f}",
                f"{seed_ls:.4f}",
                f"{mean['seconds']:.2f}",
                f"{mean['gap']:.4f}",
                f"{certified}/{trials}",
            ]
            print(f"{row[0]:>14} n={n}: SDR {mean['sdr']:.4f} (seed {seed_sdr}) LS {mean['ls']:.4f} "
                  f"(seed {seed_ls}) {mean['seconds']:.2f} s gap {mean['gap']:.4f}", flush=True)
        rows.append(row)
    header = ["noise"]
    for n in graphs:
        header += [f"SDR n={n}", "seed", "ratio", f"LS n={n}", "seed", "SDR s", "gap", "certified"]
    info = ", ".join(
        f"n={n}: m={len(e)}, average degree {2 * len(e) / n:.1f}, minimum degree "
        f"{np.bincount(e.ravel(), minlength=n).min()}"
        for n, e in graphs.items()
    )
    body = (
        f"NRMSE (5.2) averaged over {trials} trials (new locations and noise each trial, one fixed "
        f"graph per n: {info}). SDR = `estimate_locations` defaults (certified low-rank solver); "
        "LS = `method=\"ls\"` (2.2). 'ratio' is our SDR NRMSE over the seed's; 'SDR s' the mean "
        "solve time; 'gap' the mean spectral gap (lambda_1 - lambda_2) / lambda_1 of T*; "
        "'certified' how many solves carried an optimality certificate.\n\n"
        + markdown_table(header, rows)
    )
    print(markdown_table(header, rows))
    write_section("table2", "Seed Table 2: SDR vs LS on synthetic lines", body)


def figure5(trials: int, seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    n = 50
    densities = (0.15, 0.3, 0.6)
    sigmas = 10.0 ** np.arange(-3.0, 0.01, 0.5)
    curves: dict[float, tuple[list[float], list[float]]] = {}
    rows = []
    for theta in densities:
        while True:
            edges = erdos_renyi_edges(n, theta * (n - 1), rng)
            if np.bincount(edges.ravel(), minlength=n).min() > 0 and is_parallel_rigid(n, edges):
                break
        gaps, errors = [], []
        for sigma in sigmas:
            g, e, c = [], [], 0
            for _ in range(trials):
                truth = rng.standard_normal((n, 3))
                directions = noisy_directions(truth, edges, sigma, 0.0, rng)
                result = estimate_locations(edges, directions, n)
                g.append(result.spectral_gap)
                e.append(nrmse(result.locations, truth))
                c += bool(result.certified)
            gaps.append(float(np.mean(g)))
            errors.append(float(np.log10(np.mean(e))))
            rows.append([f"{theta:.2f}", len(edges), f"{np.log10(sigma):.1f}", f"{gaps[-1]:.4f}",
                         f"{errors[-1]:.3f}", f"{c}/{trials}"])
            print(rows[-1], flush=True)
        curves[theta] = (gaps, errors)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for theta, (gaps, errors) in curves.items():
        axes[0].plot(np.log10(sigmas), gaps, marker="o", label=f"theta = {theta}")
        axes[1].plot(np.log10(sigmas), errors, marker="o", label=f"theta = {theta}")
    axes[0].set(xlabel="log10(sigma)", ylabel="spectral gap of T*", title="Tightness of the SDR")
    axes[1].set(xlabel="log10(sigma)", ylabel="log10(NRMSE)", title="Recovery error")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.suptitle(f"Seed Figure 5: n = {n}, {trials} trials per point")
    fig.tight_layout()
    out = Path(__file__).resolve().parent.parent / "docs" / "figure5.png"
    out.parent.mkdir(exist_ok=True)
    fig.savefig(out, dpi=110)
    header = ["density theta", "edges", "log10 sigma", "spectral gap", "log10 NRMSE", "certified"]
    body = (
        f"n = {n}, Erdos-Renyi graphs of density theta (redrawn until parallel rigid), noise model "
        f"(5.1) with p = 0, {trials} trials per point, default solver. Plot: "
        "[docs/figure5.png](docs/figure5.png).\n\n" + markdown_table(header, rows)
    )
    print(markdown_table(header, rows))
    write_section("figure5", "Seed Figure 5: tightness of the relaxation vs noise", body)


def _scaling_child(n: int, solver: str, max_iterations: int, seed: int, queue: mp.Queue) -> None:
    rng = np.random.default_rng(seed)
    degree = min(n / 4, 40)
    # Minimum degree 3 (one pruned node): with average degree 40, 3n/100 would exceed what
    # Erdos-Renyi degrees reach at n = 1000.
    edges = random_rigid_graph(n, degree, 3, rng)
    truth = rng.standard_normal((n, 3))
    directions = noisy_directions(truth, edges, 0.01, 0.0, rng)
    base = peak_rss_mib()
    options = LocationOptions(solver=solver)
    if solver == "admm":
        options = LocationOptions(solver=solver, admm=AdmmOptions(max_iterations=max_iterations))
    start = time.perf_counter()
    result = estimate_locations(edges, directions, n, options)
    seconds = time.perf_counter() - start
    queue.put(
        {
            "m": len(edges),
            "seconds": seconds,
            "iterations": result.iterations,
            "status": result.status.name,
            "certified": result.certified,
            "nrmse": nrmse(result.locations, truth),
            "objective": result.objective,
            # The proven bound on the optimality gap, relative to the objective (low-rank only).
            "gap_bound": result.optimality_gap_bound / result.objective,
            "peak_mib": peak_rss_mib(),
            "base_mib": base,
        }
    )


def _result_of(proc: mp.Process, queue: mp.Queue) -> dict:
    """The child's result, or an error as soon as the child has died without one."""
    import queue as queue_module

    while True:
        try:
            return queue.get(timeout=5.0)
        except queue_module.Empty:
            if not proc.is_alive():
                raise RuntimeError(f"benchmark process exited with code {proc.exitcode}") from None


def scaling(seed: int, sizes: list[int]) -> None:
    ctx = mp.get_context("spawn")
    # ADM beside the low-rank solver on the same instances (n = 50 and the first sizes).
    cases = [(n, "lowrank", 0) for n in [50, *sizes]] + [(50, "admm", 5000), (100, "admm", 5000)]
    rows = []
    for n, solver, iters in cases:
        queue = ctx.Queue()
        proc = ctx.Process(target=_scaling_child, args=(n, solver, iters, seed, queue))
        proc.start()
        out = _result_of(proc, queue)
        proc.join()
        rows.append([
            n, out["m"], solver, f"{out['seconds']:.2f}", out["iterations"], out["status"],
            "-" if out["certified"] is None else str(out["certified"]), f"{out['nrmse']:.4f}",
            f"{out['objective']:.6g}",
            "-" if np.isnan(out["gap_bound"]) else f"{out['gap_bound']:.1e}", f"{out['peak_mib']:.0f}",
        ])
        print(rows[-1], flush=True)
    header = ["n", "m", "solver", "seconds", "iterations", "status", "certified", "NRMSE",
              "objective", "gap bound", "peak RSS MiB"]
    body = (
        "One SDR solve per row in a fresh process (peak RSS is that process's, Python and "
        "libraries included). Graph: `random_rigid_graph(n, min(n/4, 40), 3)` (one node pruned "
        "to degree 3); noise sigma = "
        "0.01, p = 0. 'iterations' are augmented-Lagrangian multiplier updates for lowrank and ADM "
        "iterations for admm (capped at 5000 here). 'gap bound': the low-rank solver's proven bound on "
        "(objective - optimum) / objective (`optimality_gap_bound`, locations/certificate.py).\n\n"
        + markdown_table(header, rows)
    )
    print(markdown_table(header, rows))
    write_section("scaling", "SDR solver scaling", body)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=["table2", "figure5", "scaling", "all"], default="all")
    parser.add_argument("--trials", type=int, default=10)
    parser.add_argument("--seed", type=int, default=2015)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 200, 500, 1000])
    args = parser.parse_args()
    if args.part in ("table2", "all"):
        table2(args.trials, args.seed)
    if args.part in ("figure5", "all"):
        figure5(args.trials, args.seed)
    if args.part in ("scaling", "all"):
        scaling(args.seed, args.sizes)


if __name__ == "__main__":
    main()
