"""The seed's Figure 6 on real data: pairwise line errors, robust versus simple estimator.

Robust: the iterative EVM of section 4.1 (``estimate_rotations``), then S-REAPER (4.4) on the
samples (4.3b) of its inlier edges (``estimate_lines``, IRLS). Simple: one EVM pass, then PCA of
the same samples. The error of a line is its angle to the ground-truth line through the two
camera centres, in [0, pi/2] (lines are unsigned, as in the seed), after the best global
rotation between the method's rotations and the ground truth. The seed reports 3.7 % (robust)
against 11.5 % (simple) of lines with errors above pi/8 on Notre Dame.

Two conditions per scene:

- ``as matched``: the view graph of ``data/<scene>/database.db`` as built by
  ``scripts/build_strecha_database.py`` (SIFT, exhaustive matching, verification);
- ``perturbed``: the same graph with a share of relative rotations replaced by random rotations
  and a share of each edge's correspondences re-paired at random within the edge (mismatches
  with real image-point statistics): a synthetic stress test, not data the seed used. The small
  Strecha sets are clean; this shows how the two estimators part when outliers are present.

Rotation errors (per camera, after the best global rotation) are given next to
``pycolmap.run_rotation_averaging`` on the same edges and relative poses.

Usage (from the repository root)::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_figure6.py
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, peak_rss_mib, write_section  # noqa: E402
from bench_rotations import pycolmap_rotations, reconstruction_from_database  # noqa: E402

from colmap_sdr.colmap.database import ViewGraphOptions, read_view_graph  # noqa: E402
from colmap_sdr.core.so3 import aligned_rotation_errors_deg, project_to_so3  # noqa: E402
from colmap_sdr.core.view_graph import ViewGraph  # noqa: E402
from colmap_sdr.evaluation.datasets import load_strecha_ground_truth  # noqa: E402
from colmap_sdr.motion.lines import LineOptions, estimate_lines  # noqa: E402
from colmap_sdr.motion.rotations import RotationOptions, estimate_rotations  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
STRECHA_ROOT = REPO_ROOT.parent / "shared" / "datasets" / "strecha"
SCENES = ("fountain-P11", "Herz-Jesus-P25")
FIGURE = REPO_ROOT / "docs" / "figure6.png"
PI_OVER_8_DEG = 22.5
# The two estimators of the seed's Figure 6, the ones the histograms show.
SEED_METHODS = ("robust (iterative EVM + S-REAPER)", "simple (one EVM pass + PCA)")


def perturb(
    graph: ViewGraph, rng: np.random.Generator, rotation_fraction: float, mismatch_fraction: float
) -> tuple[ViewGraph, np.ndarray]:
    """Random relative rotations on some edges and re-paired points on every edge."""
    bad_edges = rng.random(graph.num_edges) < rotation_fraction
    relative = graph.relative_rotations.copy()
    relative[bad_edges] = Rotation.random(int(bad_edges.sum()), random_state=rng).as_matrix()
    points2 = graph.points2.copy()
    for e in range(graph.num_edges):
        lo, hi = graph.points_offsets[e], graph.points_offsets[e + 1]
        rows = lo + np.flatnonzero(rng.random(hi - lo) < mismatch_fraction)
        # Pair each chosen point of image i with the image-j point of a random match of the edge.
        points2[rows] = graph.points2[rng.integers(lo, hi, size=rows.size)]
    return dataclasses.replace(graph, relative_rotations=relative, points2=points2), bad_edges


def global_alignment(estimated: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """W with truth_k ~ estimated_k W (cam_from_world stacks): world_est = W world_true."""
    return project_to_so3(np.einsum("nji,njk->ik", estimated, truth)[None])[0]


def line_errors_deg(
    result, rotations: np.ndarray, truth: np.ndarray, centres: np.ndarray
) -> np.ndarray:
    """Unsigned angle between each estimated line and the true line, in degrees."""
    nodes = np.unique(result.edges)
    directions = result.directions @ global_alignment(rotations[nodes], truth[nodes])
    lines = centres[result.edges[:, 0]] - centres[result.edges[:, 1]]
    sine = np.linalg.norm(np.cross(directions, lines), axis=1)
    cosine = np.abs(np.sum(directions * lines, axis=1))
    return np.degrees(np.arctan2(sine, cosine))


def run_condition(graph: ViewGraph, truth: np.ndarray, centres: np.ndarray, reconstruction) -> dict:
    methods = {
        "robust (iterative EVM + S-REAPER)": (RotationOptions(), LineOptions(solver="irls")),
        "simple (one EVM pass + PCA)": (RotationOptions(max_iterations=1), LineOptions(solver="pca")),
        # Not in the seed's figure: separates what S-REAPER adds from what the rotations add.
        "iterative EVM + PCA": (RotationOptions(), LineOptions(solver="pca")),
    }
    out = {}
    for label, (rotation_options, line_options) in methods.items():
        rotations = estimate_rotations(
            graph.num_nodes, graph.edges, graph.relative_rotations, rotation_options
        )
        lines = estimate_lines(
            graph, rotations.rotations, line_options, edge_indices=rotations.inlier_edges
        )
        kept = rotations.kept_nodes
        out[label] = {
            "line_errors": line_errors_deg(lines, rotations.rotations, truth, centres),
            "degenerate": lines.degenerate,
            "rotation_errors": aligned_rotation_errors_deg(rotations.rotations[kept], truth[kept]),
            "cameras": kept.size,
            "seconds": rotations.seconds + lines.seconds,
        }
    pycolmap_r, seconds = pycolmap_rotations(
        reconstruction, graph.image_ids, graph.edges, graph.relative_rotations,
        graph.relative_translations, graph.num_inliers,
    )
    posed = np.flatnonzero(~np.isnan(pycolmap_r[:, 0, 0]))
    out["pycolmap.run_rotation_averaging"] = {
        "rotation_errors": aligned_rotation_errors_deg(pycolmap_r[posed], truth[posed]),
        "cameras": posed.size,
        "seconds": seconds,
    }
    return out


def plot(results: dict, path: Path) -> None:
    conditions = list(next(iter(results.values())).keys())
    shape = (len(conditions), len(results))
    fig, axes = plt.subplots(*shape, figsize=(6 * shape[1], 3.6 * shape[0]), squeeze=False)
    for col, (scene, per_condition) in enumerate(results.items()):
        for row, condition in enumerate(conditions):
            ax = axes[row, col]
            methods = {k: v for k, v in per_condition[condition].items() if k in SEED_METHODS}
            # As matched, every error is a fraction of a degree: zoom in; else the seed's [0, pi/8].
            largest = max(np.percentile(v["line_errors"], 99) for v in methods.values())
            upper = PI_OVER_8_DEG if largest > 2.0 else max(0.25, 1.2 * largest)
            bins = np.linspace(0.0, upper, 41)
            for (label, value), color in zip(methods.items(), ("tab:blue", "tab:orange")):
                errors = value["line_errors"]
                above = 100 * np.mean(errors > PI_OVER_8_DEG)
                ax.hist(np.clip(errors, 0, upper), bins=bins, alpha=0.6, color=color,
                        label=f"{label}: {above:.1f} % > pi/8")
            ax.set_title(f"{scene}, {condition}")
            clipped = " (clipped at pi/8)" if upper == PI_OVER_8_DEG else ""
            ax.set_xlabel("line angle error (deg)" + clipped)
            ax.set_ylabel("lines")
            ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--min_num_inliers", type=int, default=ViewGraphOptions().min_num_inliers)
    parser.add_argument("--rotation_outlier_fraction", type=float, default=0.15)
    parser.add_argument("--mismatch_fraction", type=float, default=0.25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)

    results, rows = {}, []
    for scene in SCENES:
        database_path = REPO_ROOT / "data" / scene / "database.db"
        if not database_path.exists():
            raise FileNotFoundError(
                f"{database_path} is missing: run scripts/build_strecha_database.py"
            )
        graph = read_view_graph(database_path, ViewGraphOptions(min_num_inliers=args.min_num_inliers))
        ground_truth = load_strecha_ground_truth(STRECHA_ROOT / scene)
        truth = np.stack([ground_truth[name][0] for name in graph.image_names])
        centres = np.stack([-r.T @ t for r, t in (ground_truth[name] for name in graph.image_names)])
        perturbed, bad_edges = perturb(
            graph, rng, args.rotation_outlier_fraction, args.mismatch_fraction
        )
        results[scene] = {}
        for condition, g in (("as matched", graph), ("perturbed", perturbed)):
            per_method = run_condition(g, truth, centres, reconstruction_from_database(database_path))
            results[scene][condition] = per_method
            for label, value in per_method.items():
                rot = value["rotation_errors"]
                row = [scene, condition, label, f"{value['cameras']}/{graph.num_nodes}",
                       f"{np.median(rot):.3f} / {rot.max():.3f}"]
                if "line_errors" in value:
                    errors, degenerate = value["line_errors"], value["degenerate"]
                    row += [errors.size, f"{np.median(errors):.3f}", f"{errors.mean():.3f}",
                            f"{100 * np.mean(errors > PI_OVER_8_DEG):.1f}",
                            f"{100 * np.mean(errors[~degenerate] > PI_OVER_8_DEG):.1f}"
                            if (~degenerate).any() else "-",
                            int(degenerate.sum())]
                else:
                    row += ["-"] * 6
                rows.append(row + [f"{value['seconds']:.3f}"])
        perturbation = (f"{int(bad_edges.sum())}/{graph.num_edges} random relative rotations, "
                        f"{args.mismatch_fraction:.0%} of matches re-paired")
        rows.append([scene, "perturbed input", perturbation] + [""] * 9)
    plot(results, FIGURE)
    table = markdown_table(
        ["scene", "condition", "method", "cameras", "rotation err deg median / max", "lines",
         "line err deg median", "mean", "% > pi/8", "% > pi/8 non-degenerate", "degenerate", "seconds"],
        rows,
    )
    body = (
        "Line angle errors against the ground-truth lines (Strecha `gt_dense_cameras`), robust "
        "(iterative EVM + S-REAPER) vs simple (one EVM pass + PCA), as the seed's Figure 6; the "
        "seed reports 3.7 % vs 11.5 % above pi/8 on Notre Dame. Each method is scored on the lines "
        "it outputs (the robust one drops the edges its rotation stage rejects). pycolmap's "
        "rotation averaging runs on the same edges and relative poses. `perturbed` is a synthetic "
        f"stress test on the same graphs (seed {args.seed}), not data the seed used.\n\n"
        f"{table}\n\n![Figure 6 histograms](docs/{FIGURE.name})\n\n"
        f"Histograms: [docs/{FIGURE.name}](docs/{FIGURE.name}). Peak memory {peak_rss_mib():.0f} MiB."
    )
    print(body)
    if not args.no_write:
        write_section("figure6", "Figure 6: pairwise line errors on real data (issue 4)", body)


if __name__ == "__main__":
    main()
