"""The results the mapper's stages hand on, in one module: each stage imports the types it
reads and returns from here, and this module imports no stage (COLMAP's global mapper hands one
set of maps from phase to phase; GTSfM keeps its stage products apart the same way).

In the order of the pipeline (seed Table 1): rotations, lines, parallel rigidity, each rigid
model's located centres (with its position priors and how far its location result can be
trusted), the refined models, and the mapper's report and result.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..core.rigs import RigCalibration, RigLayout
from ..core.status import Status
from ..locations import LocationResult
from ..locations.distributed import DistributedResult
from ..motion.rotations import RotationStop

if TYPE_CHECKING:
    import pycolmap

    from ..colmap.refinement_job import RefinedModel

__all__ = [
    "RotationStage",
    "LineStage",
    "RigidityStage",
    "ModelPriors",
    "LocatedModel",
    "LocationStage",
    "Conditioning",
    "RefinementStage",
    "ModelReport",
    "MapperReport",
    "MapperResult",
]


@dataclass(frozen=True)
class RotationStage:
    """Rotation averaging over every large enough connected part of the view graph."""

    rotations: np.ndarray  # (n, 3, 3) cam_from_world, one gauge per part; NaN where dropped
    kept_nodes: np.ndarray  # (k,) int64 nodes with a rotation
    inlier_edges: np.ndarray  # (m_kept,) int64 rows of ViewGraph.edges kept
    in_large_part: np.ndarray  # (n,) bool, node in a part of at least min_num_images images
    num_outlier_edges: int  # edges of those parts removed as rotation outliers
    status: Status  # of the largest part (its EVM passes and refinement)
    stop_reason: RotationStop  # of the largest part's EVM passes
    # The rig layout the rotations were averaged on (frames as the unknowns; unknown sensor
    # rotations estimated), None without rigs.
    rig: RigLayout | None = None


@dataclass(frozen=True)
class LineStage:
    """The non-degenerate pairwise lines, which the rigidity and location stages use."""

    edges: np.ndarray  # (m, 2) int64 node pairs of the non-degenerate lines
    directions: np.ndarray  # (m, 3) unit vectors along c_i - c_j (cheirality-signed)
    num_lines: int  # lines estimated, on the rotation-inlier edges
    num_degenerate: int  # of those, dropped as degenerate


@dataclass(frozen=True)
class RigidityStage:
    """The disjoint node sets to reconstruct, largest first: parallel rigid components of the
    line graph, or a whole connected part of the view graph that the lines split into small
    rigid pieces (its centres then come from the points alone)."""

    models: tuple[np.ndarray, ...]  # sorted node ids of each model
    component_sizes: tuple[int, ...]  # all maximal rigid components of the line graph
    # Per model, why the lines cannot locate it ("" for a rigid component; () for all "").
    unlocated_by_lines: tuple[str, ...] = ()

    def why_not_by_lines(self, index: int) -> str:
        return self.unlocated_by_lines[index] if index < len(self.unlocated_by_lines) else ""


@dataclass(frozen=True)
class ModelPriors:
    """The priors of one located model and what the location solve made of them."""

    nodes: np.ndarray  # (k,) view-graph nodes with a prior, sorted
    positions_m: np.ndarray  # (k, 3) in the priors' frame
    covariances_m2: np.ndarray  # (k, 3, 3), NaN where none
    rejected: np.ndarray  # (k,) bool: left out of the solve and of bundle adjustment
    residuals_m: np.ndarray  # (k,) distance from the solved centre, NaN where not solved
    status: Status | None = None  # of the location solve; None: too few priors to try
    message: str = ""

    @property
    def used(self) -> bool:
        """The model's centres were solved with the priors: they are metric, in their frame."""
        return self.status in (Status.SOLVED, Status.MAX_ITERATIONS)

    @property
    def kept(self) -> np.ndarray:
        return ~self.rejected


@dataclass(frozen=True)
class Conditioning:
    """How far one model's location result can be trusted."""

    # Second over first singular value of the centred centres: 0 on a line, 1 for a round
    # cloud (NaN with fewer than three cameras).
    collinearity: float
    problems: tuple[str, ...]  # empty when the centres are in general position and certified
    # The centres are in general position (not collinear, the lines not all parallel): a
    # problem, if any, is only that the solve did not finish or certify, so the centres are a
    # good start for solving them again.
    general_position: bool = True

    @property
    def ill_posed(self) -> bool:
        return bool(self.problems)


@dataclass(frozen=True)
class LocatedModel:
    """One rigid model's camera centres from the location stage."""

    nodes: np.ndarray  # (k,) sorted node ids located
    centres: np.ndarray  # (k, 3) their centres, sign fixed by the lines
    unlocated: np.ndarray  # node ids a distributed run left outside every usable patch
    result: LocationResult | DistributedResult
    # Share of the lines' scatter sum d d^T along its main axis: 1 when every line is parallel
    # (forward motion), about 1/2 or less for cameras around an object.
    line_alignment: float = float("nan")
    # Node ids of the rigid model left out before the solve as loosely fixed by the lines
    # (:func:`.stages.firm_cameras`), for resection.
    loose: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    # 90th percentile of the angles (degrees) between the model's lines and its centres'
    # baselines (:func:`colmap_sdr.locations.line_fit.line_residuals_deg`): how well the
    # located centres fit the lines.
    line_residual_p90_deg: float = float("nan")
    # The rotation from the rotations' frame to the centres' (identity, or the priors' frame
    # when position priors made the centres metric: :mod:`.prior_stage`), and those priors.
    frame_rotation: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    priors: ModelPriors | None = None
    # Why the SDR was not solved for this model (its centres are then solved from the points,
    # from a random start; ``result`` is a cheap LS start kept only for a failed positioning),
    # "" when it was.
    sdr_skipped: str = ""
    # How far the location result can be trusted, and whether the refinement therefore solves
    # the centres again from the points: decided by the stage that made the centres (the
    # location stage, or the prior stage when it replaced them; :func:`.conditioning.conditioned`).
    conditioning: Conditioning | None = None
    reposition: bool = False
    # The sensor poses of its rigs the refinement uses (None without rigs of several
    # sensors), metric when the frame solve fixed the scale from them (:mod:`.rig_stages`).
    rig_calibration: RigCalibration | None = None


@dataclass(frozen=True)
class LocationStage:
    """The located models to refine, the raw centres, and the cameras the stage left out."""

    models: tuple[LocatedModel, ...]  # those with at least min_num_images located cameras
    sdr_locations: dict[str, np.ndarray]  # image name -> centre, of every located camera
    left_out: dict[int, str]  # node -> reason


@dataclass(frozen=True)
class RefinementStage:
    """The output models, largest first, and the cameras bundle adjustment deregistered; each
    model's ``model_index`` is that of its located model in :attr:`LocationStage.models`."""

    models: tuple[RefinedModel, ...]
    left_out: dict[int, str]  # node -> reason, of located nodes no model holds
    registered: np.ndarray  # (k,) nodes registered in some model, sorted
    resection_tried: bool = False  # left-out images were offered to resection


@dataclass(frozen=True)
class ModelReport:
    """What the mapper did for one output model (one rigid component)."""

    index: int  # key of the model in MapperResult.reconstructions
    num_cameras_rigid: int  # cameras of the rigid component given to the SDR
    num_reg_images: int  # images registered in the final model
    num_resected: int  # of those, registered by resection after bundle adjustment
    num_points3D: int
    num_observations: int
    mean_reprojection_error_px: float
    location_method: str  # "sdr", "ls", "sdr-distributed", "rig" (frames of rigs) or "points"
    # Status name of the location solver (of the whole distributed SDR when distributed).
    location_status: str
    # (lambda_1 - lambda_2) / lambda_1 of T*: 1 means a tight relaxation (distributed: the
    # smallest over the patch SDRs).
    spectral_gap: float
    # Whether the low-rank SDR's optimality certificate held (distributed: for every patch).
    certified: bool | None
    num_lines: int  # pairwise lines inside the component
    # Patches of the distributed SDR (section 3); 0 when one SDR located the whole model.
    num_patches: int = 0
    # Registered images found in the image folder for the point colours (None: colours off).
    num_color_images: int | None = None
    # "good", or "suspect" when any of ``problems`` holds: no 3D points, a location solve that
    # did not end SOLVED (iteration limit, PARTIAL, numerical error, UNDETERMINED: lines that
    # do not fix the centres), an SDR whose optimality certificate failed, or centres that
    # disagree with the verified pairs (``baseline_disagreement_deg``). A suspect model is
    # written, but not reported like a good one.
    verdict: str = "good"
    problems: list[str] = dataclasses.field(default_factory=list)
    # Second over first singular value of the centred SDR centres (0: on a line).
    collinearity: float = float("nan")
    # What made the location result doubtful (nearly collinear centres, an unfinished or
    # uncertified solve), and whether the centres were then solved again from the points
    # (location_fallback "points"), which takes those problems off the verdict.
    location_problems: list[str] = dataclasses.field(default_factory=list)
    repositioned: bool = False
    # Median angle (deg) between the model's baselines and their verified pairs' two-view
    # translations (pipeline.mapper_report.baseline_disagreement_deg); NaN without such pairs.
    baseline_disagreement_deg: float = float("nan")
    # Its position priors (pipeline.mapper_report.prior_report): frame, rejected, residuals.
    priors: dict[str, Any] = dataclasses.field(default_factory=dict)
    # Its rigs of several sensors (pipeline.rig_report.rig_report): the calibration used, how
    # far bundle adjustment moved it, whether the model is metric; empty without rigs.
    rigs: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclass(frozen=True)
class MapperReport:
    """Counts per stage, diagnostics and timings of one mapper run (JSON-ready via to_dict)."""

    num_images: int  # images in the database
    num_verified_pairs: int  # view-graph edges read
    num_images_with_pairs: int
    num_rotation_nodes: int  # cameras kept by rotation averaging
    num_rotation_edges: int  # edges kept by rotation averaging
    rotation_outlier_edges: int  # edges removed as rotation outliers
    rotation_status: str  # Status name of the largest part's rotation averaging
    rotation_stop_reason: str  # why its outlier loop stopped (RotationStop name)
    num_lines: int  # lines estimated (on the rotation-inlier edges)
    num_degenerate_lines: int
    rigid_component_sizes: list[int]  # all maximal parallel rigid components, largest first
    num_models: int
    num_reg_images: int  # registered images over all models
    spectral_gap: float  # of the main model's SDR (NaN without a model)
    certified: bool | None  # of the main model's SDR
    mean_reprojection_error_px: float  # of the main model
    models: list[ModelReport]
    timings_s: dict[str, float]  # seconds per stage, and "total"
    left_out_images: list[dict[str, str]]  # {"image_name", "reason"} of images in no model
    # {"image_name", "model", "posed_by"} of every registered image; posed_by is the model's
    # location method ("sdr", "sdr-distributed", "ls", "points"), "resection", or "original"
    # for an image that repeats another (started at its original's pose, bundle-adjusted).
    posed_images: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    # The focal-length calibration of cameras without a prior before the view graph was read
    # (colmap.calibration.FocalCalibration.to_dict: status, per camera focal_before_px and
    # focal_after_px, pairs upgraded and rejected); empty when not asked for.
    focal_calibration: dict[str, Any] = dataclasses.field(default_factory=dict)
    # {"image_name", "duplicate_of"} of every image that repeats another's picture
    # (colmap.duplicates): left out of the global stages, registered by resection (beside the
    # image it repeats) where it can be.
    duplicate_images: list[dict[str, str]] = dataclasses.field(default_factory=list)
    # Sentences for the user beside the verdicts: copies left out, colours from too few images.
    warnings: list[str] = dataclasses.field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (json.dump-able)."""
        return dataclasses.asdict(self)


@dataclass
class MapperResult:
    """The models, the report and the raw SDR camera centres."""

    reconstructions: dict[int, pycolmap.Reconstruction]  # model index -> reconstruction
    report: MapperReport
    # Image name -> camera centre from the location stage before bundle adjustment (its own
    # scale and frame per model, sign fixed by cheirality).
    sdr_locations: dict[str, np.ndarray]
