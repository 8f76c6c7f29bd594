"""What every ingest source hands to the episode writer: camera descriptions and synchronised frames.

A source (ROS bag / MCAP through the synchroniser, or an RLBench folder, which is synchronous already) produces a
:class:`SourceEpisode`: static facts (cameras with calibration, robot joint names, instruction) plus an iterator of
:class:`SyncedFrame` in time order. Frames are produced one at a time so memory stays bounded by a few frames.

Conventions: ``T_base_cam`` maps camera (OpenCV) coordinates into the robot base frame; depth is z-depth in metres,
float32, 0 = no measurement; quaternions ``xyzw``; times integer nanoseconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from dynarend_data.dataset.frames import SyncedFrame as SyncedFrame  # re-exported: ingest sources produce it

if TYPE_CHECKING:
    from dynarend_data.geometry.cameras import CameraIntrinsics


@dataclass(frozen=True)
class DepthRegistration:
    """Which depth-to-colour extrinsic put a camera's depth images onto its colour pixels, and where it came from.

    Attributes:
        source: ``driver`` (registered by the driver: same size, intrinsics and frame), ``topic`` (the map's
            ``depth_to_color`` topic), ``librealsense`` (the recording's per-stream ``tf/<ref>`` extrinsics), ``tf``
            (the tf tree), ``calibration`` (a --calib file's pose) or ``assumed_aligned`` (``assume_aligned: true``).
        detail: the topic(s), frames or file it was read from.
        T_color_depth: (4, 4) maps depth-camera coordinates into colour-camera coordinates (identity when aligned).
    """

    source: str
    detail: str
    T_color_depth: np.ndarray


@dataclass(frozen=True)
class CameraInfo:
    """One camera of an episode as ingest resolved it.

    Attributes:
        name: camera name (``front``, ``wrist``, ...).
        intrinsics: intrinsics of the RGB images as they will be stored (after undistortion when asked).
        T_base_cam: (4, 4) pose of a fixed camera in the base frame; None for a moving camera, whose per-frame poses
            come in :attr:`SyncedFrame.T_base_cam`.
        has_depth: whether frames carry a depth image (registered to the RGB image: same size and intrinsics).
        depth_registration: how the depth was put onto the RGB pixels (None without depth, or when not known).
        pose_rotation_deviation: the largest ``max |R^T R - I|`` of the rotations the pose was composed of, as the
            recording or a calibration file gave them (float32 values, printed matrices), re-orthonormalised away
            (``se3.orthonormalize``); 0 for quaternions.
    """

    name: str
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray | None
    has_depth: bool = True
    depth_registration: DepthRegistration | None = None
    pose_rotation_deviation: float = 0.0

    @property
    def moving(self) -> bool:
        """True for a camera whose pose changes per frame (e.g. a wrist camera)."""
        return self.T_base_cam is None


@dataclass(frozen=True)
class StreamReport:
    """Synchronisation figures of one input stream (camera image, depth, joint states, ...)."""

    seen: int
    kept: int
    dropped: int
    max_offset_ms: float
    median_offset_ms: float
    clock_offset_ms: float = 0.0
    kind: str | None = None  # "image" or "state"; None where the reader does not say
    clock_offset_corrected: bool = False


@dataclass
class SourceEpisode:
    """A recording ready to be written as an episode.

    Attributes:
        episode_id: the episode's id in the dataset.
        source_path: the recording (file or folder).
        source_kind: ``ros1``, ``ros2``, ``mcap`` or ``rlbench``.
        cameras: the cameras, in a stable order.
        joint_names: names of the joints in :attr:`SyncedFrame.joint_pos` (empty without joint states).
        frame_count: number of frames :attr:`frames` will yield.
        frame_rate_hz: nominal rate of the frames.
        frames: iterator of the synchronised frames (consumed once).
        instruction: the language instruction, "" when none.
        base_frame: name of the robot base frame.
        ee_frame: name of the end-effector frame.
        sync: stream name -> synchronisation report.
        warnings: things a person should know (e.g. a clock offset larger than the matching tolerance).
        keyframe_markers_ns: manual keyframe markers (times on the frames' clock), for the keyframe stage.
    """

    episode_id: str
    source_path: str
    source_kind: str
    cameras: list[CameraInfo]
    joint_names: list[str]
    frame_count: int
    frame_rate_hz: float
    frames: Iterator[SyncedFrame]
    instruction: str = ""
    base_frame: str = "base"
    ee_frame: str = "ee"
    sync: dict[str, StreamReport] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    keyframe_markers_ns: list[int] = field(default_factory=list)
