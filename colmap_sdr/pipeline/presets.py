"""Named option presets and TOML configuration files for ``colmap-sdr reconstruct`` and ``mapper``.

A preset is a nested dict of overrides of :class:`~colmap_sdr.pipeline.options.ReconstructOptions`
(hloc's ``confs`` pattern); ``configs/<name>.toml`` holds the same overrides as a file a user
can copy and edit. A configuration is applied on top of a preset, and command-line flags on top
of both.
"""

from __future__ import annotations

import copy
import dataclasses
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from ..core.options import check_tables, from_dict
from .options import MapperOptions, ReconstructOptions

PRESETS: dict[str, dict[str, Any]] = {
    # Every stage at its defaults: exhaustive matching, certified low-rank SDR, 5 BA rounds.
    "default": {},
    # Tens of images: every pair counts, so match guided by the epipolar geometry (measured on
    # templeSparseRing: 34 instead of 27 of its 35 verified pairs reach 30 inliers), keep weaker
    # pairs and refine longer.
    "small": {
        "matching": {"matcher": "exhaustive", "min_num_inliers": 15, "guided_matching": True},
        "mapper": {"refinement": {"ba_refinements": 8}, "view_graph": {"min_num_inliers": 20}},
    },
    # Hundreds of images and more: smaller images and fewer features for extraction and matching
    # time, only well-supported pairs, fewer and shorter bundle adjustments.
    "large": {
        "extraction": {"max_image_size_px": 1600, "max_num_features": 4096},
        "mapper": {
            "refinement": {"ba_refinements": 3, "ba_max_num_iterations": 50},
            "view_graph": {"min_num_inliers": 50},
        },
    },
}


def merge_options(base: Mapping[str, Any], override: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of two nested option dicts; ``override`` wins, tables merge key by key."""
    merged = copy.deepcopy(dict(base))
    for key, value in override.items():
        if isinstance(value, Mapping) and isinstance(merged.get(key), Mapping):
            merged[key] = merge_options(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def load_config(path: str | Path) -> dict[str, Any]:
    """Read a TOML configuration file into a nested dict.

    Raises
    ------
    FileNotFoundError
        No file at ``path``.
    ValueError
        The file is not valid TOML.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no configuration file at {path}")
    try:
        with path.open("rb") as file:
            return tomllib.load(file)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not UTF-8 text, so not a TOML file") from None


def _merged(preset: str, config: str | Path | None,
            overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """The preset, then the configuration file, then the overrides, as one nested dict.

    Each layer is checked for a value where a table belongs (``mapper = 5``) before it is
    merged: the merge would replace the table by it, or a later layer's table would replace it,
    and either way a key the user wrote would be dropped without a word.
    """
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} but expected one of {', '.join(PRESETS)}")
    values = PRESETS[preset]
    for layer in (load_config(config) if config is not None else None, overrides):
        if layer:
            check_tables(ReconstructOptions, layer)
            values = merge_options(values, layer)
    return values


def build_options(
    preset: str = "default",
    config: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> ReconstructOptions:
    """Options from a preset, then a TOML file, then explicit overrides (e.g. CLI flags).

    Parameters
    ----------
    preset : str
        A key of :data:`PRESETS`.
    config : str or Path, optional
        TOML file with tables ``[extraction]``, ``[matching]`` and ``[mapper]`` (the latter with
        ``[mapper.rotations]``, ``[mapper.locations]``, ... as :class:`MapperOptions` names them).
    overrides : mapping, optional
        Nested overrides applied last.

    Returns
    -------
    ReconstructOptions

    Raises
    ------
    ValueError
        Unknown preset, unknown table or key, or a bad value.

    Examples
    --------
    >>> build_options("large", overrides={"matching": {"matcher": "sequential"}}).matching.matcher
    'sequential'
    """
    return ReconstructOptions.from_dict(_merged(preset, config, overrides))


def build_mapper_options(
    preset: str = "default",
    config: str | Path | None = None,
    overrides: Mapping[str, Any] | None = None,
) -> MapperOptions:
    """The ``[mapper]`` part of :func:`build_options`, for ``colmap-sdr mapper``: the same
    preset and configuration file, ``overrides`` being of :class:`MapperOptions`. The other
    tables of the file are not for the mapper and are not read, but an unknown table is
    refused as by :func:`build_options`.

    Raises
    ------
    ValueError
        Unknown preset, unknown table or key, or a bad value of the mapper's options.
    """
    values = _merged(preset, config, {"mapper": overrides} if overrides else None)
    tables = [f.name for f in dataclasses.fields(ReconstructOptions)]
    unknown = sorted(set(values) - set(tables))
    if unknown:
        raise ValueError(f"unknown option {unknown[0]}; expected one of {tables}")
    return from_dict(MapperOptions, values.get("mapper", {}), "mapper.")


def reconstruct_flag_overrides(flags: Mapping[str, Any]) -> dict:
    """The command-line flags of ``reconstruct`` a user gave (``flags``: name -> value, None
    when not given), as nested option overrides; flags left out keep the config's."""
    tables = {
        "extraction": ("camera_model", "single_camera", "camera_params", "rig_config_path",
                       "num_threads"),
        "matching": ("matcher", "vocab_tree_path", "num_threads"),
    }
    overrides: dict = {}
    for table, names in tables.items():
        given = {name: flags[name] for name in names if flags.get(name) is not None}
        if given:
            overrides[table] = given
    mapper: dict = {}
    if flags.get("num_threads") is not None:
        mapper["num_threads"] = flags["num_threads"]
    if flags.get("camera_params") is not None:
        # Known intrinsics stay fixed in bundle adjustment (COLMAP's ba_refine_* off).
        mapper["refinement"] = {name: False for name in (
            "ba_refine_focal_length", "ba_refine_principal_point", "ba_refine_extra_params")}
    for key, value in mapper_flag_overrides(flags).items():
        # A table both set (refinement: --camera_params and a rig flag) gets both.
        mapper[key] = {**mapper.get(key, {}), **value} if isinstance(value, dict) else value
    if mapper:
        overrides["mapper"] = mapper
    return overrides


def mapper_flag_overrides(flags: Mapping[str, Any]) -> dict:
    """``scheduler`` (the distributed SDR's patches go to that Dask scheduler),
    ``random_seed``, ``use_prior_position`` and ``refine_sensor_from_rig`` (COLMAP's
    ``--GlobalMapper.*`` flags, 0 or 1) as overrides of the mapper's options."""
    overrides: dict = {}
    if flags.get("scheduler") is not None:
        overrides["distributed"] = {"executor": "dask", "scheduler_address": flags["scheduler"]}
    if flags.get("random_seed") is not None:
        overrides["random_seed"] = flags["random_seed"]
    if flags.get("use_prior_position") is not None:
        overrides["priors"] = {"use_priors": bool(flags["use_prior_position"])}
    if flags.get("refine_sensor_from_rig") is not None:
        overrides["refinement"] = {
            "ba_refine_sensor_from_rig": bool(flags["refine_sensor_from_rig"])}
    return overrides
