"""The SDR (2.6) over cameras and points (issue 25, item 1, the second route): can one convex
solve over the camera-to-point rays replace "SDR, then global positioning from the points"?

Each observation of a track gives a direction between its camera and its point once the
rotations are known: the world ray ``R_i^T K^-1 x``. Those rays make a graph of directions over
cameras and points, on which (2.6) applies as it does to the pairwise lines. On each set of
``bench_real.py`` (its cached database) this script runs the mapper's rotation stage, joins the
tracks from the correspondence graph (``colmap_sdr.colmap.tracks``, as the mapper's positioning
does), keeps each image's ``--tracks_per_image`` longest, and solves the location problem of
the rays by LS (2.2) and by the certified low-rank SDR. It reports the size, the seconds, the
status and the camera-centre errors after a similarity to the ground truth (before any bundle
adjustment), beside the mapper's own positioning, which is GLOMAP's.

Usage, from the repository root (one timing benchmark at a time)::

    python scripts/bench_ray_sdr.py                          # every set, BENCHMARKS.md
    python scripts/bench_ray_sdr.py --sets dino --no_write
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, write_section  # noqa: E402

SETS = ("templeSparseRing", "fountain-P11", "Herz-Jesus-P25", "kitti-clip_1", "dino")


def ray_problem(name: str, per_image: int):
    """The rays of ``name``'s longest tracks: (edges, directions, number of nodes, camera
    mask of the nodes, true centres of the cameras)."""
    import bench_real
    from colmap_sdr.colmap.model_refinement import load_database_cache
    from colmap_sdr.colmap.tracks import correspondence_tracks, longest_tracks
    from colmap_sdr.pipeline.mapper import view_graph_stage
    from colmap_sdr.pipeline.options import MapperOptions
    from colmap_sdr.pipeline.stages import rotation_stage

    database = bench_real.REPO_ROOT / "data" / name / "database.db"
    options = MapperOptions()
    view_graph = view_graph_stage(database, options)
    rotations = rotation_stage(view_graph, options)
    cache = load_database_cache(database, view_graph.image_ids[view_graph.edges[
        rotations.inlier_edges]], view_graph.image_names)
    tracks = correspondence_tracks(cache)
    node_of = {int(i): k for k, i in enumerate(view_graph.image_ids)}
    selected = longest_tracks(tracks, view_graph.image_ids[rotations.kept_nodes], per_image)
    edges, directions = [], []
    for point, track in enumerate(selected):
        lo, hi = tracks.offsets[track], tracks.offsets[track + 1]
        for image_id, keypoint in zip(tracks.image_ids[lo:hi], tracks.point2D_idx[lo:hi]):
            node = node_of[int(image_id)]
            if not np.isfinite(rotations.rotations[node]).all():
                continue
            image = cache.image(int(image_id))
            xy = cache.camera(image.camera_id).cam_from_img(image.points2D[int(keypoint)].xy)
            ray = rotations.rotations[node].T @ np.array([xy[0], xy[1], 1.0])
            edges.append((node, view_graph.num_nodes + point))
            directions.append(ray / np.linalg.norm(ray))
    used, local = np.unique(np.array(edges), return_inverse=True)
    cameras = used < view_graph.num_nodes
    reference = bench_real.load_ground_truth(bench_real.SETS[name])
    index = {n: k for k, n in enumerate(reference.names)}
    truth = np.asarray(reference.centres)[[index[view_graph.image_names[k]]
                                           for k in used[cameras]]]
    return local.reshape(-1, 2), np.array(directions), used.size, cameras, truth


def centre_errors(centres: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Distances after the similarity of ``centres`` (either sign) to ``truth``."""
    from colmap_sdr.evaluation.alignment import align_similarity

    errors = [np.linalg.norm(align_similarity(c, truth).apply(c) - truth, axis=1)
              for c in (centres, -centres)]
    return min(errors, key=np.median)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=SETS)
    parser.add_argument("--tracks_per_image", type=int, default=20)
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    import pycolmap

    from colmap_sdr.locations import LocationOptions, estimate_locations

    pycolmap.logging.minloglevel = 2
    rows = []
    for name in args.sets:
        edges, directions, num_nodes, cameras, truth = ray_problem(name, args.tracks_per_image)
        for method in ("ls", "sdr"):
            start = time.perf_counter()
            result = estimate_locations(edges, directions, num_nodes,
                                        LocationOptions(method=method))
            seconds = time.perf_counter() - start
            errors = centre_errors(result.locations[cameras], truth)
            rows.append([name, int(cameras.sum()), int((~cameras).sum()), edges.shape[0], method,
                         f"{seconds:.1f}", result.status.name,
                         "-" if result.certified is None else result.certified,
                         f"{np.median(errors):.3g}", f"{errors.max():.3g}"])
            print(rows[-1], flush=True)
    table = markdown_table(["set", "cameras", "points", "rays", "method", "seconds", "status",
                            "certified", "centre err median", "centre err max"], rows)
    body = (
        f"Each image's {args.tracks_per_image} longest tracks of the correspondence graph "
        "(`colmap_sdr.colmap.tracks`), the mapper's rotations, one direction per observation "
        "(its world ray); the location problem (2.2) / (2.6) over cameras and points, default "
        "solver options; camera-centre errors after a similarity to the ground truth, before "
        "any bundle adjustment, in the set's units (Middlebury: an object of about 10 cm; "
        "Strecha, KITTI: metres).\n\n" + table)
    print(body)
    if not args.no_write:
        write_section("ray-sdr", "The SDR over cameras and points (issue 25)", body)


if __name__ == "__main__":
    main()
