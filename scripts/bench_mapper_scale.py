"""Our mapper and GLOMAP on synthetic street-level collections of 500 to 5000 frames (issue 13).

Each size's collection is written once by ``colmap_sdr.evaluation.synthetic_collection`` (default
options, random_seed 0: one SIMPLE_RADIAL camera with a focal prior walked through a grid of city
blocks, a few thousand keypoints per image, about 40 retrieval partners per image, 0.7 px
keypoint noise, 25 % outlier matches, verified two-view geometries with relative poses) and
cached in ``data/scale-<N>/`` (``database.db``, the true cameras in ``truth/``, an empty
``images/``, ``collection.json``; each mapper's log and largest model are kept there too as
``<mapper>.log`` and ``<mapper>-model/``; ``data/`` is git-ignored). A cache written by other generator
code or options is rebuilt; ``--rebuild`` rebuilds it anyway.

Each mapper -- ``colmap_sdr.pipeline.mapper.run_mapper`` + ``write_models`` (=
``colmap_sdr.global_mapping``) and ``pycolmap.global_mapping`` (GLOMAP) -- runs in a fresh child
process on its own copy of the database, default options, random_seed 0, ``--num_threads``
threads (``scripts/_mapper_runs.py``, shared with ``bench_real.py``). Measured per run: the
mapper call's wall time, peak resident memory (the child and every process it started, summed,
sampled every 0.2 s; and the largest single process by ``getrusage``), registered images
(largest model / all models / frames), models, median and max camera-centre error and median
rotation error of the largest model after the least-squares similarity to the truth
(``colmap_sdr.evaluation.evaluate.evaluate_reconstruction``; metres of the synthetic city);
the cameras within 0.1 m and 1 m of the truth after a RANSAC similarity with 1 m inliers
(``ransac_centre_errors``: a few far-off cameras can pull the least-squares alignment, and
with it every error, away from a model that is right almost everywhere), and
our mapper's seconds per stage (its report's ``timings_s``; for a run stopped by ``--timeout_s``
the stages its log says finished). A run past ``--timeout_s`` is killed with its children and
recorded as a timeout.

Usage, from the repository root (under the shared benchmark lock)::

    flock /tmp/colmap_sdr_bench.lock python scripts/bench_mapper_scale.py --sizes 500 1000 2000
    python scripts/bench_mapper_scale.py --sizes 60 --no_write           # a quick check
    python scripts/bench_mapper_scale.py --sizes 500 --mappers ours --blas_threads 1
    python scripts/bench_mapper_scale.py --sizes 1000 --mappers ours \
        --ours_option refinement.ba_tracks_per_image=100  # a variant row beside the default
    python scripts/bench_mapper_scale.py --sizes 500 --reevaluate     # errors from the kept models

Results are kept per (size, mapper, variant) in ``data/scale-results.json``; a run replaces the rows it
measured, and the BENCHMARKS.md section "Mapper at scale (issue 13)" is rewritten after every
run from all rows whose collection is still the cached one (so sizes measured by separate
invocations share one table, and an interrupted run keeps the rows it finished).
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _benchmarks import command_line, markdown_table, write_section  # noqa: E402
from _mapper_runs import code_version, one_line, run_mapper_on_copy  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
DATA = REPO_ROOT / "data"
RESULTS = DATA / "scale-results.json"
MAPPERS = ("ours", "glomap")
MAPPER_LABELS = {"ours": "colmap-sdr", "glomap": "GLOMAP"}
RANSAC_MAX_ERROR_M = 1.0  # inlier threshold of the RANSAC similarity (metres of the city)
TABLE_HEADER = ["frames", "mapper", "registered (largest / all / frames)", "models",
                "centre err median m", "centre err max m", "rot err median deg",
                "cameras within 0.1 / 1 m (RANSAC)", "mapper s",
                "peak RSS GiB (tree / largest process)", "dominant stage (ours)"]
GENERATOR_SOURCES = ("synthetic_collection.py", "synthetic_city.py", "synthetic_path.py",
                     "synthetic_pairs.py", "synthetic_two_view.py")
# Stage order of our mapper's report, for the per-stage table.
STAGES = ("view_graph", "rotations", "lines", "rigidity", "locations", "database_cache",
          "triangulation", "positioning", "bundle_adjustment", "resection")


def collection_options(size: int, random_seed: int):
    """The generator's default options for ``size`` frames."""
    from colmap_sdr.evaluation.synthetic_collection import SyntheticCollectionOptions

    return SyntheticCollectionOptions(num_frames=size, random_seed=random_seed)


def fingerprint(options) -> str:
    """SHA-256 of the generator's sources and the options: what a cached collection was made by."""
    folder = REPO_ROOT / "colmap_sdr" / "evaluation"
    digest = hashlib.sha256(json.dumps(options.to_dict(), sort_keys=True, default=str).encode())
    for name in GENERATOR_SOURCES:
        digest.update((folder / name).read_bytes())
    return digest.hexdigest()[:16]


def cached_collection(size: int, random_seed: int, rebuild: bool) -> tuple[Path, dict]:
    """The folder of the size's collection, built when missing, stale or ``rebuild``; and its
    ``collection.json``."""
    from colmap_sdr.evaluation.synthetic_collection import write_synthetic_collection

    folder = DATA / f"scale-{size}"
    options = collection_options(size, random_seed)
    stamp = fingerprint(options)
    record = folder / "collection.json"
    if not rebuild and record.is_file() and (folder / "database.db").is_file():
        cached = json.loads(record.read_text())
        if cached.get("fingerprint") == stamp:
            return folder, cached
        print(f"{size}: the cached collection was made by other generator code or options; "
              "rebuilding", flush=True)
    building = DATA / f".scale-{size}.building"
    shutil.rmtree(building, ignore_errors=True)
    building.mkdir(parents=True)
    (building / "images").mkdir()
    print(f"{size}: writing the synthetic collection ...", flush=True)
    collection = write_synthetic_collection(building / "database.db", options)
    (building / "truth").mkdir()
    collection.truth.write(building / "truth")
    summary = collection.summary()
    summary["database_mib"] = (building / "database.db").stat().st_size / 2**20
    cached = {"fingerprint": stamp, "options": options.to_dict(), "summary": summary}
    (building / "collection.json").write_text(json.dumps(cached, indent=1, default=str))
    shutil.rmtree(folder, ignore_errors=True)
    building.rename(folder)
    print(f"{size}: collection written in {summary['seconds']:.0f} s "
          f"({summary['database_mib']:.0f} MiB)", flush=True)
    return folder, cached


def bench_size(size: int, folder: Path, stamp: str, mapper: str, threads: int, timeout_s: float,
               blas_threads: int | None, version: str, ours_options: dict | None = None) -> dict:
    """Run and evaluate one mapper on one cached collection; the result row."""
    import pycolmap

    truth = pycolmap.Reconstruction(folder / "truth")
    row = {"size": size, "mapper": mapper, "blas_threads": blas_threads,
           "ours_options": ours_options or {}, "fingerprint": stamp,
           "num_images": truth.num_images(), "date": datetime.date.today().isoformat(),
           "version": version, "command": command_line(), "threads": threads}
    with tempfile.TemporaryDirectory(prefix=f"bench_scale_{size}_", dir=DATA) as work:
        try:
            run = run_mapper_on_copy(mapper, folder / "database.db", folder / "images", Path(work),
                                     threads, timeout_s=timeout_s, measure_memory=True, log=True,
                                     blas_threads=blas_threads, ours_options=nested(ours_options or {}))
        except Exception as exc:  # noqa: BLE001 - one failed run is a row, not a crash
            return {**row, "failure": one_line(exc)}
        # The log and the largest model are kept beside the collection for a look afterwards.
        name = kept_name(row)
        log = next(Path(work).glob("*/mapper.log"), None)
        if log is not None:
            shutil.copyfile(log, folder / f"{name}.log")
        if run.models:
            shutil.rmtree(folder / f"{name}-model", ignore_errors=True)
            (folder / f"{name}-model").mkdir()
            run.models[0].write(folder / f"{name}-model")
        row.update(seconds=run.seconds, failure=run.failure, timed_out=run.timed_out,
                   timings_s=run.timings_s, peak_tree_rss_mib=run.peak_tree_rss_mib,
                   max_process_rss_mib=run.max_process_rss_mib, models=len(run.models))
        if run.models:
            row["largest"] = run.models[0].num_reg_images()
            row["all_models"] = sum(m.num_reg_images() for m in run.models)
            row.update(evaluate_model(run.models[0], truth))
            # Each smaller model against the truth on its own (its own similarity).
            row["other_models"] = [{"images": m.num_reg_images(), **evaluate_model(m, truth)}
                                   for m in run.models[1:]]
        elif not run.failure:
            row["failure"] = "no model"
    return row


def evaluate_model(model, truth) -> dict:
    """The error fields of a row: least-squares similarity errors, and the cameras within
    0.1 m and 1 m after a RANSAC similarity (inliers within 1 m)."""
    from colmap_sdr.evaluation.evaluate import evaluate_reconstruction, ransac_centre_errors

    fields = {}
    try:
        e = evaluate_reconstruction(model, truth)
        fields.update(median_m=e.median_centre_error_m, max_m=e.max_centre_error_m,
                      rotation_deg=e.median_rotation_error_deg)
    except ValueError as exc:  # fewer than 3 images, or collinear centres
        fields["failure"] = one_line(exc)
    robust = ransac_centre_errors(model, truth, RANSAC_MAX_ERROR_M)
    fields.update(within_01=int(np.sum(robust < 0.1)), within_1=int(np.sum(robust < 1.0)))
    return fields


def reevaluate(sizes: list[int], mappers: list[str]) -> None:
    """Recompute the error fields of the stored rows from the kept ``<mapper>-model/`` folders."""
    import pycolmap

    rows = load_rows()
    for row in rows:
        folder = DATA / f"scale-{row['size']}"
        name = kept_name(row)
        if (row["size"] not in sizes or row["mapper"] not in mappers
                or not (folder / f"{name}-model").is_dir()):
            continue
        truth = pycolmap.Reconstruction(folder / "truth")
        row.update(evaluate_model(pycolmap.Reconstruction(folder / f"{name}-model"), truth))
        print(f"{row['size']}: {row['mapper']}: {table_row(row)}", flush=True)
    save_rows(rows)


def dominant_stage(timings: dict[str, float]) -> str:
    """The stage with the most seconds and its share of the total (our mapper)."""
    stages = {k: v for k, v in timings.items() if k != "total"}
    if not stages:
        return ""
    name = max(stages, key=stages.get)
    total = timings.get("total", sum(stages.values()))
    return f"{name} {stages[name]:.0f} s ({100 * stages[name] / max(total, 1e-9):.0f} %)"


def variant(row: dict) -> str:
    """What a row changed from the defaults: BLAS threads, our mapper's options."""
    changes = [f"BLAS {row['blas_threads']} thread"] if row.get("blas_threads") else []
    changes += [f"{key} = {value}" for key, value in sorted(row.get("ours_options", {}).items())]
    return ", ".join(changes)


def kept_name(row: dict) -> str:
    """The name of a row's log and model kept beside its collection (``<name>.log``)."""
    return row["mapper"] + (f"-blas{row['blas_threads']}" if row.get("blas_threads") else "") \
        + "".join(f"-{key}={value}" for key, value in sorted(row.get("ours_options", {}).items()))


def label(row: dict) -> str:
    text = MAPPER_LABELS[row["mapper"]]
    return text + (f" ({variant(row)})" if variant(row) else "")


def nested(options: dict) -> dict:
    """``--ours_option`` keys, dotted for a table (``refinement.ba_refinements``), as the nested
    dict ``MapperOptions.from_dict`` reads."""
    tree: dict = {}
    for key, value in options.items():
        *tables, name = key.split(".")
        node = tree
        for table in tables:
            node = node.setdefault(table, {})
        node[name] = value
    return tree


def parse_option(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``--ours_option``: the value as JSON (numbers, true / false), else text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def gib(mib: float | None) -> str:
    return "" if mib is None else f"{mib / 1024:.2f}"


def table_row(row: dict) -> list[object]:
    """One row of the main table."""
    memory = f"{gib(row.get('peak_tree_rss_mib'))} / {gib(row.get('max_process_rss_mib'))}"
    stage = dominant_stage(row.get("timings_s", {})) if row["mapper"] == "ours" else ""
    if row.get("timed_out"):
        return [row["size"], label(row), f"timeout ({row['failure']})", "", "", "", "", "", "",
                memory, stage + (" (finished stages)" if stage else "")]
    if row.get("failure") and not row.get("largest"):
        seconds = "" if row.get("seconds") is None else f"{row['seconds']:.0f}"
        return [row["size"], label(row), f"failed: {row['failure']}", "", "", "", "", "",
                seconds, memory, stage]
    within = (f"{row['within_01']} / {row['within_1']}" if "within_01" in row else "")
    return [row["size"], label(row),
            f"{row['largest']} / {row['all_models']} / {row['num_images']}", row["models"],
            f"{row.get('median_m', float('nan')):.3g}", f"{row.get('max_m', float('nan')):.3g}",
            f"{row.get('rotation_deg', float('nan')):.3g}", within, f"{row['seconds']:.0f}",
            memory, stage]


def log_findings(size: int, row: dict) -> str:
    """What our mapper's kept log says about the cameras it lost: dropped patches of the
    distributed SDR, cameras outside every usable patch, and the left-out reasons."""
    name = kept_name(row)
    log = DATA / f"scale-{size}" / f"{name}.log"
    if row["mapper"] != "ours" or not log.is_file():
        return ""
    text = log.read_text(errors="replace")
    found = []
    for k, other in enumerate(row.get("other_models", []), start=1):
        found.append(
            f"model {k}: {other['images']} images, median centre error "
            f"{other.get('median_m', float('nan')):.3g} m, rotation "
            f"{other.get('rotation_deg', float('nan')):.3g} deg, "
            f"{other.get('within_01', 0)} within 0.1 m")
    patches = re.findall(r"rigid patches \.\.\. done in [0-9.]+ s: (\d+) patches", text)
    dropped = re.findall(r"patch \d+: SDR ended (\w+); patch dropped", text)
    if patches:
        found.append(f"distributed SDR: {len(dropped)} of {patches[-1]} patches dropped"
                     + (f" ({', '.join(sorted(set(dropped)))})" if dropped else ""))
    outside = re.findall(r"distributed SDR: (\d+) of (\d+) nodes outside every usable patch", text)
    if outside:
        found.append(f"{outside[-1][0]} of {outside[-1][1]} cameras outside every usable patch")
    unfinished = len(re.findall(r"SDR solver stopped with status (?!SOLVED)", text))
    if unfinished:
        found.append(f"{unfinished} SDR solve(s) stopped short")
    reasons: dict[str, int] = {}
    for reason in re.findall(r"left out \S+: ([^;(\n]+)", text):
        reasons[reason.strip()] = reasons.get(reason.strip(), 0) + 1
    found += [f"left out {count}: {reason}" for reason, count in
              sorted(reasons.items(), key=lambda item: -item[1])[:3]]
    return "; ".join(found)


def comparisons(rows: list[dict]) -> list[str]:
    """Ours against GLOMAP per size, with the numbers."""
    lines = []
    for size in sorted({r["size"] for r in rows}):
        by = {r["mapper"]: r for r in rows if r["size"] == size and not variant(r)}
        ours, glomap = by.get("ours"), by.get("glomap")
        if not ours or not glomap:
            continue
        if ours.get("timed_out") or glomap.get("timed_out") or not ours.get("largest") \
                or not glomap.get("largest"):
            lines.append(f"{size} frames: ours {table_row(ours)[2]}, GLOMAP {table_row(glomap)[2]}")
            continue
        lines.append(
            f"{size} frames: registered in the largest model ours {ours['largest']} / GLOMAP "
            f"{glomap['largest']}; median centre error {ours['median_m']:.3g} / "
            f"{glomap['median_m']:.3g} m (max {ours['max_m']:.3g} / {glomap['max_m']:.3g}); "
            f"{ours['seconds']:.0f} / {glomap['seconds']:.0f} s; peak RSS (tree) "
            f"{gib(ours.get('peak_tree_rss_mib'))} / {gib(glomap.get('peak_tree_rss_mib'))} GiB")
    return lines


def report(rows: list[dict], collections: dict[int, dict], pending: list[str]) -> str:
    """The BENCHMARKS.md section body."""
    rows = sorted(rows, key=lambda r: (r["size"], r["mapper"] != "ours", variant(r)))
    header = TABLE_HEADER
    stats_header = ["frames", "blocks", "pairs", "verified pairs", "keypoints / image",
                    "partners / image", "verified partners / image", "inliers / pair",
                    "tracks", "track length median / p90 / max", "database MiB", "written in s"]
    stats = []
    for size in sorted(collections):
        s = collections[size]["summary"]
        stats.append([size, f"{s['num_blocks']} x {s['num_blocks']}", s["num_matched_pairs"],
                      s["num_verified_pairs"], f"{s['median_keypoints_per_image']:.0f}",
                      f"{s['median_partners_per_image']:.0f}",
                      f"{s['median_verified_partners_per_image']:.0f}",
                      f"{s['median_inliers_per_pair']:.0f}", s["num_tracks"],
                      f"{s['median_track_length']:.0f} / {s['p90_track_length']:.0f} / "
                      f"{s['max_track_length']}", f"{s['database_mib']:.0f}",
                      f"{s['seconds']:.0f}"])
    stage_rows = []
    for row in rows:
        if row["mapper"] == "ours" and row.get("timings_s"):
            t = row["timings_s"]
            stage_rows.append([row["size"], label(row)] + [
                f"{t[name]:.1f}" if name in t else "" for name in STAGES]
                + [f"{t['total']:.0f}" if "total" in t else "(stopped)"])
    findings = [f"- {r['size']} frames, {label(r)}: {log_findings(r['size'], r)}"
                for r in rows if log_findings(r["size"], r)]
    runs = sorted({(r["date"], r["version"], r["command"], r["threads"]) for r in rows})
    notes = [f"- {date}: `{command}` ({threads} threads; {version})"
             for date, version, command, threads in runs]
    if pending:
        notes.append("- not run (not reached yet, or the run stopped): " + ", ".join(pending))
    return (
        "Synthetic street-level collections from `colmap_sdr.evaluation.synthetic_collection` "
        "(default options, random_seed 0; cached in `data/scale-<N>/`): one SIMPLE_RADIAL camera "
        "with a focal prior walked through a grid of 50 m city blocks (14 m streets, 12 m "
        "buildings) with revisits, looking ahead or aside; points on the facades, the street and "
        "the street furniture, each seen only by the frames near it; up to 4000 keypoints per "
        "image (1000 of them clutter), retrieval-style pairs (each image's 40 best-overlapping "
        "images), 0.7 px keypoint noise, 25 % outlier matches, verified CALIBRATED geometries "
        "with relative poses refined from the truth on their inliers (the module docstring says "
        "why not RANSAC). Each mapper ran in a fresh child process on its own copy of the "
        "database with default options and random_seed 0; mapper seconds are the mapper call "
        "(models written included); memory is the peak RSS of the child and its children summed "
        "(sampled every 0.2 s; shared pages count once per process) and of the largest single "
        "process (getrusage). Errors of the largest model after the least-squares similarity of "
        "its centres to the truth, in metres (the walked grid spans 100 m at 500 frames, 300 m "
        "at 5000). One run each, under `flock /tmp/colmap_sdr_bench.lock` but on a machine "
        "shared with other jobs, so the seconds are noisy.\n\n"
        + markdown_table(header, [table_row(r) for r in rows])
        + "\n\nThe collections:\n\n" + markdown_table(stats_header, stats)
        + ("\n\nOur mapper's seconds per stage (its report's `timings_s`; a stopped run lists "
           "the stages its log says finished):\n\n"
           + markdown_table(["frames", "mapper", *STAGES, "total"], stage_rows)
           if stage_rows else "")
        + ("\n\nOurs against GLOMAP:\n\n" + "\n".join(f"- {line}" for line in comparisons(rows))
           if comparisons(rows) else "")
        + ("\n\nWhat our mapper's log says about the cameras it did not register:\n\n"
           + "\n".join(findings) if findings else "")
        + "\n\nRuns:\n\n" + "\n".join(notes)
    )


def load_rows() -> list[dict]:
    return json.loads(RESULTS.read_text())["rows"] if RESULTS.is_file() else []


def save_rows(rows: list[dict]) -> None:
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    partial = RESULTS.with_suffix(".json.partial")
    partial.write_text(json.dumps({"rows": rows}, indent=1, default=str))
    partial.replace(RESULTS)


def current_rows(rows: list[dict]) -> tuple[list[dict], dict[int, dict]]:
    """The rows measured on the collections now cached, and those collections' records."""
    collections, kept = {}, []
    for row in rows:
        record = DATA / f"scale-{row['size']}" / "collection.json"
        if record.is_file():
            cached = json.loads(record.read_text())
            if cached.get("fingerprint") == row["fingerprint"]:
                collections[row["size"]] = cached
                kept.append(row)
    return kept, collections


def main() -> None:
    """Parse the options, run every size and mapper, write the section after each run."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[500, 1000, 2000, 5000])
    parser.add_argument("--mappers", nargs="+", default=list(MAPPERS), choices=MAPPERS)
    parser.add_argument("--rebuild", action="store_true", help="rewrite the sizes' collections")
    parser.add_argument("--num_threads", type=int, default=os.cpu_count(),
                        help="threads of every mapper")
    parser.add_argument("--timeout_s", type=float, default=3600.0,
                        help="a mapper run still going after this is stopped and recorded")
    parser.add_argument("--blas_threads", type=int, default=None,
                        help="BLAS threads in our mapper's process (default: the library's)")
    parser.add_argument("--ours_option", type=parse_option, action="append", default=[],
                        metavar="KEY=VALUE",
                        help="a MapperOptions field of our mapper, dotted for a table "
                             "(refinement.ba_refinements=3; repeatable); the row is a "
                             "variant beside the default one")
    parser.add_argument("--random_seed", type=int, default=0, help="of the collections")
    parser.add_argument("--no_write", action="store_true", help="print only, leave BENCHMARKS.md")
    parser.add_argument("--reevaluate", action="store_true",
                        help="only recompute the errors of the stored rows from the kept models")
    args = parser.parse_args()
    if args.ours_option:
        # A misspelt option fails here, not in the mapper's child after the collection is built.
        from colmap_sdr.pipeline.options import MapperOptions
        try:
            MapperOptions.from_dict(nested(dict(args.ours_option)))
        except (TypeError, ValueError) as exc:
            parser.error(f"--ours_option: {exc}")
    if args.reevaluate:
        reevaluate(args.sizes, args.mappers)
        kept, collections = current_rows(load_rows())
        if not args.no_write:
            write_section("mapper-scale", "Mapper at scale (issues 13 and 25)", report(kept, collections, []))
        return
    import pycolmap
    pycolmap.logging.minloglevel = 1
    version = code_version(None)

    measured = []
    todo = [(size, mapper) for size in args.sizes for mapper in args.mappers]
    for k, (size, mapper) in enumerate(todo):
        folder, cached = cached_collection(size, args.random_seed, args.rebuild and
                                           mapper == args.mappers[0])
        blas = args.blas_threads if mapper == "ours" else None
        ours_options = dict(args.ours_option) if mapper == "ours" else {}
        print(f"{size}: {mapper} ...", flush=True)
        start = time.perf_counter()
        row = bench_size(size, folder, cached["fingerprint"], mapper, args.num_threads,
                         args.timeout_s, blas, version, ours_options)
        print(f"{size}: {mapper}: {table_row(row)} ({time.perf_counter() - start:.0f} s in all)",
              flush=True)
        if row["mapper"] == "ours" and row.get("timings_s"):
            print(f"{size}: {mapper}: stages {row['timings_s']}", flush=True)
        measured.append(row)
        if not args.no_write:
            rows = [r for r in load_rows() if (r["size"], r["mapper"], variant(r))
                    != (size, mapper, variant(row))] + [row]
            save_rows(rows)
            kept, collections = current_rows(rows)
            pending = [f"{s} {m}" for s, m in todo[k + 1:]]
            write_section("mapper-scale", "Mapper at scale (issues 13 and 25)",
                          report(kept, collections, pending))
    print(markdown_table(TABLE_HEADER, [table_row(r) for r in measured]))


if __name__ == "__main__":
    main()
