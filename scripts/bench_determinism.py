"""Same input, same output: how far two runs of our mapper on one database agree.

Each run is a fresh process (``run_mapper`` on ``data/<set>/database.db``, default options but
``num_threads`` and no point colours); two runs per set and thread count, compared camera by
camera: the largest difference of a camera centre (absolute, and relative to the model's
extent: the largest distance of a centre from their mean) and of a camera parameter (pixels).
The route says how the centres were found: "sdr" (the SDR's centres refined by bundle
adjustment), "points" (solved from the points by GLOMAP's global positioning, from a random
start), "sdr, repositioned" (solved from the points, starting from the SDR's centres).

Usage::

    python scripts/bench_determinism.py                       # the five real sets, 1 and -1
    python scripts/bench_determinism.py --sets fountain-P11 --threads 1 --no_write
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import command_line, machine_description, markdown_table, write_section  # noqa: E402
from bench_real import SETS  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SETS = ("templeSparseRing", "fountain-P11", "Herz-Jesus-P25", "kitti-clip_1", "dino")

# One run in a fresh process: the poses, the cameras and how the main model was located.
RUN = """
import pickle, sys
import numpy as np
from colmap_sdr.pipeline.mapper import run_mapper
result = run_mapper(sys.argv[1], sys.argv[2],
                    {"num_threads": int(sys.argv[4]), "refinement": {"extract_colors": False}})
model = result.reconstructions[0]
report = result.report.models[0]
pickle.dump({
    "centres": {i.name: i.projection_center() for i in model.images.values() if i.has_pose},
    "cameras": {c: np.array(model.cameras[c].params) for c in model.cameras},
    "route": report.location_method + (", repositioned" if report.repositioned
                                       and report.location_method != "points" else ""),
}, open(sys.argv[3], "wb"))
"""


def run_once(database: Path, images: Path, threads: int, out: Path) -> dict:
    """One mapper run in a fresh process; what :data:`RUN` saved."""
    subprocess.run([sys.executable, "-c", RUN, str(database), str(images), str(out), str(threads)],
                   check=True, capture_output=True, env={**os.environ, "PYTHONPATH": str(REPO_ROOT)})
    return pickle.loads(out.read_bytes())


def compare(first: dict, second: dict) -> tuple[float, float, float, bool]:
    """Largest centre difference (absolute, relative to the extent), largest camera-parameter
    difference, and whether the two runs are bit-identical."""
    names = sorted(first["centres"])
    if names != sorted(second["centres"]) or first["cameras"].keys() != second["cameras"].keys():
        return float("inf"), float("inf"), float("inf"), False
    a = np.array([first["centres"][n] for n in names])
    b = np.array([second["centres"][n] for n in names])
    extent = float(np.linalg.norm(a - a.mean(axis=0), axis=1).max())
    centre = float(np.abs(a - b).max())
    camera = max(float(np.abs(first["cameras"][c] - second["cameras"][c]).max())
                 for c in first["cameras"])
    return centre, centre / extent, camera, centre == 0.0 and camera == 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=list(DEFAULT_SETS), choices=sorted(SETS))
    parser.add_argument("--threads", nargs="+", type=int, default=[1, -1])
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for name in args.sets:
            database = REPO_ROOT / "data" / name / "database.db"
            if not database.is_file():
                print(f"{name}: no {database}; build it with scripts/bench_real.py first")
                continue
            for threads in args.threads:
                runs = [run_once(database, SETS[name].images, threads,
                                 Path(scratch) / f"{name}-{threads}-{k}.pkl") for k in range(2)]
                centre, relative, camera, identical = compare(*runs)
                rows.append([name, runs[0]["route"], threads, f"{centre:.3g}", f"{relative:.3g}",
                             f"{camera:.3g}", "yes" if identical else "no"])
                print(rows[-1], flush=True)
    table = markdown_table(["set", "route", "num_threads", "centre diff max", "relative to extent",
                            "camera param diff max px", "bit-identical"], rows)
    print(table)
    if not args.no_write:
        write_section("determinism", "Same input, same output: two runs of our mapper", "\n".join([
            f"Command: `{command_line()}`  ",
            f"Machine: {machine_description()}  ",
            f"Date: {__import__('datetime').date.today().isoformat()}",
            "",
            "Two runs of `run_mapper` per set and thread count, each in a fresh process on the "
            "same database (default options, random_seed 0, no point colours), compared camera "
            "by camera. The route is how the main model's centres were found (module docstring "
            "of the script). Bundle adjustment with one thread is deterministic; GLOMAP's global "
            "positioning, which solves the centres from the points, runs on every core whatever "
            "num_threads (pycolmap 4.2.1 does not expose its thread count), so a model located "
            "from the points differs between runs at round-off, which the rounds after it can "
            "amplify.",
            "",
            table,
        ]))


if __name__ == "__main__":
    main()
