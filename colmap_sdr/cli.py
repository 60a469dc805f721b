"""Command line interface: ``colmap-sdr``.

A thin layer that builds options and calls the library; it alone configures logging and prints.
"""

from __future__ import annotations

import argparse
import errno
import logging
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import ReconstructionError

if TYPE_CHECKING:
    from .pipeline.reconstruct import RunOutput

logger = logging.getLogger("colmap_sdr")


def _demo(args: argparse.Namespace) -> int:
    """Solve a synthetic location problem (seed section 5.1) and print the errors."""
    import numpy as np

    from .core.metrics import nrmse
    from .core.options import check_number
    from .locations import LocationOptions, estimate_locations
    from .locations.synthetic import noisy_directions, random_rigid_graph

    # Every flag before any work: noisy_directions checks its own only once the graph is
    # drawn, and a graph of millions of nodes would exhaust the memory first. The SDR of this
    # demo is a dense one: 20000 nodes already take hours.
    flags = {f"--{name}": getattr(args, name) for name in
             ("num_images", "noise_sigma", "outlier_probability", "average_degree", "random_seed")}
    check_number(flags, "--num_images", low=4, high=20000, integer=True)
    check_number(flags, "--random_seed", low=0, high=2**32 - 1, integer=True)
    # Noise far above 1 is no noise model any more: the directions are noise alone.
    check_number(flags, "--noise_sigma", low=0.0, high=10.0)
    check_number(flags, "--outlier_probability", low=0.0, high=1.0)
    check_number(flags, "--average_degree", low=0.0, low_open=True, optional=True)
    rng = np.random.default_rng(args.random_seed)
    n = args.num_images
    average_degree = min(n / 4, 40) if args.average_degree is None else args.average_degree
    # The seed's graphs (section 5.1): minimum degree 3n/100 beside the average n/4, i.e. 12 % of
    # the average, which the cap on the average degree keeps.
    min_degree = max(2, min(3 * n // 100, int(0.12 * average_degree)))
    edges = random_rigid_graph(n, max(average_degree, 3), min_degree, rng)
    truth = rng.standard_normal((n, 3))
    directions = noisy_directions(truth, edges, args.noise_sigma, args.outlier_probability, rng)
    print(
        f"Synthetic problem: {n} cameras, {len(edges)} pairwise lines, noise sigma = "
        f"{args.noise_sigma}, outlier probability = {args.outlier_probability}"
    )
    print(f"{'method':<16}{'status':<16}{'seconds':>9}{'spectral gap':>14}{'NRMSE':>10}")
    for label, options in (
        (f"SDR ({args.solver})", LocationOptions(solver=args.solver)),
        ("LS (2.2)", LocationOptions(method="ls")),
    ):
        result = estimate_locations(edges, directions, n, options)
        status = result.status.name + (" cert." if result.certified else "")
        print(
            f"{label:<16}{status:<16}{result.seconds:>9.2f}{result.spectral_gap:>14.4f}"
            f"{nrmse(result.locations, truth):>10.4f}"
        )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    """Compare a reconstruction with reference cameras and print the errors."""
    import json

    from .evaluation.evaluate import evaluate_reconstruction
    from .evaluation.plots import plot_evaluation

    result = evaluate_reconstruction(args.reconstruction, args.reference)
    print(result.summary())
    if args.plot_path:
        print(f"plot: {plot_evaluation(result, args.plot_path)}")
    if args.json_path:
        with open(args.json_path, "w") as f:
            json.dump(result.to_dict(), f, indent=2)
    return 0


def _reconstruct(args: argparse.Namespace) -> int:
    """Images to a COLMAP model: features, matches, the SDR mapper, PLY and report."""
    from .pipeline.presets import build_options, reconstruct_flag_overrides
    from .pipeline.reconstruct import run_reconstruct

    overrides = reconstruct_flag_overrides(vars(args))
    if args.demo:
        return _reconstruct_demo(args, overrides)
    if args.demo_num_images is not None:
        raise ValueError("--demo_num_images sizes the scene of --demo; add --demo or leave it out")
    if args.image_path is None or args.output_path is None:
        raise ValueError("reconstruct needs IMAGE_DIR and --output_path (or --demo)")
    image_path, output_path = Path(args.image_path), Path(args.output_path)
    options = build_options(args.preset, args.config, overrides)
    output = run_reconstruct(image_path, output_path, options, overwrite=args.overwrite)
    _print_summary(output, output_path / "sparse")
    return 0


def _reconstruct_demo(args: argparse.Namespace, overrides: dict) -> int:
    """``reconstruct --demo``: render the synthetic scene into a temporary folder, reconstruct
    it and print its errors against the truth.

    Every check that needs no rendering comes first. A run that fails removes the temporary
    folder, unless the output written into it says why (its ``pycolmap.log``).
    """
    import shutil
    import tempfile

    from .colmap.demo_scene import check_num_images, synthesize_scene
    from .colmap.output import check_output
    from .locations.distributed.executors import check_executor
    from .pipeline.presets import build_options
    from .pipeline.reconstruct import run_reconstruct

    if args.image_path is not None:
        raise ValueError("--demo renders its own images; leave out IMAGE_DIR")
    num_images = check_num_images(10 if args.demo_num_images is None else args.demo_num_images,
                                  "--demo_num_images")
    # The synthetic images share one camera.
    overrides.setdefault("extraction", {}).setdefault("single_camera", True)
    options = build_options(args.preset, args.config, overrides)
    # As run_reconstruct will, but before a large scene takes a minute to render.
    check_executor(options.mapper.distributed, None)
    if args.output_path:
        check_output(args.output_path, overwrite=args.overwrite)
    root = Path(tempfile.mkdtemp(prefix="colmap_sdr_demo_"))
    image_path = root / "images"
    output_path = Path(args.output_path) if args.output_path else root / "out"
    try:
        truth = synthesize_scene(image_path, num_images=num_images)
        print(f"Demo: {num_images} synthetic images rendered into {image_path}")
        output = run_reconstruct(image_path, output_path, options, overwrite=args.overwrite)
    except BaseException:
        if not (output_path.is_relative_to(root) and output_path.exists()):
            shutil.rmtree(root, ignore_errors=True)
        raise
    _print_summary(output, output_path / "sparse")
    from .evaluation.evaluate import evaluate_reconstruction
    from .evaluation.plots import plot_evaluation

    evaluation = evaluate_reconstruction(output.reconstructions[0], truth)
    print("Against the synthetic truth (similarity-aligned, scene units):")
    print(evaluation.summary())
    print(f"plot: {plot_evaluation(evaluation, output_path / 'cameras_vs_truth.png')}")
    return 0


def _mapper(args: argparse.Namespace) -> int:
    """The drop-in for ``colmap global_mapper`` on an existing database."""
    from .pipeline.presets import build_mapper_options, mapper_flag_overrides
    from .pipeline.reconstruct import run_map_database

    options = build_mapper_options(args.preset, args.config, mapper_flag_overrides(vars(args)))
    output = run_map_database(args.database_path, args.image_path, args.output_path, options,
                              overwrite=args.overwrite)
    _print_summary(output, Path(args.output_path))
    return 0


def _print_summary(output: RunOutput, models_path: Path) -> None:
    """The report's text, where the models are, and last the models not to trust blindly."""
    from .pipeline.report import report_text, verdict_text

    report = output.report
    print(report_text(report))
    print(f"{len(output.reconstructions)} model(s) in {models_path}/<k>/, report "
          f"{output.files['json']}")
    for model in report["mapper"]["models"]:
        if model["verdict"] != "good":
            print(f"model {model['index']} is {verdict_text(model)}")


def _add_options_flags(parser: argparse.ArgumentParser) -> None:
    """--preset, --config, --overwrite and --scheduler, shared by reconstruct and mapper."""
    from .pipeline.presets import PRESETS

    parser.add_argument("--preset", default="default", choices=sorted(PRESETS),
                        help="named option set (configs/<preset>.toml holds the same values)")
    parser.add_argument("--config", default=None,
                        help="TOML options file applied over the preset (see configs/)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the results in a non-empty output folder "
                        "(a database there is reused)")
    parser.add_argument("--random_seed", type=int, default=None,
                        help="seed of every randomized step (RANSAC, triangulation, our solvers); "
                        "the same seed gives the same cameras; -1: unseeded (default 0)")
    parser.add_argument("--scheduler", default=None, metavar="ADDRESS",
                        help="Dask scheduler (e.g. tcp://host:8786) for the patch SDRs of rigid "
                        "models above max_patch_size (default: a local process pool)")
    for name, text in GLOBAL_MAPPER_FLAGS.items():
        parser.add_argument(f"--GlobalMapper.{name}", dest=name, type=int, choices=(0, 1),
                            default=None, help=text)


# COLMAP's global_mapper flags of 0 or 1 that the mapper takes.
GLOBAL_MAPPER_FLAGS = {
    "use_prior_position": "1: use the database's position priors (GPS) in the location solve "
    "and bundle adjustment, for a metric, geo-registered model; 0: ignore them (default: the "
    "config's priors.use_priors, true)",
    "refine_sensor_from_rig": "1: bundle adjustment refines the rigs' known sensor poses too "
    "(the model is then not metric); 0: holds them (default; unknown ones are estimated and "
    "refined either way)",
}


def build_parser() -> argparse.ArgumentParser:
    from .colmap.demo_scene import MAX_NUM_IMAGES as MAX_DEMO_IMAGES
    from .colmap.feature_options import MATCHERS
    from .locations.problem import SDR_SOLVERS

    parser = argparse.ArgumentParser(
        prog="colmap-sdr",
        description="Global structure from motion by the semidefinite relaxation of "
        "Ozyesil, Singer & Basri (2015).",
    )
    parser.add_argument("--log_level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command")
    demo = sub.add_parser(
        "demo",
        help="solve a synthetic camera-location problem by the SDR and the LS baseline",
    )
    demo.add_argument("--num_images", type=int, default=100)
    demo.add_argument("--average_degree", type=float, default=None, help="default min(n/4, 40)")
    demo.add_argument("--noise_sigma", type=float, default=0.05)
    demo.add_argument("--outlier_probability", type=float, default=0.0)
    demo.add_argument("--solver", default="lowrank", choices=SDR_SOLVERS)
    demo.add_argument("--random_seed", type=int, default=0)
    demo.set_defaults(func=_demo)
    evaluate = sub.add_parser(
        "evaluate",
        help="camera centre and rotation errors of a model after a similarity alignment to a reference",
    )
    evaluate.add_argument("--reconstruction", required=True, help="COLMAP model folder, e.g. OUT/sparse/0")
    evaluate.add_argument("--reference", required=True,
                          help="COLMAP model folder, Strecha scene folder or Middlebury *_par.txt")
    evaluate.add_argument("--plot_path", default=None, help="PNG top view of estimate vs reference")
    evaluate.add_argument("--json_path", default=None, help="write the errors as JSON here")
    evaluate.set_defaults(func=_evaluate)
    recon = sub.add_parser(
        "reconstruct",
        help="images to a COLMAP model: SIFT features, matching, the SDR global mapper, "
        "PLY, report",
    )
    recon.add_argument("image_path", nargs="?", default=None, metavar="IMAGE_DIR")
    recon.add_argument("--output_path", default=None,
                       help="output folder: database.db, sparse/<k>/, report.json, cameras.png")
    recon.add_argument("--camera_model", default=None,
                       help="COLMAP camera model (default SIMPLE_RADIAL)")
    recon.add_argument("--single_camera", action="store_const", const=True, default=None,
                       help="one camera shared by all images")
    recon.add_argument("--camera_params", default=None,
                       help="known intrinsics in the model's order, e.g. \"fx,fy,cx,cy\" for "
                       "PINHOLE; bundle adjustment keeps them fixed")
    recon.add_argument("--rig_config_path", default=None,
                       help="rigs in COLMAP's rig_configurator JSON (image prefix per sensor, "
                       "known poses): one camera per folder, rigs and frames before matching")
    recon.add_argument("--matcher", default=None, choices=MATCHERS,
                       help="image pairs to match (default exhaustive)")
    recon.add_argument("--vocab_tree_path", default=None,
                       help="vocabulary tree file for --matcher vocabtree (never downloaded)")
    recon.add_argument("--num_threads", type=int, default=None, help="threads (-1: all cores)")
    _add_options_flags(recon)
    recon.add_argument("--demo", action="store_true",
                       help="reconstruct a synthetic scene rendered by pycolmap and print "
                       "its errors")
    recon.add_argument("--demo_num_images", type=int, default=None,
                       help=f"cameras of the demo scene, 4 to {MAX_DEMO_IMAGES} (default 10)")
    recon.set_defaults(func=_reconstruct)
    mapper = sub.add_parser(
        "mapper", help="the drop-in for `colmap global_mapper` on a database COLMAP made"
    )
    mapper.add_argument("--database_path", required=True, help="COLMAP database (never modified)")
    mapper.add_argument("--image_path", required=True, help="image folder (for point colours)")
    mapper.add_argument("--output_path", required=True, help="models go to OUTPUT_PATH/<k>/")
    _add_options_flags(mapper)
    mapper.set_defaults(func=_mapper)
    return parser


class _Terminated(Exception):
    """SIGTERM arrived (raised from the signal handler, so that cleanup code runs)."""


def _on_sigterm(signum: int, frame: object) -> None:
    raise _Terminated()


def _crash_log(exc: BaseException) -> Path:
    """Write the traceback of an unexpected error to a log file and return its path."""
    import tempfile
    import traceback

    handle, name = tempfile.mkstemp(prefix="colmap-sdr-error-", suffix=".log")
    with os.fdopen(handle, "w") as file:
        file.write(f"colmap-sdr {' '.join(sys.argv[1:])}\n\n")
        traceback.print_exception(type(exc), exc, exc.__traceback__, file=file)
    return Path(name)


def _os_error_text(exc: OSError) -> str:
    """One sentence for a file-system error: what could not be done to which path."""
    if exc.errno == errno.ENOSPC:
        # A copy names its source first and its destination, where the space ran out, second.
        where = exc.filename2 or exc.filename
        return (f"no space left on {where or 'the disk'}; free some space and run the same "
                "command again")
    what = exc.strerror or type(exc).__name__
    return f"{exc.filename}: {what.lower()}" if exc.filename else str(exc)


# What an interrupted run leaves: the output folder holds only the run's own files, which the
# same command takes up again without --overwrite (reconstruct from the features and matches
# its database already holds; mapper from the start, its database untouched).
_RESUME = ("run the same command again to go on (reconstruct resumes from the features and "
           "matches already in its database)")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, args.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    if args.command is None:
        parser.print_help()
        return 2
    if args.command == "demo":
        # The demo writes nothing, and its solve can stay in one long numerical call, where
        # a Python handler never runs: SIGTERM and Ctrl-C end it at once (the default action).
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        previous = signal.signal(signal.SIGTERM, signal.SIG_DFL)
    else:
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return int(args.func(args))
    except (ValueError, FileNotFoundError, ImportError, ReconstructionError) as exc:
        # A FileNotFoundError of the OS (an errno, no sentence of ours) is worded like the rest.
        text = (_os_error_text(exc) if isinstance(exc, OSError) and exc.errno is not None
                else str(exc))
        print(f"colmap-sdr: error: {text}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"colmap-sdr: error: {_os_error_text(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"colmap-sdr: interrupted (Ctrl-C); {_RESUME}", file=sys.stderr)
        return 130
    except _Terminated:
        print(f"colmap-sdr: terminated (SIGTERM); {_RESUME}", file=sys.stderr)
        return 143
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one sentence and a log
        print(f"colmap-sdr: error: unexpected {type(exc).__name__}: {exc}; the traceback is in "
              f"{_crash_log(exc)}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
