"""Multi-camera rigs as the numerical stages see them: which frame (capture instant) each
view-graph node belongs to, and where its sensor sits on the rig.

COLMAP poses a frame, not an image: image i of frame f taken by sensor s has
cam_from_world = sensor_from_rig(s) * rig_from_world(f), so with R_s, t_s the sensor's pose in
the rig and R_f, c_f the frame's rotation and centre,

    R_i = R_s R_f,    c_i = c_f + R_f^T o_s,    o_s = -R_s^T t_s

(o_s is the sensor's centre in rig coordinates). A database without rigs has one sensor per
frame at the rig's origin: R_s = I, o_s = 0, one frame per image.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RigLayout:
    """Per view-graph node, its frame and its sensor's pose in that frame's rig.

    ``frames[k]`` numbers node k's frame 0 .. num_frames - 1 (in COLMAP frame id order);
    ``sensor_rotations[k]`` is R_s (cam_from_rig) and ``sensor_centres[k]`` o_s of its sensor;
    ``known[k]`` says the database gives that pose (a rig's reference sensor always: it is
    the rig's frame); where it does not, R_s = I and o_s = 0 until estimated.
    ``sensor_ids[k]`` is the COLMAP camera (sensor) id.
    """

    frames: np.ndarray  # (n,) int64
    sensor_rotations: np.ndarray  # (n, 3, 3) float64
    sensor_centres: np.ndarray  # (n, 3) float64
    known: np.ndarray  # (n,) bool
    sensor_ids: np.ndarray  # (n,) int64

    def __post_init__(self) -> None:
        n = self.frames.shape[0]
        for name, shape in (("sensor_rotations", (n, 3, 3)), ("sensor_centres", (n, 3)),
                            ("known", (n,)), ("sensor_ids", (n,))):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name}.shape={getattr(self, name).shape} but expected {shape}")
        if n and (self.frames.min() < 0 or np.unique(self.frames).size != self.frames.max() + 1):
            raise ValueError("frames must number the frames 0 .. num_frames - 1")

    @classmethod
    def single_images(cls, num_nodes: int, sensor_ids: np.ndarray | None = None) -> RigLayout:
        """One frame per node, every sensor at its rig's origin (no rig)."""
        return cls(frames=np.arange(num_nodes, dtype=np.int64),
                   sensor_rotations=np.repeat(np.eye(3)[None], num_nodes, axis=0),
                   sensor_centres=np.zeros((num_nodes, 3)),
                   known=np.ones(num_nodes, dtype=bool),
                   sensor_ids=(np.zeros(num_nodes, dtype=np.int64) if sensor_ids is None
                               else np.asarray(sensor_ids, dtype=np.int64)))

    @property
    def num_frames(self) -> int:
        return int(self.frames.max()) + 1 if self.frames.size else 0

    @property
    def has_rigs(self) -> bool:
        """Whether some frame holds more than one node."""
        return self.num_frames < self.frames.size

    def frame_rotations(self, rotations: np.ndarray) -> np.ndarray:
        """R_f = R_s^T R_i of each node's rotation (n, 3, 3): its frame's rotation as that node
        reads it."""
        return np.einsum("kba,kbc->kac", self.sensor_rotations, rotations)

    def offsets(self, rotations: np.ndarray) -> np.ndarray:
        """R_f^T o_s (n, 3): each node's centre minus its frame's, in world coordinates, from the
        nodes' rotations R_i (so R_f^T o_s = R_i^T R_s o_s)."""
        in_camera = np.einsum("kab,kb->ka", self.sensor_rotations, self.sensor_centres)
        return np.einsum("kba,kb->ka", rotations, in_camera)


@dataclass(frozen=True)
class RigCalibration:
    """The sensor poses a model is refined with: per sensor (COLMAP camera id) of its rigs
    with several sensors, cam_from_rig as a rotation and a translation, whether the mapper
    estimated it (the database leaves it unknown) and so refines it; and whether the model is
    metric, its scale fixed by the known poses (no pose estimated, some sensor off the rig's
    origin)."""

    sensor_ids: np.ndarray  # (s,) int64
    rotations: np.ndarray  # (s, 3, 3) cam_from_rig
    translations: np.ndarray  # (s, 3) cam_from_rig
    estimated: np.ndarray  # (s,) bool
    metric: bool

    @classmethod
    def of_layout(cls, layout: RigLayout, nodes: np.ndarray, *, metric: bool,
                  estimated: np.ndarray | None = None) -> RigCalibration:
        """The calibration of the sensors of ``nodes`` as ``layout`` holds it; ``estimated``
        (per node of ``nodes``) marks the poses the caller estimated (default: those
        ``layout`` does not know)."""
        sensors, first = np.unique(layout.sensor_ids[nodes], return_index=True)
        rows = nodes[first]
        rotations = layout.sensor_rotations[rows]
        return cls(sensor_ids=sensors.astype(np.int64), rotations=rotations,
                   translations=-np.einsum("kab,kb->ka", rotations, layout.sensor_centres[rows]),
                   estimated=(~layout.known[rows] if estimated is None
                              else np.asarray(estimated, dtype=bool)[first]),
                   metric=metric)
