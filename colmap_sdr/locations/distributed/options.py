"""Options of the distributed SDR (:func:`.estimate.estimate_locations_distributed`) and the
least overlap of two patches, in a module of their own: every stage of the package reads them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ...core.options import Options, check_bool, check_number, check_positive
from ..problem import LocationOptions

# A patch needs at least two nodes shared with a neighbour (Proposition 3.1) and enough nodes of
# its own for a meaningful SDR; a single edge is rigid but carries no scale information.
MIN_OVERLAP = 2


@dataclass(kw_only=True)
class DistributedOptions(Options):
    """Options of :func:`~.estimate.estimate_locations_distributed`."""

    max_patch_size: int = 150  # N_max of section 3.1: the most nodes in one patch SDR
    # Parts of at most this fraction of max_patch_size stop being bisected and are extended by
    # their best-connected neighbours; the rest of the budget is overlap with other patches.
    core_fraction: float = 0.5
    min_patch_size: int = 4  # rigid components with fewer nodes are not used as patches
    # A disconnected patch graph G_P (section 3.1): "extend" grows the patches outside its main
    # component by their 1-hop neighbourhoods until G_P is connected (falling back to "largest"
    # when that stops helping); "largest" keeps the component covering most nodes at once.
    disconnected_patch_graph: Literal["extend", "largest"] = "extend"
    max_extension_rounds: int = 3  # 1-hop extensions tried before falling back to "largest"
    # Components of G_P that stay apart after the remedy are stitched each on its own, in a
    # frame of its own (``DistributedResult.components``; the mapper makes each a model), not
    # dropped. Measured on a 500-frame synthetic street: an 85-camera street segment sharing
    # one camera with the rest.
    separate_components: bool = True
    local: LocationOptions = field(default_factory=LocationOptions)  # SDR (2.6) per patch
    # Where the patch SDRs run; "dask" needs scheduler_address or the client argument of
    # estimate_locations_distributed, and dask installed (pip install "colmap-sdr[dask]").
    executor: Literal["process", "dask", "serial"] = "process"
    num_workers: int | None = None  # process pool size; None: all cores
    scheduler_address: str | None = None  # Dask scheduler, e.g. "tcp://host:8786"
    max_retries: int = 2  # resubmissions of a patch whose worker raised or was lost
    # BLAS/OpenMP threads inside one patch SDR. The executor already runs one patch per core;
    # letting every worker's BLAS spawn a thread per core as well oversubscribes the machine
    # (measured: n = 1000, 19 patches, 2 cores: 72.5 s with the BLAS default, 12.0 s with 1).
    # None leaves the libraries' own setting.
    threads_per_patch: int | None = 1
    show_progress: bool = True  # tqdm bar over the patch SDRs
    random_seed: int = 0  # seeds the k-means of the spectral bisection
    stitch_tolerance: float = 1e-8  # Clarabel's gap and feasibility tolerances for (3.3)
    # The patches' signs: "lines", each patch's by its own lines' majority when the lines are
    # signed (the mapper's are, by cheirality; otherwise "evm" is used); "evm", section 3.2's
    # pairwise registrations synchronised over the patch graph (signs.py says why not default).
    patch_signs: Literal["lines", "evm"] = "lines"
    # A patch whose SDR did not end SOLVED is cut by the partition again at half its size and
    # its smaller patches solved in its place (splitting.py says why), up to this many times
    # over; what is still unfinished then is stitched as it is. 0: never.
    max_split_depth: int = 2

    def __post_init__(self) -> None:
        check_number(self, "max_patch_size", low=2 * MIN_OVERLAP, integer=True)
        check_number(self, "core_fraction", low=0, high=1, low_open=True, high_open=True)
        check_number(self, "min_patch_size", low=3, integer=True)
        check_number(self, "max_extension_rounds", "max_retries", "max_split_depth", low=0,
                     integer=True)
        check_number(self, "num_workers", "threads_per_patch", low=1, integer=True, optional=True)
        check_bool(self, "show_progress", "separate_components")
        check_positive(self, "stitch_tolerance")
