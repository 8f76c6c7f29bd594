"""``TOPICS.yaml`` of ``dynarend ingest``: which topics of a recording hold each camera and the robot state.

The model lives here (``formats/`` imports no stage); :mod:`dynarend_data.ingest.topics` proposes maps from a
recording's topics and the drivers' conventions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from dynarend_data.formats.base import Frozen, Manifest

__all__ = ["CameraTopics", "RobotTopics", "TopicMap"]


class CameraTopics(Frozen):
    """Topics of one camera."""

    rgb: str = Field(description="sensor_msgs/Image or CompressedImage topic of the colour images")
    camera_info: str | None = Field(None, description="sensor_msgs/CameraInfo of the colour images")
    depth: str | None = Field(None, description="depth image topic (Image 16UC1/32FC1/mono16, or compressedDepth)")
    depth_camera_info: str | None = Field(None, description="CameraInfo of the depth images, if not registered")
    depth_to_color: str | None = Field(
        None, description="geometry_msgs/Transform(Stamped) topic mapping depth-camera into colour-camera coordinates"
    )
    depth_unit_m: float = Field(0.001, gt=0, description="metres per unit of integer depth images")
    frame_id: str | None = Field(None, description="tf frame of the camera; default: the images' header.frame_id")
    assume_aligned: bool = Field(
        False, description="depth is already on the colour pixels (same size): use it as is, with no extrinsic"
    )


class RobotTopics(Frozen):
    """Where the robot state comes from."""

    joint_states: str | None = Field(None, description="sensor_msgs/JointState topic")
    gripper_joint_states: str | None = Field(
        None, description="sensor_msgs/JointState topic of the gripper where its driver publishes apart "
                          "(franka_gripper/joint_states); a joint also on joint_states is read from there"
    )
    joints: list[str] | None = Field(None, description="arm joints to keep, in order (default: all but grippers)")
    ee_frame: str | None = Field(None, description="end-effector tf frame (pose from the tf tree)")
    ee_pose_topic: str | None = Field(None, description="geometry_msgs/PoseStamped topic instead of tf")
    gripper_joints: list[str] | None = Field(None, description="finger joints whose positions sum to the width")
    gripper_bool_topic: str | None = Field(None, description="std_msgs/Bool topic, True = open")
    gripper_hysteresis_m: float = Field(
        0.002, gt=0, description="width change from the last extreme that flips the open state"
    )


class TopicMap(Manifest):
    """Topics per camera and for the robot, the base frame, the reference stream and the output rate."""

    FORMAT = "dynarend.topic_map"
    VERSION = 1

    cameras: dict[str, CameraTopics] = Field(default_factory=dict)
    robot: RobotTopics = RobotTopics()
    base_frame: str | None = Field(None, description="robot base frame; default: the root of the tf tree")
    reference: str | None = Field(None, description="camera whose stamps define frames (default: the first)")
    rate_hz: float | None = Field(None, gt=0, description="resample onto a fixed rate instead of the reference")
    tolerance_ms: float | None = Field(None, gt=0, description="max image stamp offset (default half a period)")
    clock_offsets: Literal["report", "correct"] = Field(
        "report", description="'correct' subtracts a detected constant clock offset before matching"
    )
    instruction_topic: str | None = None
    keyframe_marker_topic: str | None = Field(
        None, description="any message on this topic marks a keyframe at its header stamp (or log time)"
    )
    instruction: str | None = Field(None, description="instruction text (overrides the topic)")

    @model_validator(mode="after")
    def _check(self) -> TopicMap:
        if self.reference is not None and self.reference not in self.cameras:
            raise ValueError(f"reference {self.reference!r} is not a camera of the map ({sorted(self.cameras)})")
        if not self.cameras and self.robot.joint_states is None and self.robot.ee_pose_topic is None:
            raise ValueError("the map names no camera and no robot state topic: nothing to ingest")
        return self

    @classmethod
    def load(cls, path: Path) -> TopicMap:
        """Read a topic map from YAML (or JSON); ``format``/``format_version`` may be omitted in hand-written maps."""
        return cls.load_yaml(path, "a topic map YAML")

    def to_yaml(self) -> str:
        """The map as YAML, in the order a person reads it."""
        import yaml

        data = self.model_dump(mode="json", exclude_none=True)
        return yaml.safe_dump(data, sort_keys=False)

    def topics(self) -> set[str]:
        """Every topic the map reads (cameras, robot, instruction)."""
        out: set[str] = set()
        for cam in self.cameras.values():
            out |= {t for t in (cam.rgb, cam.camera_info, cam.depth, cam.depth_camera_info, cam.depth_to_color) if t}
        r = self.robot
        out |= {t for t in (r.joint_states, r.gripper_joint_states, r.ee_pose_topic, r.gripper_bool_topic) if t}
        out |= {t for t in (self.instruction_topic, self.keyframe_marker_topic) if t}
        return out
