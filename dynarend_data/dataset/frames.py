"""One synchronised frame of an episode in memory: :class:`SyncedFrame`.

Ingest sources produce it (:mod:`dynarend_data.ingest.types` re-exports it) and
:meth:`dynarend_data.dataset.episodes.EpisodeReader.frame` returns it, so it lives here, below both.
Conventions: ``T_base_cam`` maps camera (OpenCV) coordinates into the robot base frame; depth is z-depth in metres,
float32, 0 = no measurement; quaternions ``xyzw``; times integer nanoseconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SyncedFrame"]


@dataclass(frozen=True)
class SyncedFrame:
    """Everything of one episode frame, resampled onto one time.

    Attributes:
        t_ns: the frame's time (the reference stream's stamp, or the fixed-rate grid time).
        rgb: camera name -> (H, W, 3) uint8 RGB.
        depth_m: camera name -> (H, W) float32 metres, 0 = no measurement (cameras with depth only).
        T_base_cam: camera name -> (4, 4) pose, for moving cameras only.
        joint_pos: (J,) float64 radians, or None for recordings without joint states.
        joint_vel: (J,) float64 rad/s, or None.
        ee_pose: (7,) float64 xyz + quat xyzw in the base frame, or None.
        gripper_open: True / False, or None when unknown.
    """

    t_ns: int
    rgb: dict[str, np.ndarray] = field(default_factory=dict)
    depth_m: dict[str, np.ndarray] = field(default_factory=dict)
    T_base_cam: dict[str, np.ndarray] = field(default_factory=dict)
    joint_pos: np.ndarray | None = None
    joint_vel: np.ndarray | None = None
    ee_pose: np.ndarray | None = None
    gripper_open: bool | None = None
