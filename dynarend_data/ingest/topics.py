"""The topic map: which topics carry each camera's images and calibration, and the robot's state.

A topic map is a YAML file (``--topics MAP.yaml``, schema ``schemas/topic_map.schema.json``). Without one, ingest
proposes a map from the message types and topic names of the recording (:func:`propose_topic_map`), prints it and
uses it; ``dynarend ingest --print-topics`` prints it and stops, so a user can save and edit it.

Example::

    format: dynarend.topic_map
    format_version: 1
    reference: front              # the camera whose stamps define the episode's frames
    rate_hz: null                 # or a fixed output rate instead
    tolerance_ms: null            # image matching tolerance; default half the reference period
    cameras:
      front:
        rgb: /front/color/image_raw
        camera_info: /front/color/camera_info
        depth: /front/aligned_depth_to_color/image_raw
        depth_camera_info: /front/aligned_depth_to_color/camera_info
    robot:
      joint_states: /joint_states
      ee_frame: panda_hand        # end-effector pose from the tf tree
      gripper_joints: [panda_finger_joint1, panda_finger_joint2]
    base_frame: panda_link0
    instruction_topic: /instruction
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from dynarend_data.formats.base import Frozen, Manifest, read_yaml

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
EE_FRAME_HINTS = ("hand_tcp", "tcp", "ee", "end_effector", "hand", "tool0", "gripper", "flange", "link8")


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


class RobotTopics(Frozen):
    """Where the robot state comes from."""

    joint_states: str | None = Field(None, description="sensor_msgs/JointState topic")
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
        data = read_yaml(path, "a topic map YAML")
        if isinstance(data, dict):
            data = {"format": cls.FORMAT, "format_version": cls.VERSION, **data}
        return cls.from_dict(data, source=str(path))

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
        out |= {t for t in (r.joint_states, r.ee_pose_topic, r.gripper_bool_topic) if t}
        out |= {t for t in (self.instruction_topic, self.keyframe_marker_topic) if t}
        return out


def _camera_name(topic: str) -> str:
    parts = [p for p in topic.strip("/").split("/") if p]
    generic = {"camera", "cam", "image_raw", "image", "color", "rgb", "depth", "aligned_depth_to_color",
               "image_rect_raw", "image_rect", "compressed", "compresseddepth", "image_color"}
    for p in parts:
        if p.lower() not in generic:
            return re.sub(r"[^A-Za-z0-9_]", "_", p)
    return re.sub(r"[^A-Za-z0-9_]", "_", parts[0]) if parts else "camera"


def _is_depth(topic: str) -> bool:
    return "depth" in topic.lower()


def propose_topic_map(topic_types: dict[str, str], tf_frames: list[str] | None = None) -> TopicMap:
    """Guess a topic map from ``{topic: msgtype}`` (ROS2-style type names) and the tf frames seen.

    Cameras are grouped by the first non-generic name component (``/front/color/image_raw`` -> ``front``); a depth
    topic has "depth" in its name; camera_info topics pair with the image topic that shares their namespace.
    """
    images = sorted(t for t, ty in topic_types.items() if ty in IMAGE_TYPES)
    infos = sorted(t for t, ty in topic_types.items() if ty == "sensor_msgs/msg/CameraInfo")
    cams: dict[str, dict[str, str]] = {}
    for topic in images:
        name = _camera_name(topic)
        slot = "depth" if _is_depth(topic) else "rgb"
        entry = cams.setdefault(name, {})
        # prefer raw over compressed and rect over nothing when several candidates exist
        if slot not in entry or (topic_types[topic].endswith("/Image") and "compressed" in entry[slot]):
            entry[slot] = topic
    for info in infos:
        ns = info.rsplit("/", 1)[0]
        name = _camera_name(info)
        if name not in cams:
            continue
        slot = "depth_camera_info" if _is_depth(info) else "camera_info"
        partner = cams[name].get("depth" if slot == "depth_camera_info" else "rgb", "")
        if partner.startswith(ns + "/") or slot not in cams[name]:
            cams[name][slot] = info
    cameras = {n: CameraTopics(**e) for n, e in sorted(cams.items()) if "rgb" in e}
    joints = sorted(t for t, ty in topic_types.items() if ty == "sensor_msgs/msg/JointState")
    poses = sorted(t for t, ty in topic_types.items() if ty == "geometry_msgs/msg/PoseStamped")
    strings = sorted(t for t, ty in topic_types.items() if ty == "std_msgs/msg/String")
    ee_frame = None
    for hint in EE_FRAME_HINTS:
        match = [f for f in (tf_frames or []) if f.lower().endswith(hint)]
        if match:
            ee_frame = sorted(match, key=len)[0]
            break
    robot = RobotTopics(
        joint_states=("/joint_states" if "/joint_states" in joints else (joints[0] if joints else None)),
        ee_frame=ee_frame,
        ee_pose_topic=None if ee_frame or not poses else poses[0],
    )
    instruction = next((s for s in strings if "instruction" in s or "task" in s or "language" in s), None)
    return TopicMap(
        cameras=cameras,
        robot=robot,
        reference=next(iter(cameras), None),
        instruction_topic=instruction or (strings[0] if len(strings) == 1 else None),
    )
