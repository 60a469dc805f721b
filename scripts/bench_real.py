"""Our mapper, GLOMAP and COLMAP's incremental mapper on the real collections and a synthetic
set (issues 12 and 25).

One database per set is built once and cached in ``data/<set>/database.db`` (``data/`` is
git-ignored): SIFT, two-view verification with relative poses, random_seed 0, exhaustive matching
except ``kitti-clip_1`` (sequential, overlap 10). Known intrinsics are one shared PINHOLE camera
(Strecha ``images/K.txt``, the Middlebury ``*_par.txt`` K checked equal for all images, KITTI's
``calib.txt`` P0); ``templeSparseRing-noK`` has COLMAP's default camera (SIMPLE_RADIAL, one per
image, no parameters). The Strecha databases are ``scripts/build_strecha_database.py``'s.
``synthetic-60`` is built here: ``pycolmap.synthesize_dataset`` (60 frames, 2500 points, 30 %
outlier matches, relative poses), 0.7 px keypoint noise, its truth in ``data/synthetic-60/truth``.

Each mapper -- ``colmap_sdr.pipeline.mapper.run_mapper`` + ``write_models`` (=
``colmap_sdr.global_mapping``), ``pycolmap.global_mapping`` (GLOMAP) and
``pycolmap.incremental_mapping`` -- runs in a child process on its own snapshot of the database in
a temporary folder, with default options, random_seed 0 and the same number of threads; only the
mapper call (models written included) is timed. Ours and GLOMAP run ``--repeats`` times each,
alternated, and keep their best time; GLOMAP's seconds per stage are read from its own log. A
mapper that raises or crashes becomes a row "failed: ...".

Measured per run: registered images (largest model / all models / images of the set), number of
models, median and max camera-centre error and median rotation error after the least-squares
similarity of the largest model's registered centres to the ground truth
(``colmap_sdr.evaluation.evaluate.evaluate_reconstruction``), and the mapper's wall time. KITTI's
ground truth is ``poses.txt`` (camera-to-world [R | C] per frame); Middlebury's the *_par.txt
cameras, Strecha's the gt_dense_cameras.

Usage, from the repository root (under the shared benchmark lock)::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_real.py    # everything, BENCHMARKS.md
    python scripts/bench_real.py --sets templeSparseRing dino --mappers ours glomap --no_write
    python scripts/bench_real.py --rebuild --sets kitti-clip_1    # rebuild that database
    python scripts/bench_real.py --commit 87cf21b                 # colmap_sdr of a commit

The BENCHMARKS.md section "Real collections (issue 12)" is rewritten after every set with the
sets of this invocation (so an interrupted run keeps the sets it finished, and ``--sets`` replaces
the whole table).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import export_commit, markdown_table, write_section  # noqa: E402
from _mapper_runs import code_version, one_line, run_mapper_on_copy  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DATASETS = REPO_ROOT.parent / "shared" / "datasets"
MAPPERS = ("ours", "glomap", "incremental")
MAPPER_LABELS = {"ours": "colmap-sdr", "glomap": "pycolmap.global_mapping (GLOMAP)",
                 "incremental": "pycolmap.incremental_mapping"}


@dataclass(frozen=True)
class SetSpec:
    """One benchmark set: where its images and ground truth are and how its database is built."""

    name: str
    folder: Path  # dataset folder; the set is skipped when it is missing
    images: Path
    kind: str  # "strecha", "middlebury", "middlebury-noK", "kitti" or "synthetic"


SETS = {s.name: s for s in (
    SetSpec("templeSparseRing", DATASETS / "middlebury/templeSparseRing",
            DATASETS / "middlebury/templeSparseRing", "middlebury"),
    SetSpec("templeSparseRing-noK", DATASETS / "middlebury/templeSparseRing",
            DATASETS / "middlebury/templeSparseRing", "middlebury-noK"),
    SetSpec("fountain-P11", DATASETS / "strecha/fountain-P11",
            DATASETS / "strecha/fountain-P11/images", "strecha"),
    SetSpec("Herz-Jesus-P25", DATASETS / "strecha/Herz-Jesus-P25",
            DATASETS / "strecha/Herz-Jesus-P25/images", "strecha"),
    SetSpec("kitti-clip_1", DATASETS / "kitti/clip_1", DATASETS / "kitti/clip_1/image_l", "kitti"),
    SetSpec("dino", DATASETS / "middlebury/dino", DATASETS / "middlebury/dino", "middlebury"),
    # Built here (no dataset folder): pycolmap.synthesize_dataset, no images.
    SetSpec("synthetic-60", REPO_ROOT / "data", REPO_ROOT / "data/synthetic-60/images",
            "synthetic"),
)}


def middlebury_pinhole(folder: Path) -> str:
    """PINHOLE ``fx,fy,cx,cy`` of the one ``*_par.txt`` K of a Middlebury set.

    Raises
    ------
    ValueError
        The images do not share one K, or K has skew.
    """
    (par,) = sorted(folder.glob("*_par.txt"))
    ks = {tuple(line.split()[1:10]) for line in par.read_text().splitlines()[1:] if line.strip()}
    if len(ks) != 1:
        raise ValueError(f"{par} holds {len(ks)} different K; one shared camera is needed")
    k = np.array(ks.pop(), dtype=np.float64).reshape(3, 3)
    if k[0, 1] != 0:
        raise ValueError(f"{par}: K has skew {k[0, 1]}, which PINHOLE cannot hold")
    return ",".join(f"{v:.10g}" for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2]))


def kitti_pinhole(folder: Path) -> str:
    """PINHOLE ``fx,fy,cx,cy`` of the left camera from the first line (P0) of ``calib.txt``."""
    p0 = np.array((folder / "calib.txt").read_text().split("\n")[0].split()[-12:], dtype=np.float64)
    return ",".join(f"{v:.10g}" for v in (p0[0], p0[5], p0[2], p0[6]))


def build_database(spec: SetSpec, output: Path, threads: int) -> None:
    """Build the database of ``spec`` into ``output`` (via a temporary folder, renamed when done).

    Parameters
    ----------
    spec : SetSpec
    output : Path
        ``data/<set>/database.db``.
    threads : int
        Extraction and matching threads.
    """
    from colmap_sdr.colmap.features import ExtractionOptions, MatchingOptions
    from colmap_sdr.colmap.features import build_database as build

    building = output.parent / ".building"
    shutil.rmtree(building, ignore_errors=True)
    building.mkdir(parents=True)
    partial = building / "database.db"
    if spec.kind == "synthetic":
        synthesize_set(partial, output.parent)
    elif spec.kind == "strecha":
        from build_strecha_database import build_database as build_strecha
        build_strecha(spec.folder, partial)
    else:
        camera = {"camera_model": "PINHOLE", "single_camera": True}
        if spec.kind == "middlebury":
            camera["camera_params"] = middlebury_pinhole(spec.folder)
        elif spec.kind == "kitti":
            camera["camera_params"] = kitti_pinhole(spec.folder)
        else:  # unknown intrinsics: COLMAP's defaults
            camera = {}
        matcher = "sequential" if spec.kind == "kitti" else "exhaustive"
        build(spec.images, partial,
              ExtractionOptions(**camera, num_threads=threads, device="cpu"),
              MatchingOptions(matcher=matcher, num_threads=threads, device="cpu"), random_seed=0)
    partial.replace(output)
    shutil.rmtree(building, ignore_errors=True)


def synthesize_set(database: Path, folder: Path) -> None:
    """The synthetic set of issue 25: ``pycolmap.synthesize_dataset`` with 60 frames, 2500
    points, 30 % outlier matches (inlier_match_ratio 0.7) and relative poses in the two-view
    geometries, then 0.7 px keypoint noise; the truth goes to ``folder/truth`` and an empty
    ``folder/images`` stands for the image folder (no colours)."""
    import pycolmap

    pycolmap.set_random_seed(0)
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs = 1
    options.num_cameras_per_rig = 1
    options.num_frames_per_rig = 60
    options.num_points3D = 2500
    options.inlier_match_ratio = 0.7
    options.two_view_geometry_has_relative_pose = True
    with pycolmap.Database.open(database) as opened:
        truth = pycolmap.synthesize_dataset(options, opened)
        noise = pycolmap.SyntheticNoiseOptions()
        noise.point2D_stddev = 0.7
        pycolmap.synthesize_noise(noise, truth, opened)
    (folder / "truth").mkdir(parents=True, exist_ok=True)
    truth.write(folder / "truth")
    (folder / "images").mkdir(exist_ok=True)


def load_ground_truth(spec: SetSpec):
    """Reference cameras (``CameraPoses``) of a set.

    KITTI's ``poses.txt`` gives the camera-to-world ``[R | C]`` of each frame of ``image_l``
    (sorted by name); COLMAP's ``cam_from_world`` is ``(R^T, -R^T C)``.
    """
    from colmap_sdr.core.so3 import project_to_so3
    from colmap_sdr.evaluation.evaluate import CameraPoses, load_reference

    if spec.kind == "synthetic":
        import pycolmap

        return CameraPoses.from_reconstruction(
            pycolmap.Reconstruction(REPO_ROOT / "data" / spec.name / "truth"))
    if spec.kind != "kitti":
        return load_reference(spec.folder)
    names = sorted(p.name for p in spec.images.iterdir() if p.suffix.lower() == ".png")
    rows = np.loadtxt(spec.folder / "poses.txt").reshape(-1, 3, 4)
    if len(rows) != len(names):
        raise ValueError(f"poses.txt holds {len(rows)} poses for {len(names)} images")
    poses = {}
    for name, pose in zip(names, rows):
        rotation = project_to_so3(pose[:, :3].T)
        poses[name] = (rotation, -rotation @ pose[:, 3])
    return CameraPoses.from_poses(poses)


@dataclass
class Run:
    """One mapper on one set: the numbers of the table."""

    set_name: str
    mapper: str
    num_images: int
    largest: int = 0
    all_models: int = 0
    models: int = 0
    median_m: float = float("nan")
    max_m: float = float("nan")
    rotation_deg: float = float("nan")
    seconds: float | None = None  # the best of the alternated runs
    failure: str = ""
    all_seconds: list[float] = field(default_factory=list)  # every run, in order
    # Seconds per stage of the best run: ours from its report, GLOMAP's from its own log.
    timings_s: dict[str, float] = field(default_factory=dict)


def bench_set(spec: SetSpec, mappers: list[str], threads: int, rebuild: bool,
              repeats: int) -> list[Run]:
    """Build (or reuse) the database of ``spec``, run every mapper on it and evaluate them.

    Our mapper and GLOMAP run ``repeats`` times each, alternated (ours, GLOMAP, ours, ...), so
    both see the same load; each keeps its best time. COLMAP's incremental mapper runs once.
    """
    from colmap_sdr.evaluation.evaluate import evaluate_reconstruction

    database = REPO_ROOT / "data" / spec.name / "database.db"
    if rebuild or not database.exists():
        database.parent.mkdir(parents=True, exist_ok=True)
        print(f"{spec.name}: building {database} ...", flush=True)
        start = time.perf_counter()
        build_database(spec, database, threads)
        print(f"{spec.name}: database built in {time.perf_counter() - start:.0f} s", flush=True)
    reference = load_ground_truth(spec)
    runs = {mapper: Run(spec.name, mapper, len(reference)) for mapper in mappers}
    order = [m for k in range(repeats) for m in mappers if m != "incremental" or k == 0]
    with tempfile.TemporaryDirectory(prefix=f"bench_real_{spec.name}_") as work:
        for index, mapper in enumerate(order):
            run = runs[mapper]
            print(f"{spec.name}: {mapper} ...", flush=True)
            try:
                result = run_mapper_on_copy(mapper, database, spec.images, Path(work) / str(index),
                                            threads, log=mapper == "glomap")
                if result.failure:
                    run.failure = result.failure
                    continue
                run.all_seconds.append(result.seconds)
                if run.seconds is not None and result.seconds >= run.seconds:
                    continue
                run.seconds, run.timings_s = result.seconds, result.timings_s
                models = result.models
                run.models = len(models)
                if models:
                    run.largest = models[0].num_reg_images()
                    run.all_models = sum(m.num_reg_images() for m in models)
                    e = evaluate_reconstruction(models[0], reference)
                    run.median_m, run.max_m = e.median_centre_error_m, e.max_centre_error_m
                    run.rotation_deg = e.median_rotation_error_deg
                else:
                    run.failure = "no model"
            except Exception as exc:  # noqa: BLE001 - one failed run is a row, not a crash
                run.failure = one_line(exc)
            print(f"{spec.name}: {mapper}: {row(run)}", flush=True)
    return list(runs.values())


def row(run: Run) -> list[object]:
    """The table row of one run."""
    seconds = "" if run.seconds is None else f"{run.seconds:.1f}"
    if len(run.all_seconds) > 1:
        seconds += f" ({' / '.join(f'{t:.1f}' for t in run.all_seconds)})"
    if run.failure:
        return [run.set_name, MAPPER_LABELS[run.mapper], f"failed: {run.failure}",
                run.models or "", "", "", "", seconds]
    return [run.set_name, MAPPER_LABELS[run.mapper],
            f"{run.largest} / {run.all_models} / {run.num_images}", run.models,
            f"{run.median_m:.3g}", f"{run.max_m:.3g}", f"{run.rotation_deg:.3g}", seconds]


def verdicts(runs: list[Run]) -> list[str]:
    """The issue's targets for our mapper against GLOMAP on one set, with the numbers."""
    by = {r.mapper: r for r in runs}
    ours, glomap = by.get("ours"), by.get("glomap")
    if ours is None:
        return []
    name = ours.set_name
    lines = []
    if name == "dino" and not ours.failure:
        ok = ours.rotation_deg <= 0.3
        lines.append(f"{name}: median rotation error <= 0.3 deg: {'met' if ok else 'NOT met'} "
                     f"({ours.rotation_deg:.3g} deg)")
    if glomap is None or glomap.failure:
        return lines + [f"{name}: no GLOMAP run to compare with"
                        + (f" ({glomap.failure})" if glomap else "")]
    if ours.failure:
        return lines + [f"{name}: our mapper failed ({ours.failure}); GLOMAP registered "
                        f"{glomap.largest} in {glomap.models} model(s)"]
    ok = ours.largest >= glomap.largest and (glomap.models != 1 or ours.models == 1)
    lines.append(f"{name}: registered at least GLOMAP's, one model where it has one: "
                 f"{'met' if ok else 'NOT met'} (ours {ours.largest} in {ours.models} model(s), "
                 f"GLOMAP {glomap.largest} in {glomap.models})")
    ok = ours.median_m <= glomap.median_m
    lines.append(f"{name}: median centre error no worse than GLOMAP's: {'met' if ok else 'NOT met'} "
                 f"({ours.median_m:.3g} vs {glomap.median_m:.3g})")
    ratio = ours.seconds / glomap.seconds
    lines.append(f"{name}: mapper time ours / GLOMAP <= 1.0 (goal 0.5): "
                 f"{'met' if ratio <= 1.0 else 'NOT met'} ({ours.seconds:.1f} s / "
                 f"{glomap.seconds:.1f} s = {ratio:.2f})")
    return lines


def stage_rows(all_runs: list[Run]) -> list[list[object]]:
    """Seconds per stage of each set's best runs: ours (its report) beside GLOMAP (its log)."""
    rows = []
    for run in all_runs:
        if run.timings_s and not run.failure:
            stages = ", ".join(f"{name} {seconds:.1f}" for name, seconds in run.timings_s.items()
                               if name != "total")
            rows.append([run.set_name, MAPPER_LABELS[run.mapper], stages])
    return rows


def use_commit(revision: str, folder: Path) -> str:
    """Export ``colmap_sdr/`` of ``revision`` into ``folder`` and import it from there.

    The mapper children (spawned) inherit ``sys.path``, so they run that commit's code too,
    whatever others change in the working tree meanwhile. Returns the short commit id.
    """
    sha = export_commit(revision, folder)
    sys.path.insert(0, str(folder))
    return sha


def report(all_runs: list[Run], skipped: list[str], pending: list[str], threads: int,
           version: str, repeats: int) -> str:
    """The BENCHMARKS.md section body: what was run, the table and the targets."""
    header = ["set", "mapper", "registered (largest / all models / images)", "models",
              "centre err median", "centre err max", "rot err median deg", "mapper s"]
    checks = []
    for name in dict.fromkeys(r.set_name for r in all_runs):
        checks += verdicts([r for r in all_runs if r.set_name == name])
    notes = [f"- skipped: {s}" for s in skipped]
    if pending:
        notes.append("- not run (not reached yet, or the run stopped): " + ", ".join(pending))
    return (
        "One database per set (`data/<set>/database.db`, SIFT, verified relative poses, "
        "random_seed 0; known intrinsics as one shared PINHOLE camera, except "
        "templeSparseRing-noK: COLMAP's default camera, one per image, no parameters; KITTI "
        "matched sequentially, the others exhaustively). Every mapper ran in a child process "
        f"on its own copy, default options, random_seed 0, {threads} threads; mapper seconds "
        "exclude the database build and include writing the models. Errors of the largest "
        "model after the least-squares similarity of its registered centres to the ground "
        "truth, in metres (Strecha, KITTI: scenes of tens of metres; Middlebury: an object of "
        "about 10 cm; synthetic-60: pycolmap.synthesize_dataset, 60 frames, 2500 points, 30 % "
        "outlier matches, 0.7 px noise, no images); rotation errors in the aligned frame. "
        f"Our mapper and GLOMAP ran {repeats} times each, alternated on the same database "
        "(ours, GLOMAP, ours, ...): 'mapper s' is the best, every run's in brackets, and the "
        "errors are the best run's; COLMAP's incremental mapper ran once. kitti-clip_1's centres are nearly collinear "
        "(60 m ahead, about 1.5 m sideways), so the alignment's roll about the driving direction "
        f"is poorly determined and its rotation errors mostly measure the alignment. {version}.\n\n"
        + markdown_table(header, [row(r) for r in all_runs])
        + "\n\nSeconds per stage of the best run (ours: its report's `timings_s`; GLOMAP: "
        "the \"... done in N seconds\" lines of its own log):\n\n"
        + markdown_table(["set", "mapper", "stages (s)"], stage_rows(all_runs))
        + "\n\nTargets of issue 25 (ours against GLOMAP):\n\n"
        + "\n".join(f"- {line}" for line in checks)
        + ("\n\n" + "\n".join(notes) if notes else "")
    )


def main() -> None:
    """Parse the options, run the sets in order and write the section after each one."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    parser.add_argument("--mappers", nargs="+", default=list(MAPPERS), choices=MAPPERS)
    parser.add_argument("--rebuild", action="store_true", help="rebuild the sets' databases")
    parser.add_argument("--num_threads", type=int, default=os.cpu_count(),
                        help="threads of every mapper and of the database builds")
    parser.add_argument("--commit", help="run colmap_sdr of this commit (default: the working tree)")
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    parser.add_argument("--repeats", type=int, default=2,
                        help="alternated runs of our mapper and GLOMAP per set (best kept)")
    args = parser.parse_args()
    source = tempfile.TemporaryDirectory(prefix="bench_real_source_")
    commit = use_commit(args.commit, Path(source.name)) if args.commit else None
    version = code_version(commit)
    import pycolmap
    pycolmap.logging.minloglevel = 1

    all_runs, skipped = [], []
    for k, name in enumerate(args.sets):
        spec = SETS[name]
        if spec.kind != "synthetic" and not spec.folder.is_dir():
            print(f"{name}: skipped, no dataset folder at {spec.folder}", flush=True)
            skipped.append(f"{name} (no dataset folder at {spec.folder})")
            continue
        try:
            all_runs += bench_set(spec, args.mappers, args.num_threads, args.rebuild,
                                  args.repeats)
        except Exception as exc:  # noqa: BLE001 - a set whose database or truth fails is skipped
            line = one_line(exc)
            print(f"{name}: skipped, {line}", flush=True)
            skipped.append(f"{name} ({line})")
        body = report(all_runs, skipped, args.sets[k + 1:], args.num_threads, version,
                      args.repeats)
        if not args.no_write:
            write_section("real-collections", "Real collections and a synthetic set (issue 25)",
                          body)
    print(body)
    source.cleanup()


if __name__ == "__main__":
    main()
