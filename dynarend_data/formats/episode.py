"""``DATASET/episodes/<id>/episode.json``: what one episode holds and how to read its Zarr store."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from dynarend_data.formats.base import Frozen, Manifest
from dynarend_data.formats.common import CameraCalibration, Transform


class DepthToColor(Frozen):
    """The depth-to-colour extrinsic ingest registered a camera's depth images with, and where it came from."""

    source: Literal["driver", "topic", "librealsense", "tf", "calibration", "assumed_aligned"] = Field(
        description="driver: already registered (same size, intrinsics and frame); topic: the map's depth_to_color; "
        "librealsense: the bag's per-stream tf/<ref> extrinsics; tf: the tf tree; calibration: a --calib file; "
        "assumed_aligned: assume_aligned: true in the topic map"
    )
    detail: str = Field("", description="the topic(s), frames or file it was read from")
    T_color_depth: Transform = Field(description="maps depth-camera coordinates into colour-camera coordinates")


class EpisodeCamera(Frozen):
    """A camera of the episode.

    Fixed cameras have ``T_base_cam``; moving ones (a wrist camera) store per-frame poses in the Zarr store under
    ``poses_key`` and leave ``T_base_cam`` null.
    """

    calibration: CameraCalibration
    T_base_cam: Transform | None = None
    poses_key: str | None = Field(None, description="Zarr array (T, 4, 4) of per-frame T_base_cam")
    depth_scale: float = Field(0.001, gt=0, description="metres per depth unit in the uint16 depth array")
    rgb_key: str
    depth_key: str | None = None
    depth_to_color: DepthToColor | None = Field(None, description="how the depth was put onto the colour pixels")
    pose_rotation_deviation: float = Field(
        0.0, ge=0, description="largest max |R^T R - I| of the pose's rotations as given (float32 values, printed "
        "matrices in a calibration file), re-orthonormalised (SVD) on ingest; 0 for quaternions"
    )

    @model_validator(mode="after")
    def _pose(self) -> EpisodeCamera:
        if (self.T_base_cam is None) == (self.poses_key is None):
            raise ValueError("expected exactly one of T_base_cam (fixed camera) or poses_key (moving camera)")
        return self


class StreamSync(Frozen):
    """How one stream was synchronised to the episode's frame times."""

    seen: int = Field(ge=0, description="messages of the stream in the recording")
    kept: int = Field(ge=0, description="distinct messages used by at least one frame")
    dropped: int = Field(ge=0, description="messages no frame used")
    max_offset_ms: float = Field(ge=0, description="largest |stamp - frame time| of the messages used")
    median_offset_ms: float = Field(0.0, ge=0, description="median |stamp - frame time| of the messages used")
    clock_offset_ms: float = Field(
        0.0, description="constant clock offset estimated from log time - header stamp, relative to the reference"
    )
    kind: Literal["image", "state"] | None = Field(
        None, description="image (colour or depth) or state (joint states, poses); null where the reader did not say"
    )
    clock_offset_corrected: bool = Field(
        False, description="clock_offset_ms was subtracted from the stamps before matching (clock_offsets: correct)"
    )


class EpisodeSource(Frozen):
    """Where the episode came from."""

    path: str
    sha256: str
    kind: str = Field(description="ros1 | ros2 | mcap | rlbench | synthetic")


class EpisodeRobot(Frozen):
    """The robot's description."""

    joint_names: list[str]
    base_frame: str = "base"
    ee_frame: str = "ee"


class EpisodeManifest(Manifest):
    """Instruction, source, timing, cameras, robot and the sync report of one episode."""

    FORMAT = "dynarend.episode"
    VERSION = 1
    FILENAME = "episode.json"

    id: str
    instruction: str = ""
    source: EpisodeSource
    frame_rate_hz: float = Field(gt=0)
    frame_count: int = Field(ge=0)
    cameras: dict[str, EpisodeCamera]
    robot: EpisodeRobot
    sync: dict[str, StreamSync] = Field(default_factory=dict)
    keyframe_markers_ns: list[int] = Field(
        default_factory=list, description="manual 'keyframe now' markers (episode clock, ns), from a topic or --markers"
    )
    store: str = Field("episode.zarr", description="Zarr v3 store beside this file")
