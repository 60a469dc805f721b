"""colmap-sdr: global structure from motion by the semidefinite relaxation of
Ozyesil, Singer & Basri, "Stable Camera Motion Estimation Using Convex Programming" (2015).

The public names load lazily (PEP 562): ``import colmap_sdr`` is cheap, and importing the
numerical core (``colmap_sdr.core``, ``colmap_sdr.motion``, ``colmap_sdr.locations``) never loads
pycolmap. See ``docs/architecture.md`` for the layout.
"""

from __future__ import annotations

import importlib

# Python's zlib before pycolmap, whichever of the package's modules imports pycolmap first:
# pycolmap's extension exports the zlib functions of its own build (deflate, inflate, ...), and
# in a process that loads it before the system's libz, Pillow's PNG encoder (matplotlib's
# savefig, the report's cameras.png) binds to them and corrupts the heap ("corrupted size vs.
# prev_size", SIGABRT; pycolmap 4.2.1, Pillow 13.0.0). tests/test_layout.py checks it.
import zlib  # noqa: F401
from typing import TYPE_CHECKING, Any

from .version import __version__

# Public name -> module that defines it, in the order of the seed's Table 1.
_PUBLIC = {
    "Status": "core.status",
    "ReconstructionError": "errors",
    "nrmse": "core.metrics",
    "ViewGraph": "core.view_graph",
    # images and database (pycolmap)
    "ExtractionOptions": "colmap.feature_options",
    "MatchingOptions": "colmap.feature_options",
    "ViewGraphOptions": "colmap.database",
    "read_view_graph": "colmap.database",
    # camera motion
    "RotationOptions": "motion.rotations",
    "RotationResult": "motion.rotations",
    "RotationStop": "motion.rotations",
    "OutlierRule": "motion.rotations",
    "RotationRefineOptions": "motion.rotations",
    "RobustLoss": "motion.rotations",
    "estimate_rotations": "motion.rotations",
    "LineOptions": "motion.lines",
    "LineResult": "motion.lines",
    "LineSolver": "motion.lines",
    "estimate_lines": "motion.lines",
    "is_parallel_rigid": "motion.rigidity",
    "maximal_rigid_components": "motion.rigidity",
    "parallel_rigidity_matrix": "motion.rigidity",
    # locations
    "AdmmOptions": "locations.problem",
    "LocationOptions": "locations.problem",
    "LocationProblem": "locations.problem",
    "LocationResult": "locations.problem",
    "LowRankOptions": "locations.problem",
    "estimate_locations": "locations.estimate",
    "DistributedOptions": "locations.distributed",
    "DistributedResult": "locations.distributed",
    "estimate_locations_distributed": "locations.distributed",
    # pipeline
    "MapperOptions": "pipeline.options",
    "ReconstructOptions": "pipeline.options",
    "MapperReport": "pipeline.results",
    "MapperResult": "pipeline.results",
    "global_mapping": "pipeline.mapper",
    "run_mapper": "pipeline.mapper",
    "map_database": "pipeline.reconstruct",
    "reconstruct": "pipeline.reconstruct",
    # evaluation
    "CameraPoses": "evaluation.poses",
    "EvaluationResult": "evaluation.evaluate",
    "evaluate_reconstruction": "evaluation.evaluate",
    "load_reference": "evaluation.poses",
}

__all__ = sorted(_PUBLIC) + ["__version__"]


def __getattr__(name: str) -> Any:
    if name not in _PUBLIC:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


if TYPE_CHECKING:  # static checkers and IDEs see the names eagerly
    from .colmap.database import ViewGraphOptions, read_view_graph
    from .colmap.feature_options import ExtractionOptions, MatchingOptions
    from .core.metrics import nrmse
    from .core.status import Status
    from .core.view_graph import ViewGraph
    from .errors import ReconstructionError
    from .evaluation.evaluate import EvaluationResult, evaluate_reconstruction
    from .evaluation.poses import CameraPoses, load_reference
    from .locations.distributed import DistributedOptions, DistributedResult, estimate_locations_distributed
    from .locations.estimate import estimate_locations
    from .locations.problem import AdmmOptions, LocationOptions, LocationProblem, LocationResult, LowRankOptions
    from .motion.lines import LineOptions, LineResult, LineSolver, estimate_lines
    from .motion.rigidity import is_parallel_rigid, maximal_rigid_components, parallel_rigidity_matrix
    from .motion.rotations import (
        OutlierRule,
        RobustLoss,
        RotationOptions,
        RotationRefineOptions,
        RotationResult,
        RotationStop,
        estimate_rotations,
    )
    from .pipeline.mapper import global_mapping, run_mapper
    from .pipeline.options import MapperOptions, ReconstructOptions
    from .pipeline.reconstruct import map_database, reconstruct
    from .pipeline.results import MapperReport, MapperResult
