"""Rotations on real view graphs (issue 12): our rotation stage against pycolmap's (GLOMAP's).

For each scene, the view graph of ``data/<scene>/database.db`` is read with
``colmap_sdr.colmap.database.read_view_graph`` (default ``ViewGraphOptions``, as the mapper
reads it) and given to

* ``one EVM pass``: the seed's reference [3], no outlier removal, no refinement;
* ``old rule``: the iterative EVM with the MEAN_STD rule and no refinement (the default before
  issue 12);
* ``ROBUST passes``: the new outlier rule, no refinement;
* ``new default``: the ROBUST passes and the Geman-McClure IRLS (``RotationOptions()``);
* ``pycolmap.run_rotation_averaging``: GLOMAP's rotation averaging with its default options
  (random_seed 0) on exactly the same edges and relative poses, weighted by nothing (its
  default), the unposed images of the database's cameras.

Our methods run through ``colmap_sdr.pipeline.stages.rotation_stage`` (every connected part of
at least min_num_images images). Errors are per camera with a rotation, in degrees, after the
best global rotation to the ground truth (``aligned_rotation_errors_deg``). "edges kept" are our
inlier edges (what the lines stage reads) and, for pycolmap, the pairs it leaves valid.

Ground truth: Middlebury ``*_par.txt`` (dino, templeSparseRing), Strecha ``gt_dense_cameras``
(fountain-P11, Herz-Jesus-P25; databases from ``scripts/build_strecha_database.py``). A scene
whose database is missing is skipped with a note.

Usage, from the repository root (under the shared benchmark lock)::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_rotations_real.py
    python scripts/bench_rotations_real.py --scenes dino --no_write
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, write_section  # noqa: E402
from bench_rotations import reconstruction_from_database  # noqa: E402

from colmap_sdr.colmap.database import ViewGraphOptions, read_view_graph  # noqa: E402
from colmap_sdr.core.graph import connected_components  # noqa: E402
from colmap_sdr.core.so3 import aligned_rotation_errors_deg, rotation_angles_deg  # noqa: E402
from colmap_sdr.evaluation.datasets import (  # noqa: E402
    load_middlebury_ground_truth,
    load_strecha_ground_truth,
)
from colmap_sdr.motion.evm import eigenvector_method  # noqa: E402
from colmap_sdr.motion.rotations import (  # noqa: E402
    RotationOptions,
    RotationRefineOptions,
)
from colmap_sdr.pipeline.options import MapperOptions  # noqa: E402
from colmap_sdr.pipeline.stages import rotation_stage  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DATASETS = REPO_ROOT.parent / "shared" / "datasets"
SCENES = {
    "dino": ("middlebury", DATASETS / "middlebury" / "dino" / "dino_par.txt"),
    "templeSparseRing": ("middlebury",
                         DATASETS / "middlebury" / "templeSparseRing" / "templeSR_par.txt"),
    "fountain-P11": ("strecha", DATASETS / "strecha" / "fountain-P11"),
    "Herz-Jesus-P25": ("strecha", DATASETS / "strecha" / "Herz-Jesus-P25"),
}
NO_REFINE = RotationRefineOptions(enabled=False)
METHODS = {
    "one EVM pass": RotationOptions(max_iterations=1, refine=NO_REFINE),
    "old rule (MEAN_STD, no refinement)": RotationOptions(outlier_rule="mean_std",
                                                          refine=NO_REFINE),
    "ROBUST passes, no refinement": RotationOptions(refine=NO_REFINE),
    "new default (ROBUST + IRLS)": RotationOptions(),
}
HEADER = ["scene", "method", "images", "edges", "edges kept", "cameras", "median err deg",
          "mean err deg", "max err deg", "time s", "status"]


def ground_truth(scene: str) -> dict:
    kind, path = SCENES[scene]
    return load_middlebury_ground_truth(path) if kind == "middlebury" else load_strecha_ground_truth(path)


def pycolmap_rotations(database_path: Path, graph) -> tuple[np.ndarray, int, float]:
    """``pycolmap.run_rotation_averaging`` on the view graph's edges: rotations, valid pairs, s."""
    reconstruction = reconstruction_from_database(database_path)
    pose_graph = pycolmap.PoseGraph()
    for e, (i, j) in enumerate(graph.edges):
        edge = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(
            pycolmap.Rotation3d(graph.relative_rotations[e]), graph.relative_translations[e]))
        edge.num_matches = int(graph.num_inliers[e])
        pose_graph.add_edge(int(graph.image_ids[i]), int(graph.image_ids[j]), edge)
    options = pycolmap.RotationEstimatorOptions()
    options.random_seed = 0
    start = time.perf_counter()
    if not pycolmap.run_rotation_averaging(options, pose_graph, reconstruction, []):
        raise RuntimeError("pycolmap rotation averaging failed")
    seconds = time.perf_counter() - start
    rotations = np.full((graph.num_nodes, 3, 3), np.nan)
    for k, image_id in enumerate(graph.image_ids):
        image = reconstruction.image(int(image_id))
        if image.has_pose:
            rotations[k] = image.cam_from_world().rotation.matrix()
    valid = sum(1 for i, j in zip(*graph.image_ids[graph.edges].T)
                if pose_graph.has_edge(int(i), int(j)) and pose_graph.get_edge(int(i), int(j)).valid)
    return rotations, valid, seconds


def scene_rows(scene: str) -> tuple[list[list[object]], str]:
    database_path = REPO_ROOT / "data" / scene / "database.db"
    if not database_path.exists():
        return [], f"{scene}: no {database_path.relative_to(REPO_ROOT)}, skipped"
    graph = read_view_graph(database_path, ViewGraphOptions())
    poses = ground_truth(scene)
    truth = np.array([poses[name][0] for name in graph.image_names])
    true_relative = truth[graph.edges[:, 1]] @ np.swapaxes(truth[graph.edges[:, 0]], 1, 2)
    edge_errors = rotation_angles_deg(graph.relative_rotations, true_relative)
    rows = []

    def add(method: str, rotations: np.ndarray, kept: int, seconds: float, status: str) -> None:
        nodes = np.flatnonzero(~np.isnan(rotations[:, 0, 0]))
        errors = aligned_rotation_errors_deg(rotations[nodes], truth[nodes])
        rows.append([scene, method, graph.num_nodes, graph.num_edges, kept,
                     nodes.size, f"{np.median(errors):.2f}", f"{errors.mean():.2f}",
                     f"{errors.max():.2f}", f"{seconds:.2f}", status])
        print(" | ".join(str(c) for c in rows[-1]), flush=True)

    for method, rotation_options in METHODS.items():
        options = MapperOptions(rotations=rotation_options)
        start = time.perf_counter()
        stage = rotation_stage(graph, options)
        seconds = time.perf_counter() - start
        add(method, stage.rotations, int(stage.inlier_edges.size), seconds,
            f"{stage.status.name} ({stage.stop_reason.name})")
    rotations, valid, seconds = pycolmap_rotations(database_path, graph)
    add("pycolmap.run_rotation_averaging", rotations, valid, seconds, "")
    note = (f"{scene}: relative rotations against the ground truth: median "
            f"{np.median(edge_errors):.2f} deg, {100 * np.mean(edge_errors > 5):.1f} % > 5 deg, "
            f"{100 * np.mean(edge_errors > 30):.1f} % > 30 deg. {oracle_note(graph, edge_errors, truth)}")
    return rows, note


def oracle_note(graph, edge_errors: np.ndarray, truth: np.ndarray) -> str:
    """What perfect outlier knowledge would give: the graph of the edges within 5 and 10 degrees
    of the ground truth, and one EVM pass on the 10-degree one when it is connected."""
    parts = []
    for cut in (5.0, 10.0):
        good = edge_errors < cut
        count, _ = connected_components(graph.num_nodes, graph.edges[good])
        parts.append(f"edges within {cut:g} deg of the truth: {good.sum()}, {count} component(s)")
    if count == 1:
        rotations, _ = eigenvector_method(graph.num_nodes, graph.edges[good],
                                          graph.relative_rotations[good])
        errors = aligned_rotation_errors_deg(rotations, truth)
        parts.append(f"one EVM pass on those (oracle): median / mean / max {np.median(errors):.2f}"
                     f" / {errors.mean():.2f} / {errors.max():.2f} deg")
    return "; ".join(parts)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    # pycolmap's glog lines go to stderr; our stages log warnings only.
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    rows, notes = [], []
    for scene in args.scenes:
        scene_table, note = scene_rows(scene)
        rows += scene_table
        notes.append(note)
    body = (
        "View graphs of `data/<scene>/database.db` read as the mapper reads them (default "
        "`ViewGraphOptions`); our methods through `rotation_stage`, pycolmap's "
        "`run_rotation_averaging` (GLOMAP, default options, random_seed 0) on the same edges and "
        "relative poses. Errors per camera with a rotation, after the best global rotation to "
        "the ground truth. \"edges kept\": our inlier edges (what the lines stage reads), or the "
        "pairs pycolmap leaves valid. Time: wall clock of one run, threads as set in the "
        f"environment (OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}), load "
        f"average at the end {' / '.join(f'{v:.1f}' for v in os.getloadavg())}.\n\n"
        + markdown_table(HEADER, rows) + "\n\n" + "\n".join(f"- {n}" for n in notes)
    )
    print(body)
    if not args.no_write:
        write_section("rotations-real", "Rotations on real view graphs (issue 12)", body)


if __name__ == "__main__":
    main()
