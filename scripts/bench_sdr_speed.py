"""One SDR solve, the working tree against an older commit (issue 25, item 3).

The problem of the issue: a random parallel rigid graph (``random_rigid_graph(n, min(n / 4, 50),
6)``: average degree n / 4 as the seed's section 5.1 up to n = 200, 50 above; one node kept at
degree 6), true centres drawn
from a standard normal, directions by the noise model (5.1) with sigma = 0.05 and p = 0,
generator seeded by ``--seed``. Each solve runs ``estimate_locations`` with default options in
a fresh process, the two code versions alternated (A B A B ...), ``--repeats`` times each; the
table gives the best seconds of each, the status, the certificate and the NRMSE.

Usage, from the repository root (one timing benchmark at a time)::

    python scripts/bench_sdr_speed.py --against ccf3ede --sizes 200 1000
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import export_commit, markdown_table, write_section  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent

# Run in the child with the code version first on sys.path; the synthetic helpers moved between
# versions (colmap_sdr.synthetic, then colmap_sdr.locations.synthetic).
SOLVE = """
import json, sys, time
import numpy as np
sys.path.insert(0, sys.argv[1])
from colmap_sdr import estimate_locations, nrmse
try:
    from colmap_sdr.locations.synthetic import noisy_directions, random_rigid_graph
except ImportError:
    from colmap_sdr.synthetic import noisy_directions, random_rigid_graph
n, seed = int(sys.argv[2]), int(sys.argv[3])
rng = np.random.default_rng(seed)
truth = rng.normal(size=(n, 3))
edges = random_rigid_graph(n, min(n / 4, 50), 6, rng)
directions = noisy_directions(truth, edges, 0.05, 0.0, rng)
start = time.perf_counter()
result = estimate_locations(edges, directions)
seconds = time.perf_counter() - start
print(json.dumps({"m": int(len(edges)), "seconds": seconds, "status": result.status.name,
                  "certified": result.certified, "nrmse": nrmse(result.locations, truth)}))
"""


def solve(code: Path, n: int, seed: int) -> dict:
    out = subprocess.run([sys.executable, "-c", SOLVE, str(code), str(n), str(seed)],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--against", default="ccf3ede", help="the older commit")
    parser.add_argument("--sizes", type=int, nargs="+", default=[200, 1000])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True).stdout.strip()
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        sha = export_commit(args.against, Path(folder))
        versions = {f"working tree (HEAD {head})": REPO_ROOT, f"commit {sha}": Path(folder)}
        for n in args.sizes:
            best: dict[str, dict] = {}
            for _ in range(args.repeats):
                for label, code in versions.items():
                    run = solve(code, n, args.seed)
                    print(n, label, run, flush=True)
                    if label not in best or run["seconds"] < best[label]["seconds"]:
                        best[label] = run
            for label, run in best.items():
                rows.append([n, run["m"], label, f"{run['seconds']:.2f}", run["status"],
                             run["certified"], f"{run['nrmse']:.4f}"])
    table = markdown_table(["n", "m", "code", "best seconds", "status", "certified", "NRMSE"],
                           rows)
    body = (f"Best of {args.repeats} alternated solves per version, each in a fresh process; "
            f"random_rigid_graph(n, min(n / 4, 50), 6), sigma = 0.05, p = 0, seed {args.seed}; default "
            "options (the certified low-rank solver).\n\n" + table)
    print(body)
    if not args.no_write:
        write_section("sdr-speed", "One SDR solve against an older commit (issue 25)", body)


if __name__ == "__main__":
    main()
