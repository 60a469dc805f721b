"""ADM convergence (issue 13, item 4): old against new AdmmOptions defaults.

    python scripts/bench_admm.py        # n = 12, 50, 100, 200; 2500 iterations or 150 s per run
    python scripts/bench_admm.py --sizes 12 50 --max-iterations 5000

Per n and noise setting, one instance: ``random_rigid_graph(n, min(n/4, 40), 3)`` (the graph of
``bench_locations.py --part scaling``), Gaussian locations, noise model (5.1) with sigma = 0.01
and p = 0 or 0.05. The reference optimum p* is the certified low-rank solver's (its proven gap
bound is printed). Every ADM run reports its status, iterations, seconds and the relative error
|Tr(L T) - p*| / p* of the T it returns, and the first iteration from which that error stays
below 1e-4 ('settled').

The "old" setting is the AdmmOptions defaults before this benchmark (fixed penalty, step 1,
dense F up to dn = 450), run on the current code: the per-iteration speed-ups of the code itself
apply to both settings.

The seed gives no iteration count for its ADM, only O(1/eps) iterations for eps accuracy
(section 2.4, after He & Yuan 2012), so the table compares against p*, not against the seed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _benchmarks import markdown_table, write_section  # noqa: E402

from colmap_sdr import AdmmOptions, LowRankOptions  # noqa: E402
from colmap_sdr.locations import LocationProblem  # noqa: E402
from colmap_sdr.locations.admm import solve_sdr_admm  # noqa: E402
from colmap_sdr.locations.lowrank import solve_sdr_lowrank  # noqa: E402
from colmap_sdr.locations.synthetic import noisy_directions, random_rigid_graph  # noqa: E402

TARGET = 1e-4  # relative objective error the issue asks for

SETTINGS = {
    "old": dict(adapt_penalty=False, penalty_update_every=10, step_size=1.0, dense_max_dim=450),
    "new": {},
}


def instance(n: int, p: float, seed: int) -> LocationProblem:
    rng = np.random.default_rng(seed)
    edges = random_rigid_graph(n, min(n / 4, 40), 3, rng)
    truth = rng.standard_normal((n, 3))
    directions = noisy_directions(truth, edges, 0.01, p, rng)
    return LocationProblem(edges=edges, directions=directions, num_nodes=n)


class _OutOfTime(Exception):
    """Raised from the callback when a run has used its time budget."""


def run(problem: LocationProblem, pstar: float, options: AdmmOptions, max_seconds: float) -> dict:
    errors: list[float] = []
    last: dict[str, float] = {}
    start = time.perf_counter()

    def callback(iteration: int, info: dict[str, float]) -> None:
        errors.append(abs(info["objective"] - pstar) / pstar)
        last.update(info)
        if time.perf_counter() - start > max_seconds:
            raise _OutOfTime

    try:
        solution = solve_sdr_admm(problem, options, callback=callback)
        status, iterations = solution.status.name, solution.iterations
    except _OutOfTime:
        status, iterations = f"TIME ({max_seconds:.0f} s)", len(errors)
    seconds = time.perf_counter() - start
    above = np.flatnonzero(np.asarray(errors) >= TARGET)
    settled = None if above.size and above[-1] == len(errors) - 1 else int(above[-1] + 2 if above.size else 1)
    return {
        "status": status,
        "iterations": iterations,
        "seconds": seconds,
        "error": errors[-1],
        "settled": settled,
        "pinf": last["primal"],
        "dinf": last["dual"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[12, 50, 100, 200])
    parser.add_argument("--outliers", type=float, nargs="+", default=[0.0, 0.05])
    parser.add_argument("--max-iterations", type=int, default=2500)
    parser.add_argument("--max-seconds", type=float, default=150.0, help="time budget per run")
    parser.add_argument("--seed", type=int, default=2015)
    args = parser.parse_args()
    rows = []
    for n in args.sizes:
        for p in args.outliers:
            problem = instance(n, p, args.seed)
            reference = solve_sdr_lowrank(problem, LowRankOptions())
            if not reference.certified:
                raise RuntimeError(f"n={n}, p={p}: the low-rank reference was not certified")
            pstar = reference.objective
            for name, overrides in SETTINGS.items():
                out = run(problem, pstar, AdmmOptions(max_iterations=args.max_iterations, **overrides),
                          args.max_seconds)
                rows.append([
                    n, problem.num_edges, p, f"{pstar:.6g}",
                    f"{reference.optimality_gap_bound / pstar:.0e}", name, out["status"],
                    out["iterations"], "-" if out["settled"] is None else out["settled"],
                    f"{out['seconds']:.1f}", f"{out['error']:.1e}", f"{out['pinf']:.0e}",
                    f"{out['dinf']:.0e}",
                ])
                print(rows[-1], flush=True)
    header = ["n", "m", "p", "p*", "p* gap bound", "setting", "status", "iterations",
              "settled", "seconds", "rel. error", "pinf", "dinf"]
    new = AdmmOptions()
    body = (
        "One instance per (n, p): `random_rigid_graph(n, min(n/4, 40), 3)`, Gaussian locations, "
        "noise (5.1) with sigma = 0.01 and outlier probability p. p* = the certified low-rank "
        "optimum ('p* gap bound': its proven bound on (objective - optimum) / objective). "
        "'rel. error' = |Tr(L T) - p*| / p* of the returned T; 'settled' = first iteration from "
        "which that error stays below 1e-4 ('-': not within the cap); pinf / dinf = the final "
        f"relative infeasibilities. Tolerance {new.tolerance:g}, cap {args.max_iterations} "
        f"iterations or {args.max_seconds:.0f} s per run ('TIME'), one core, one BLAS thread. 'old' = the defaults before issue 13 item 4 "
        "(fixed penalty, step 1, dense F up to dn = 450) on the current code; 'new' = the "
        f"current defaults (adaptive penalty every {new.penalty_update_every} iterations, step "
        f"{new.step_size}, dense F up to dn = {new.dense_max_dim}). The seed reports no iteration "
        "count for its ADM, only O(1/eps) iterations for accuracy eps (section 2.4).\n\n"
        + markdown_table(header, rows)
    )
    print(markdown_table(header, rows))
    write_section("admm", "ADM convergence (issue 13, item 4)", body)


if __name__ == "__main__":
    main()
