"""The in-memory synthetic episode: what the generator produces and the writers serialise.

The writers (ROS1, ROS2, MCAP, RLBench) read only what is declared here.

Conventions: ``T_a_b`` maps coordinates in frame b into frame a; cameras are OpenCV (x right, y down, z forward);
quaternions are ``xyzw``; depth is z-depth in metres, 0 = no measurement; times are integer nanoseconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from dynarend_data.geometry.cameras import CameraIntrinsics


@dataclass(frozen=True)
class CameraSpec:
    """One simulated RGB-D camera (colour and depth registered: same pixels, same intrinsics).

    Attributes:
        name: camera name, e.g. ``front``; ROS topics are ``/<name>/color/image_raw`` etc.
        intrinsics: pinhole intrinsics and distortion of the recorded images.
        T_base_cam: (4, 4) pose of a fixed camera in the robot base frame, or None for a wrist camera.
        T_ee_cam: (4, 4) pose of a wrist camera in the end-effector frame, or None for a fixed camera.
        rate_hz: nominal frame rate.
        near: near clipping plane in metres (used by the RLBench writer's depth normalisation).
        far: far clipping plane in metres; depth beyond it is recorded as 0 (no measurement).
    """

    name: str
    intrinsics: CameraIntrinsics
    T_base_cam: np.ndarray | None
    T_ee_cam: np.ndarray | None
    rate_hz: float
    near: float = 0.01
    far: float = 4.0

    @property
    def is_wrist(self) -> bool:
        """True for a camera that moves with the end effector."""
        return self.T_ee_cam is not None

    @property
    def optical_frame(self) -> str:
        """The tf frame id of the camera's optical frame (REP 103 ``*_color_optical_frame``)."""
        return f"{self.name}_color_optical_frame"


@dataclass(frozen=True)
class CameraFrame:
    """One rendered camera frame.

    Attributes:
        camera: camera name.
        index: index in the camera's nominal frame sequence (dropped frames leave gaps).
        t_ns: header stamp as recorded: true capture time plus the stream's clock offset and jitter.
        t_true_ns: true capture time on the robot clock (the scene is rendered at this time).
        rgb: (H, W, 3) uint8, RGB order.
        depth_m: (H, W) float32 z-depth in metres, 0 = no measurement (after noise/holes when enabled).
        object_id: (H, W) int32 id of the object seen at each pixel, 0 = nothing (RLBench-style mask).
        T_base_cam: (4, 4) pose of the camera at ``t_true_ns``.
    """

    camera: str
    index: int
    t_ns: int
    t_true_ns: int
    rgb: np.ndarray
    depth_m: np.ndarray
    object_id: np.ndarray
    T_base_cam: np.ndarray


@dataclass(frozen=True)
class RobotTrajectory:
    """Robot state sampled at the robot rate, on the robot clock (no offset, no jitter).

    Attributes:
        t_ns: (N,) int64 sample times.
        joint_names: the 7 arm joint names (``panda_joint1`` .. ``panda_joint7``).
        joint_pos: (N, 7) float64 radians.
        joint_vel: (N, 7) float64 rad/s (exact derivatives of ``joint_pos``).
        finger_pos: (N, 2) float64 metres, position of each finger joint (0.04 = open).
        ee_pose: (N, 7) float64 end-effector pose in the base frame, xyz + quaternion xyzw.
        ee_vel: (N, 3) float64 end-effector linear velocity in m/s.
        gripper_open: (N,) bool, the commanded gripper state.
    """

    t_ns: np.ndarray
    joint_names: tuple[str, ...]
    joint_pos: np.ndarray
    joint_vel: np.ndarray
    finger_pos: np.ndarray
    ee_pose: np.ndarray
    ee_vel: np.ndarray
    gripper_open: np.ndarray

    @property
    def finger_names(self) -> tuple[str, str]:
        """Names of the two finger joints as published in ``/joint_states``."""
        return ("panda_finger_joint1", "panda_finger_joint2")


@dataclass(frozen=True)
class KeyframeEvent:
    """A ground-truth keyframe event: the robot came to rest, the gripper changed, or the episode ended.

    Attributes:
        t_ns: time of the event on the robot clock.
        kind: ``stop`` (start of a dwell phase), ``gripper`` (gripper command changed) or ``end``.
    """

    t_ns: int
    kind: str


@dataclass(frozen=True)
class EpisodeMeta:
    """What an episode is, independent of how it is serialised."""

    episode_id: str
    seed: int
    instruction: str
    duration_s: float
    base_frame: str = "panda_link0"
    ee_frame: str = "panda_hand"
    keyframe_events: tuple[KeyframeEvent, ...] = field(default_factory=tuple)
    clock_offset_ns: dict[str, int] = field(default_factory=dict)


class SyntheticEpisodeLike(Protocol):
    """What the writers need from a synthetic episode. Frames are rendered lazily, in time order."""

    @property
    def meta(self) -> EpisodeMeta:
        """What the episode is."""
        ...

    @property
    def cameras(self) -> tuple[CameraSpec, ...]:
        """The cameras, fixed ones first."""
        ...

    @property
    def robot(self) -> RobotTrajectory:
        """Robot state at the robot rate."""
        ...

    def camera_frames(self) -> Iterator[CameraFrame]:
        """Yield every recorded frame of every camera, ordered by ``t_true_ns`` (ties by camera order)."""
        ...

    def frames_at(self, t_true_ns: int) -> dict[str, CameraFrame]:
        """Render every camera at one true time, with no dropping or jitter (used by the RLBench writer)."""
        ...

    def robot_state_at(self, t_true_ns: int) -> dict[str, np.ndarray]:
        """Robot state interpolated at ``t_true_ns``: keys as the :class:`RobotTrajectory` fields."""
        ...
