"""Configuration of the synthetic generator (frozen, validated at construction, touches no disk)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from dynarend_data.formats.base import Frozen

FIXED_CAMERA_NAMES = ("front", "left_shoulder", "right_shoulder", "overhead")


class RealismConfig(Frozen):
    """Imperfections of real recordings, all off by default (an ideal recording).

    Attributes:
        depth_noise_std_m: standard deviation of depth noise at 1 m; it grows with z**2 as for structured light and
            time-of-flight sensors.
        depth_hole_fraction: fraction of pixels (in blobs) with no depth measurement.
        depth_edge_holes: drop depth at depth discontinuities (as real sensors do).
        distortion: record images through a plumb_bob lens distortion (camera_info carries the coefficients).
        jitter_ms: standard deviation of each camera frame's stamp around its nominal time.
        clock_offset_ms: offset of each camera's clock relative to the robot's, in camera order; cameras past the
            list's end have offset 0. A stream recorded with an offset is stamped ``t_true + offset``.
        drop_rate: probability that a camera frame is dropped (never the first or last frame).
        joint_noise_std: standard deviation of the noise on recorded joint velocities (rad/s); positions get
            this times 1e-2 s. Applies to the recorded joint states (``SyntheticEpisode.robot``), not to the
            ground truth (``robot_state_at``).
    """

    depth_noise_std_m: float = Field(0.0, ge=0.0, le=0.1)
    depth_hole_fraction: float = Field(0.0, ge=0.0, le=0.9)
    depth_edge_holes: bool = False
    distortion: bool = False
    jitter_ms: float = Field(0.0, ge=0.0, le=20.0)
    clock_offset_ms: tuple[float, ...] = ()
    drop_rate: float = Field(0.0, ge=0.0, le=0.5)
    joint_noise_std: float = Field(0.0, ge=0.0, le=0.5)

    @classmethod
    def realistic(cls) -> RealismConfig:
        """A preset with every imperfection on at magnitudes seen on real RGB-D rigs."""
        return cls(
            depth_noise_std_m=0.002,
            depth_hole_fraction=0.03,
            depth_edge_holes=True,
            distortion=True,
            jitter_ms=2.0,
            clock_offset_ms=(0.0, 30.0),
            drop_rate=0.03,
            joint_noise_std=0.01,
        )


class SynthConfig(Frozen):
    """A synthetic episode of one task: scene, cameras, robot script and recording rates.

    The base frame is the RLBench world frame (table top at z = 0.75 m, inside the PerAct/RVT workspace
    x [-0.3, 0.7], y [-0.5, 0.5], z [0.6, 1.6]).

    Attributes:
        seed: everything (object placement, noise, drops) is a deterministic function of the seed.
        duration_s: episode length.
        width: image width in pixels.
        height: image height in pixels.
        num_cameras: fixed cameras, taken in order from front, left_shoulder, right_shoulder, overhead.
        wrist_camera: add a camera named ``wrist`` that moves with the end effector.
        camera_rate_hz: nominal camera frame rate.
        robot_rate_hz: rate of robot state (joint states, end-effector tf).
        hfov_deg: horizontal field of view of every camera.
        num_distractors: objects besides the one picked and the place target.
        realism: imperfections of a real recording.
        layout: the task family (``dynarend synth --task``): ``pick_and_place`` (a cube onto a pad, the default),
            ``stack`` (a block onto another), ``push`` (a puck onto a target disc) or ``open_box`` (slide a box's
            lid open by its handle); see :mod:`dynarend_data.synthetic.tasks`.
        episode_id: name of the episode; default ``synth_<seed>``.
        driver_layout: ROS topic layout of the recording: ``dynarend`` (default), or the topics, encodings, frames
            and extrinsics of an RGB-D driver (``realsense-ros``, ``realsense-ros-unaligned``, ``azure-kinect``,
            ``orbbec``, ``plain``; see :data:`dynarend_data.synthetic.writers.ros.DRIVER_LAYOUTS`), or ``librealsense``:
            the ``.bag`` the RealSense Viewer records (one D435-like camera at the first fixed camera, no robot; see
            :mod:`dynarend_data.synthetic.writers.librealsense`; formats ros1, ros2-mcap, ros2-sqlite).
    """

    seed: int = 0
    duration_s: float = Field(10.0, ge=2.0, le=600.0)
    width: int = Field(320, ge=16, le=4096)
    height: int = Field(240, ge=16, le=4096)
    num_cameras: int = Field(2, ge=1, le=4)
    wrist_camera: bool = False
    camera_rate_hz: float = Field(30.0, gt=0.0, le=240.0)
    robot_rate_hz: float = Field(100.0, gt=0.0, le=2000.0)
    hfov_deg: float = Field(60.0, gt=10.0, lt=150.0)
    num_distractors: int = Field(3, ge=0, le=8)
    realism: RealismConfig = RealismConfig()
    episode_id: str | None = None
    depth_far_m: float = Field(4.0, gt=0.1, description="depth beyond this (m) reads 0 (no measurement), as a sensor")
    layout: Literal["pick_and_place", "stack", "push", "open_box"] = "pick_and_place"
    driver_layout: Literal[
        "dynarend", "realsense-ros", "realsense-ros-unaligned", "azure-kinect", "orbbec", "plain", "librealsense"
    ] = "dynarend"

    @model_validator(mode="after")
    def _check(self) -> SynthConfig:
        if self.robot_rate_hz < self.camera_rate_hz:
            raise ValueError(
                f"robot_rate_hz ({self.robot_rate_hz}) must be at least camera_rate_hz ({self.camera_rate_hz})"
            )
        return self

    @property
    def name(self) -> str:
        """The episode id."""
        return self.episode_id or f"synth_{self.seed:04d}"

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Names of all cameras, fixed ones first, then ``wrist`` when enabled."""
        names = FIXED_CAMERA_NAMES[: self.num_cameras]
        return (*names, "wrist") if self.wrist_camera else names
