"""Benchmark of the rotation stage (seed section 4.1): speed on a large synthetic graph and
accuracy on the Strecha scenes against ground truth, next to ``pycolmap.run_rotation_averaging``.

Speed: 1000 cameras, 30,000 edges (a ring plus random chords), 1 degree noise on every relative
rotation and 15 % of them replaced by random rotations; the issue's target is under 10 s on two
cores for the iterative EVM.

Accuracy: the view graph of ``data/<scene>/database.db`` (built by
``scripts/build_strecha_database.py``), with one EVM pass, the iterative EVM on the stored poses,
the iterative EVM on poses recovered from E, and pycolmap's rotation averaging (GLOMAP's) on
exactly the same edges and relative poses. Errors are per camera, in degrees, after the best
global rotation.

Run from the repository root, under the shared benchmark lock::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_rotations.py
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, peak_rss_mib, write_section  # noqa: E402

from colmap_sdr.colmap.database import ViewGraphOptions, read_view_graph  # noqa: E402
from colmap_sdr.core.so3 import aligned_rotation_errors_deg, rotation_angles_deg  # noqa: E402
from colmap_sdr.evaluation.datasets import load_strecha_ground_truth  # noqa: E402
from colmap_sdr.motion.rotations import RotationOptions, estimate_rotations  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
STRECHA_ROOT = REPO_ROOT.parent / "shared" / "datasets" / "strecha"
SCENES = ("fountain-P11", "Herz-Jesus-P25")


def synthetic_problem(num_cameras: int, num_edges: int, noise_deg: float, outlier_fraction: float,
                      seed: int = 0):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(num_cameras, random_state=seed).as_matrix()
    ring = np.column_stack([np.arange(num_cameras), (np.arange(num_cameras) + 1) % num_cameras])
    lo, hi = np.minimum(ring[:, 0], ring[:, 1]), np.maximum(ring[:, 0], ring[:, 1])
    keys = set((lo * num_cameras + hi).tolist())
    while len(keys) < num_edges:
        a, b = rng.integers(num_cameras, size=(2, 2 * num_edges))
        keep = a != b
        keys.update((np.minimum(a, b) * num_cameras + np.maximum(a, b))[keep].tolist())
    keys = np.array(sorted(keys))[: num_edges]
    rng.shuffle(keys)
    edges = np.column_stack([keys // num_cameras, keys % num_cameras])
    relative = truth[edges[:, 1]] @ np.swapaxes(truth[edges[:, 0]], 1, 2)
    noise = rng.normal(size=(num_edges, 3)) * np.radians(noise_deg) / np.sqrt(3)
    relative = Rotation.from_rotvec(noise).as_matrix() @ relative
    outliers = rng.random(num_edges) < outlier_fraction
    relative[outliers] = Rotation.random(int(outliers.sum()), random_state=seed + 1).as_matrix()
    return truth, edges, relative, outliers


def speed_section(num_cameras: int, num_edges: int, repeats: int) -> tuple[str, list[list[object]]]:
    truth, edges, relative, outliers = synthetic_problem(num_cameras, num_edges, 1.0, 0.15)
    rows = []
    for label, options in (("one EVM pass", RotationOptions(max_iterations=1)),
                           ("iterative EVM", RotationOptions())):
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            result = estimate_rotations(num_cameras, edges, relative, options)
            times.append(time.perf_counter() - start)
        kept = np.zeros(num_edges, dtype=bool)
        kept[result.inlier_edges] = True
        errors = aligned_rotation_errors_deg(result.rotations[result.kept_nodes], truth[result.kept_nodes])
        rows.append([
            label, f"{np.median(times):.2f}", f"{min(times):.2f}", result.iterations,
            f"{result.kept_nodes.size}/{num_cameras}", f"{kept.sum()}/{num_edges}",
            int(np.count_nonzero(kept & outliers)), int(np.count_nonzero(~kept & ~outliers)),
            f"{errors.mean():.3f}", f"{errors.max():.3f}",
        ])
    image_ids = np.arange(1, num_cameras + 1)
    rng = np.random.default_rng(1)
    directions = rng.normal(size=(num_edges, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    rotations, seconds = pycolmap_rotations(bare_reconstruction(num_cameras), image_ids, edges, relative,
                                            directions, np.full(num_edges, 100))
    nodes = np.flatnonzero(~np.isnan(rotations[:, 0, 0]))
    errors = aligned_rotation_errors_deg(rotations[nodes], truth[nodes])
    rows.append(["pycolmap.run_rotation_averaging (1 run)", f"{seconds:.2f}", f"{seconds:.2f}", "",
                 f"{nodes.size}/{num_cameras}", "", "", "", f"{errors.mean():.3f}", f"{errors.max():.3f}"])
    header = ["method", "median s", "min s", "passes", "cameras", "edges kept",
              "outliers kept", "clean edges removed", "mean err deg", "max err deg"]
    table = markdown_table(header, rows)
    text = (
        f"{num_cameras} cameras, {num_edges} edges, 1 deg noise, "
        f"{int(outliers.sum())} ({100 * outliers.mean():.1f} %) edges replaced by random rotations; "
        f"{repeats} runs each, threads: OMP/OPENBLAS as set in the environment "
        f"({os.environ.get('OMP_NUM_THREADS', 'unset')}). Target: iterative EVM under 10 s.\n\n{table}"
    )
    return text, rows


def reconstruction_from_database(database_path: Path) -> pycolmap.Reconstruction:
    """Cameras, rigs, frames and images of a database, unposed (read from a private copy)."""
    with tempfile.TemporaryDirectory() as folder:
        copy = Path(folder) / "database.db"
        shutil.copyfile(database_path, copy)
        with pycolmap.Database.open(copy) as database:
            cache = pycolmap.DatabaseCache()
            cache.load(database, pycolmap.DatabaseCacheOptions())
    reconstruction = pycolmap.Reconstruction()
    reconstruction.load(cache)
    return reconstruction


def bare_reconstruction(num_cameras: int) -> pycolmap.Reconstruction:
    """``num_cameras`` unposed images (ids 1..n) of one pinhole camera, for the synthetic graph."""
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=1000, height=1000,
                             params=[1000.0, 500.0, 500.0], camera_id=1)
    reconstruction.add_camera_with_trivial_rig(camera)
    for k in range(num_cameras):
        reconstruction.add_image_with_trivial_frame(
            pycolmap.Image(name=f"{k:05d}.jpg", camera_id=1, image_id=k + 1))
    return reconstruction


def pycolmap_rotations(reconstruction: pycolmap.Reconstruction, image_ids: np.ndarray,
                       edges: np.ndarray, relative: np.ndarray, translations: np.ndarray,
                       num_matches: np.ndarray) -> tuple[np.ndarray, float]:
    """``pycolmap.run_rotation_averaging`` on exactly the given edges and relative poses."""
    pose_graph = pycolmap.PoseGraph()
    for e, (i, j) in enumerate(edges):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(relative[e]), translations[e]))
        edge.num_matches = int(num_matches[e])
        pose_graph.add_edge(int(image_ids[i]), int(image_ids[j]), edge)
    options = pycolmap.RotationEstimatorOptions()
    options.random_seed = 0
    start = time.perf_counter()
    if not pycolmap.run_rotation_averaging(options, pose_graph, reconstruction, []):
        raise RuntimeError("pycolmap rotation averaging failed")
    seconds = time.perf_counter() - start
    rotations = np.full((len(image_ids), 3, 3), np.nan)
    for k, image_id in enumerate(image_ids):
        image = reconstruction.image(int(image_id))
        if image.has_pose:
            rotations[k] = image.cam_from_world().rotation.matrix()
    return rotations, seconds


def accuracy_rows(scene: str, min_num_inliers: int) -> list[list[object]]:
    database_path = REPO_ROOT / "data" / scene / "database.db"
    if not database_path.exists():
        raise FileNotFoundError(f"{database_path} is missing: run scripts/build_strecha_database.py")
    ground_truth = load_strecha_ground_truth(STRECHA_ROOT / scene)
    graphs = {
        "stored": read_view_graph(database_path, ViewGraphOptions(min_num_inliers=min_num_inliers)),
        "from E": read_view_graph(database_path, ViewGraphOptions(
            min_num_inliers=min_num_inliers, use_stored_relative_pose=False)),
    }
    graph = graphs["stored"]
    truth = np.array([ground_truth[name][0] for name in graph.image_names])
    true_relative = truth[graph.edges[:, 1]] @ np.swapaxes(truth[graph.edges[:, 0]], 1, 2)
    edge_errors = rotation_angles_deg(graph.relative_rotations, true_relative)
    rows = []

    def add(label: str, rotations: np.ndarray, seconds: float, edges_used: str) -> None:
        nodes = np.flatnonzero(~np.isnan(rotations[:, 0, 0]))
        errors = aligned_rotation_errors_deg(rotations[nodes], truth[nodes])
        rows.append([scene, label, f"{nodes.size}/{graph.num_nodes}", edges_used,
                     f"{errors.mean():.4f}", f"{np.median(errors):.4f}", f"{errors.max():.4f}",
                     f"{1000 * seconds:.1f}"])

    for label, key, options in (
        ("one EVM pass", "stored", RotationOptions(max_iterations=1)),
        ("iterative EVM", "stored", RotationOptions()),
        ("iterative EVM, poses from E", "from E", RotationOptions()),
    ):
        g = graphs[key]
        results = [estimate_rotations(g.num_nodes, g.edges, g.relative_rotations, options)
                   for _ in range(10)]
        result = results[-1]
        add(label, result.rotations, min(r.seconds for r in results),
            f"{result.inlier_edges.size}/{g.num_edges}")
    rotations, seconds = pycolmap_rotations(
        reconstruction_from_database(database_path), graph.image_ids, graph.edges,
        graph.relative_rotations, graph.relative_translations, graph.num_inliers)
    add("pycolmap.run_rotation_averaging", rotations, seconds, f"{graph.num_edges}/{graph.num_edges}")
    rows.append([scene, f"(input: {np.count_nonzero(edge_errors > 5)} edges > 5 deg off, "
                 f"median edge error {np.median(edge_errors):.3f} deg)", "", "", "", "", "", ""])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--num_cameras", type=int, default=1000)
    parser.add_argument("--num_edges", type=int, default=30000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--min_num_inliers", type=int, default=ViewGraphOptions().min_num_inliers)
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()

    speed_text, _ = speed_section(args.num_cameras, args.num_edges, args.repeats)
    rows = []
    for scene in SCENES:
        rows += accuracy_rows(scene, args.min_num_inliers)
    accuracy = markdown_table(
        ["scene", "method", "cameras", "edges used", "mean err deg", "median err deg",
         "max err deg", "best of 10 ms"], rows)
    body = (
        "### Speed (synthetic)\n\n" + speed_text + "\n\n"
        "### Accuracy against ground truth (Strecha)\n\n"
        f"View graphs from `data/<scene>/database.db` (SIFT + exhaustive matching + verification, "
        f"min_num_inliers={args.min_num_inliers}); errors per camera after the best global "
        f"rotation. pycolmap runs on the same edges and relative poses.\n\n" + accuracy +
        f"\n\nPeak RSS {peak_rss_mib():.0f} MiB. Load average at the end "
        f"{' / '.join(f'{v:.1f}' for v in os.getloadavg())} (1 / 5 / 15 min) on this shared "
        "machine: timings move with other jobs' load (under heavier load, best-of-10 times of "
        "the small scenes reached 25 to 485 ms, multi-threaded BLAS on tiny matrices)."
    )
    print(body)
    if not args.no_write:
        write_section("rotations", "Rotations (seed section 4.1)", body)


if __name__ == "__main__":
    main()
