"""Repeated images on the real sets: how well one pixel shift tells a repeat from a baseline.

For every verified pair of each set's database (``data/<set>/database.db``, built by
``bench_real.py``) with at least ``ViewGraphOptions().min_num_inliers`` inlier matches, the
shift that explains them best and the median distance of the matches from it
(``colmap.duplicates.match_shift``, the spread). The ground truth says which pairs are repeats
(the same centre and rotation: centres within 1e-9 of the set's extent, rotations within
1e-6 deg). The table gives the largest spread of a true repeat, the smallest of a pair with a
baseline, and what the rule (spread at most ``DUPLICATE_MAX_SPREAD_PX``) finds.

Usage::

    python scripts/bench_repeats.py
    python scripts/bench_repeats.py --sets dino --no_write
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import markdown_table, publish  # noqa: E402
from bench_real import REPO_ROOT, SETS, load_ground_truth  # noqa: E402

REAL_SETS = ["templeSparseRing", "fountain-P11", "Herz-Jesus-P25", "kitti-clip_1", "dino"]


def pair_table(name: str) -> list[tuple[float, float, bool]]:
    """(spread px, shift px, true repeat) of every verified pair of set ``name`` with enough
    inliers."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    from colmap_sdr import ViewGraphOptions
    from colmap_sdr.colmap.duplicates import match_shift

    truth = load_ground_truth(SETS[name])
    index = {image: k for k, image in enumerate(truth.names)}
    extent = float(np.ptp(truth.centres, axis=0).max())
    min_inliers = ViewGraphOptions().min_num_inliers
    rows = []
    with pycolmap.Database.open(REPO_ROOT / "data" / name / "database.db") as database:
        images = {image.image_id: image.name for image in database.read_all_images()}
        keypoints = {i: np.asarray(database.read_keypoints(i))[:, :2] for i in images}
        for pair_id, geometry in zip(*database.read_two_view_geometries()):
            matches = np.asarray(geometry.inlier_matches, dtype=np.int64).reshape(-1, 2)
            if matches.shape[0] < min_inliers:
                continue
            a, b = pycolmap.pair_id_to_image_pair(pair_id)
            shift, spread = match_shift(keypoints[a][matches[:, 0]], keypoints[b][matches[:, 1]])
            i, j = index[images[a]], index[images[b]]
            angle = np.degrees(np.linalg.norm(Rotation.from_matrix(
                truth.rotations[i] @ truth.rotations[j].T).as_rotvec()))
            same = (np.linalg.norm(truth.centres[i] - truth.centres[j]) <= 1e-9 * extent
                    and angle <= 1e-6)
            rows.append((spread, shift, bool(same)))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=REAL_SETS, choices=REAL_SETS)
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    args = parser.parse_args()
    from colmap_sdr.colmap.duplicates import DUPLICATE_MAX_SPREAD_PX

    table = []
    for name in args.sets:
        if not (REPO_ROOT / "data" / name / "database.db").is_file():
            print(f"{name}: skipped, no database (run scripts/bench_real.py first)")
            continue
        rows = pair_table(name)
        spreads = np.array([r[0] for r in rows])
        same = np.array([r[2] for r in rows])
        found = spreads <= DUPLICATE_MAX_SPREAD_PX
        table.append([
            name, len(rows), int(same.sum()), int((found & same).sum()), int((found & ~same).sum()),
            f"{spreads[same].max():.2f}" if same.any() else "-",
            f"{spreads[~same].min():.2f}" if (~same).any() else "-",
        ])
        print(table[-1], flush=True)
    body = (
        "A pair is a repeat by the ground truth when its two cameras share centre and rotation; "
        f"the rule calls it one when its spread is at most {DUPLICATE_MAX_SPREAD_PX} px "
        "(`colmap/duplicates.py`). Spreads in pixels.\n\n"
        + markdown_table(["set", "verified pairs", "true repeats", "found repeats",
                          "pairs with a baseline called repeats", "largest spread of a repeat",
                          "smallest spread of a pair with a baseline"], table)
    )
    publish("repeats", "Repeated images: one shift against a baseline (issue 27)", body,
            write=not args.no_write)


if __name__ == "__main__":
    main()
