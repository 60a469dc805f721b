"""Speed of the pairwise line stage (seed section 4.2): S-REAPER (4.4) over many edges.

Target (issue 4): S-REAPER for 10,000 edges with 500 samples each in under 20 s on 2 cores.

Two measurements, both on synthetic data with known truth:

1. the solvers alone on sample sets nu_ij^k near random planes with a share of uniform outlier
   samples: batched IRLS, PCA, and Clarabel on a few edges (its per-edge time, extrapolated);
2. ``estimate_lines`` end to end on a synthetic view graph of the same size (cameras on a
   sphere looking at a point cloud, noisy correspondences with a share of mismatches): samples
   (4.3b), IRLS, diagnostics and orientation, with the angle error against the true lines.

Usage::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_lines.py
    python scripts/bench_lines.py --edges 1000 --no-write    # a quick look
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _benchmarks import markdown_table, peak_rss_mib, write_section
from colmap_sdr.motion.lines import (
    LineOptions,
    estimate_lines,
    pca_planes,
    s_reaper_clarabel,
    s_reaper_irls,
)
from colmap_sdr.core.view_graph import ViewGraph


def plane_samples(
    rng: np.random.Generator, num_edges: int, num_samples: int, outlier_fraction: float, noise: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit samples near one random plane per edge; outliers uniform on the sphere."""
    normals = rng.normal(size=(num_edges, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    x = rng.normal(size=(num_edges, num_samples, 3))
    x -= np.einsum("eki,ei->ek", x, normals)[:, :, None] * normals[:, None, :]
    x += noise * rng.normal(size=x.shape)
    bad = rng.random((num_edges, num_samples)) < outlier_fraction
    x[bad] = rng.normal(size=(int(bad.sum()), 3))
    x /= np.linalg.norm(x, axis=2, keepdims=True)
    offsets = np.arange(num_edges + 1, dtype=np.int64) * num_samples
    return x.reshape(-1, 3), offsets, normals


def angles_deg(a: np.ndarray, b: np.ndarray, *, signed: bool) -> np.ndarray:
    dot = np.sum(a * b, axis=1)
    sine = np.linalg.norm(np.cross(a, b), axis=1)
    return np.degrees(np.arctan2(sine, dot if signed else np.abs(dot)))


def synthetic_view_graph(
    rng: np.random.Generator,
    num_cameras: int,
    num_edges: int,
    num_samples: int,
    outlier_fraction: float,
    noise: float,
) -> tuple[ViewGraph, np.ndarray, np.ndarray]:
    """Cameras on a sphere of radius 4 looking at the unit cube; returns graph, R, centres."""
    centres = rng.normal(size=(num_cameras, 3))
    centres *= 4.0 / np.linalg.norm(centres, axis=1, keepdims=True)
    z = -centres / np.linalg.norm(centres, axis=1, keepdims=True)
    x = np.cross(rng.normal(size=(num_cameras, 3)), z)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    rotations = np.stack([x, np.cross(z, x), z], axis=1)  # rows: cam_from_world
    pairs = set()
    while len(pairs) < num_edges:
        i, j = sorted(rng.choice(num_cameras, 2, replace=False).tolist())
        pairs.add((i, j))
    edges = np.array(sorted(pairs), dtype=np.int64)
    points = rng.uniform(-1, 1, size=(num_edges, num_samples, 3))

    def project(nodes: np.ndarray) -> np.ndarray:
        camera = np.einsum("eij,ekj->eki", rotations[nodes], points - centres[nodes][:, None, :])
        image = camera[..., :2] / camera[..., 2:]
        return image + rng.normal(0, noise, image.shape)

    points1, points2 = project(edges[:, 0]), project(edges[:, 1])
    bad = rng.random((num_edges, num_samples)) < outlier_fraction
    points2[bad] = rng.uniform(-0.3, 0.3, size=(int(bad.sum()), 2))
    relative = np.einsum("eij,ekj->eik", rotations[edges[:, 1]], rotations[edges[:, 0]])
    # cam2_from_cam1 translation t_j - R_ij t_i = R_j (c_i - c_j).
    baselines = centres[edges[:, 0]] - centres[edges[:, 1]]
    translation = np.einsum("eij,ej->ei", rotations[edges[:, 1]], baselines)
    graph = ViewGraph(
        image_ids=np.arange(1, num_cameras + 1, dtype=np.int64),
        image_names=tuple(f"{k:05d}.jpg" for k in range(num_cameras)),
        camera_ids=np.ones(num_cameras, dtype=np.int64),
        calibrations=np.repeat(np.eye(3)[None], num_cameras, axis=0),
        edges=edges,
        relative_rotations=relative,
        relative_translations=translation / np.linalg.norm(translation, axis=1, keepdims=True),
        num_inliers=np.full(num_edges, num_samples, dtype=np.int64),
        points_offsets=np.arange(num_edges + 1, dtype=np.int64) * num_samples,
        points1=points1.reshape(-1, 2),
        points2=points2.reshape(-1, 2),
    )
    return graph, rotations, centres


def timed(function, *args, **kwargs):
    start = time.perf_counter()
    value = function(*args, **kwargs)
    return value, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--edges", type=int, default=10_000)
    parser.add_argument("--samples", type=int, default=500, help="samples (correspondences) per edge")
    parser.add_argument("--outlier-fraction", type=float, default=0.2)
    parser.add_argument("--noise", type=float, default=0.005, help="sample noise (solver runs)")
    parser.add_argument("--pixel-noise", type=float, default=1e-3, help="normalised image noise")
    parser.add_argument("--cameras", type=int, default=1000)
    parser.add_argument("--clarabel-edges", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)

    samples, offsets, truth = plane_samples(
        rng, args.edges, args.samples, args.outlier_fraction, args.noise
    )
    irls, irls_s = timed(s_reaper_irls, samples, offsets)
    pca, pca_s = timed(pca_planes, samples, offsets)
    few = args.clarabel_edges
    clarabel, clarabel_s = timed(s_reaper_clarabel, samples[: offsets[few]], offsets[: few + 1])
    gap = (irls.objectives[:few] - clarabel.objectives) / clarabel.objectives
    irls_err = angles_deg(irls.normals, truth, signed=False)
    pca_err = angles_deg(pca.normals, truth, signed=False)
    clarabel_err = angles_deg(clarabel.normals, truth[:few], signed=False)
    target = "< 20 s"
    rows = [
        [
            "S-REAPER, IRLS (default)", args.edges, f"{irls_s:.2f}",
            f"{np.median(irls.iterations):.0f} / {irls.iterations.max()}",
            f"{np.median(irls_err):.3f}", f"{irls.converged.mean():.4f}",
        ],
        [
            "PCA", args.edges, f"{pca_s:.2f}", "-", f"{np.median(pca_err):.3f}", "1",
        ],
        [
            f"S-REAPER, Clarabel ({few} edges)", few, f"{clarabel_s:.2f} "
            f"(~{clarabel_s / few * args.edges:.0f} s for {args.edges} extrapolated)",
            f"{np.median(clarabel.iterations):.0f} / {clarabel.iterations.max()}",
            f"{np.median(clarabel_err):.3f}", f"{clarabel.converged.mean():.4f}",
        ],
    ]
    solver_table = markdown_table(
        ["solver", "edges", "seconds", "iterations median / max", "median normal error (deg)",
         "converged"],
        rows,
    )

    graph, rotations, centres = synthetic_view_graph(
        rng, args.cameras, args.edges, args.samples, args.outlier_fraction, args.pixel_noise
    )
    end_rows = []
    for solver in ("irls", "pca"):
        result, seconds = timed(estimate_lines, graph, rotations, LineOptions(solver=solver))
        lines = centres[result.edges[:, 0]] - centres[result.edges[:, 1]]
        lines /= np.linalg.norm(lines, axis=1, keepdims=True)
        errors = angles_deg(result.directions, lines, signed=True)
        end_rows.append(
            [
                solver, args.edges, f"{seconds:.2f}",
                f"{np.median(result.iterations):.0f} / {result.iterations.max()}",
                f"{np.median(errors):.3f}",
                f"{np.mean(errors > 22.5) * 100:.2f}",
                f"{np.mean(errors[~result.degenerate] > 22.5) * 100:.2f}",
                int(result.degenerate.sum()), result.status.value,
            ]
        )
    end_table = markdown_table(
        ["estimate_lines solver", "edges", "seconds", "iterations median / max",
         "median signed error (deg)",
         "% errors > pi/8", "% > pi/8, non-degenerate", "degenerate", "status"],
        end_rows,
    )

    body = (
        f"Target: S-REAPER for 10,000 edges x 500 samples in {target}. "
        f"Measured: **{irls_s:.2f} s** for {args.edges} edges x {args.samples} samples "
        f"(IRLS, {args.outlier_fraction:.0%} outlier samples, sample noise {args.noise}).\n\n"
        "Solvers on sample sets alone (normal error against the true plane):\n\n"
        f"{solver_table}\n\n"
        f"IRLS objective (4.4a) relative to Clarabel's optimum on the first {few} edges: "
        f"max {gap.max():.1e}, min {gap.min():.1e}.\n\n"
        f"`estimate_lines` end to end on a synthetic view graph ({args.cameras} cameras, "
        f"{args.edges} edges x {args.samples} correspondences, {args.outlier_fraction:.0%} "
        f"mismatched, image noise {args.pixel_noise} normalised; true rotations), error of the "
        "oriented direction against the true c_i - c_j:\n\n"
        f"{end_table}\n\n"
        f"Peak memory {peak_rss_mib():.0f} MiB."
    )
    print(body)
    if not args.no_write:
        write_section("lines-speed", "Pairwise lines: S-REAPER speed (issue 4)", body)


if __name__ == "__main__":
    main()
