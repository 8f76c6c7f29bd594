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
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from dynarend_data.formats.topics import CameraTopics, RobotTopics, TopicMap

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
EE_FRAME_HINTS = ("hand_tcp", "tcp", "ee", "end_effector", "hand", "tool0", "gripper", "flange", "link8")


# ------------------------------------------------------------------------------------------- driver conventions
@dataclass(frozen=True)
class StreamConvention:
    """What an image stream's namespace leaf (``<camera ns>/<leaf>/image_raw``) means, and who publishes it.

    Attributes:
        leaf: the last namespace component of the stream, e.g. ``color`` in ``/camera/color/image_raw``.
        role: ``rgb`` (colour images), ``registered_depth`` (depth already on the colour camera's pixel grid),
            ``depth`` (depth in the depth camera's own frame and intrinsics) or ``ignore`` (not RGB-D input).
        source: the driver documentation or source file the convention follows.
    """

    leaf: str
    role: Literal["rgb", "depth", "registered_depth", "ignore"]
    source: str


_RS = "IntelRealSense/realsense-ros README 'Published Topics' (ros1-legacy 2.x and ros2-master 4.x)"
_K4A = "microsoft/Azure_Kinect_ROS_Driver docs/usage.md 'Topics', src/k4a_ros_device.cpp"
_OB = "orbbec/OrbbecSDK_ROS2 orbbec_camera/src/ob_camera_node.cpp (name + '/image_raw'), ros_astra_camera"
_IT = "ros-perception/image_common (image_transport / camera_info_manager: <ns>/image_raw + <ns>/camera_info)"

STREAM_CONVENTIONS: tuple[StreamConvention, ...] = (
    StreamConvention("color", "rgb", _RS + "; " + _OB),
    StreamConvention("rgb", "rgb", _K4A + "; openni2_camera / ros_astra_camera"),
    StreamConvention("aligned_depth_to_color", "registered_depth", _RS + " (align_depth:=true)"),
    StreamConvention("depth_to_rgb", "registered_depth", _K4A),
    StreamConvention("depth_registered", "registered_depth", _OB + " (depth_registration), openni2_camera"),
    StreamConvention("depth", "depth", _RS + "; " + _K4A + "; " + _OB),
    StreamConvention("rgb_to_depth", "ignore", _K4A + " (colour resampled into the depth camera)"),
    *(StreamConvention(leaf, "ignore", _RS + "; " + _K4A + "; " + _OB) for leaf in (
        "infra", "infra1", "infra2", "ir", "left_ir", "right_ir", "confidence", "fisheye", "fisheye1", "fisheye2",
        "aligned_depth_to_infra1", "aligned_depth_to_infra2", "aligned_depth_to_fisheye", "body_index_map",
    )),
)
"""Stream namespaces of the RGB-D drivers, by their last component. A stream whose leaf is not listed is the
plain image_transport convention: the namespace itself is a camera (``/front/image_raw``), depth if its name
contains "depth" (``/front/depth/image_raw`` has the listed leaf ``depth``; ``/front_depth/image_raw`` belongs to
camera ``front``)."""


@dataclass(frozen=True)
class ExtrinsicsConvention:
    """A depth-to-colour extrinsics topic a driver publishes beside its streams.

    Attributes:
        suffix: topic name relative to the camera namespace.
        msgtypes: message types (ROS2-style names) it is published with.
        source: the driver source the convention follows.
    """

    suffix: str
    msgtypes: tuple[str, ...]
    source: str


EXTRINSICS_CONVENTIONS: tuple[ExtrinsicsConvention, ...] = (
    ExtrinsicsConvention(
        "extrinsics/depth_to_color", ("realsense2_camera_msgs/msg/Extrinsics", "realsense2_camera/msg/Extrinsics"),
        "realsense-ros: realsense2_camera/src/rs_node_setup.cpp ('~/extrinsics/' + base + '_to_' + stream, latched)",
    ),
    ExtrinsicsConvention(
        "depth_to_color", ("orbbec_camera_msgs/msg/Extrinsics", "orbbec_camera/msg/Extrinsics"),
        "OrbbecSDK_ROS2: orbbec_camera/src/ob_camera_node.cpp (create_publisher<Extrinsics>(\"depth_to_color\"))",
    ),
)
"""Where each driver publishes the depth-to-colour extrinsic. Azure Kinect publishes none: its depth and colour
frames (``depth_camera_link`` -> ``rgb_camera_link``) are on ``/tf_static``, which ingest reads from the image
frame ids without a map line."""

ROTATION_ORDER: dict[str, Literal["F", "C"]] = {
    # rs2_extrinsics.rotation is column-major (librealsense rsutil.h rs2_transform_point_to_point:
    # to[0] = r[0]*from[0] + r[3]*from[1] + r[6]*from[2] + t[0]); realsense2_camera_msgs/msg/Extrinsics.msg says so
    "realsense2_camera_msgs/msg/Extrinsics": "F",
    "realsense2_camera/msg/Extrinsics": "F",
    # OBExtrinsic.rot is read row by row (OrbbecSDK_ROS2 orbbec_camera/src/utils.cpp rotationMatrixToQuaternion:
    # Eigen `m << rot[0], rot[1], rot[2], ...`); obExtrinsicsToMsg divides the millimetre translation by 1000
    "orbbec_camera_msgs/msg/Extrinsics": "C",
    "orbbec_camera/msg/Extrinsics": "C",
}
"""Memory order of the ``float64[9] rotation`` of each driver's Extrinsics message (numpy ``order``)."""

TRANSFORM_TYPES = ("geometry_msgs/msg/Transform", "geometry_msgs/msg/TransformStamped")
_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
_TRANSPORTS = ("compressed", "compresseddepth", "theora", "zstd")
_IMAGE_RANK = ("image_raw", "image_color", "image_rect_raw", "image_rect_color", "image_rect", "image_mono", "image")


def depth_to_color_matrix(msg: Any, msgtype: str) -> np.ndarray:
    """``T_color_depth`` (4, 4), mapping depth-camera coordinates into colour-camera coordinates, from a message.

    Accepts ``geometry_msgs/Transform(Stamped)`` (or any message with their fields; taken as ``T_color_depth``)
    and the drivers' Extrinsics
    messages (``float64[9] rotation``, ``float64[3] translation`` in metres). Their direction: realsense-ros
    publishes ``depth_profile.get_extrinsics_to(color_profile)`` on ``extrinsics/depth_to_color`` (tfs.cpp:
    "publish normal extrinsics e.g. /camera/extrinsics/depth_to_color"), and librealsense's extrinsic from A to B
    maps a point of A into B (``to = R @ from + t``), so ``p_color = R @ p_depth + t``; OrbbecSDK_ROS2 publishes
    ``base_stream_profile->getExtrinsicTo(color)`` the same way. The rotation order is :data:`ROTATION_ORDER`.

    Args:
        msg: the deserialised message.
        msgtype: its type, ROS2 style (``realsense2_camera_msgs/msg/Extrinsics``).

    Returns:
        (4, 4) float64 ``T_color_depth``.

    Raises:
        ValueError: an unknown message type, or rotation/translation of the wrong length.
    """
    if msgtype in ROTATION_ORDER:
        rot = np.asarray(msg.rotation, dtype=np.float64).reshape(-1)
        trans = np.asarray(msg.translation, dtype=np.float64).reshape(-1)
        if rot.size != 9 or trans.size != 3:
            raise ValueError(f"{msgtype}: expected rotation[9] and translation[3], found {rot.size} and {trans.size}")
        T = np.eye(4)
        T[:3, :3] = rot.reshape(3, 3, order=ROTATION_ORDER[msgtype])
        T[:3, 3] = trans
        return T
    tr = getattr(msg, "transform", msg)
    if msgtype in TRANSFORM_TYPES or hasattr(getattr(tr, "translation", None), "x"):
        from dynarend_data.geometry.se3 import make_transform, quat_xyzw_to_matrix

        t, q = tr.translation, tr.rotation
        return make_transform(quat_xyzw_to_matrix(np.array([q.x, q.y, q.z, q.w])), np.array([t.x, t.y, t.z]))
    known = ", ".join([*ROTATION_ORDER, *TRANSFORM_TYPES])
    raise ValueError(f"a depth-to-colour transform of type {msgtype}: expected one of {known}")


@dataclass(frozen=True)
class _Stream:
    topic: str
    msgtype: str
    dir: str  # the stream namespace: its camera_info is <dir>/camera_info
    ns: str  # the camera namespace
    role: str
    rank: tuple[int, int, str]


def _split(topic: str) -> list[str]:
    return [p for p in topic.strip("/").split("/") if p]


def _join(parts: list[str]) -> str:
    return "/" + "/".join(parts) if parts else ""


def _stream(topic: str, msgtype: str) -> _Stream | None:
    parts = _split(topic)
    if parts and parts[-1].lower() in _TRANSPORTS:  # image_transport: <base>/compressed, <base>/compressedDepth
        parts = parts[:-1]
    name = parts[-1].lower() if parts else ""
    image_named = name.startswith("image")
    dir_parts = parts[:-1] if image_named else parts
    leaf = dir_parts[-1].lower() if dir_parts else ""
    conv = next((c for c in STREAM_CONVENTIONS if c.leaf == leaf), None)
    if conv is not None:
        role, ns_parts = conv.role, dir_parts[:-1]
    else:  # plain: the stream namespace is the camera
        role = "depth" if "depth" in leaf else "rgb"
        ns_parts = list(dir_parts)
        if role == "depth" and ns_parts:
            stripped = re.sub(r"(^|_)depth($|_)", r"\1", ns_parts[-1], flags=re.IGNORECASE).strip("_")
            ns_parts[-1:] = [stripped] if stripped else []
    if role == "ignore":
        return None
    image_rank = _IMAGE_RANK.index(name) if name in _IMAGE_RANK else len(_IMAGE_RANK)
    rank = (0 if msgtype.endswith("/Image") else 1, image_rank, topic)
    return _Stream(topic, msgtype, _join(dir_parts), _join(ns_parts), role, rank)


def _camera_names(namespaces: list[str]) -> dict[str, str]:
    """A name per camera namespace: its last component, or the whole namespace where two would share a name.

    ``/robot1/D455_1`` -> ``D455_1``; ``""`` -> ``camera``; ``/left/camera`` and ``/right/camera`` -> ``left_camera``
    and ``right_camera``.
    """

    def clean(parts: list[str]) -> str:
        return re.sub(r"[^A-Za-z0-9_]", "_", "_".join(parts)) if parts else "camera"

    short = {ns: clean(_split(ns)[-1:]) for ns in namespaces}
    counts: dict[str, int] = {}
    for name in short.values():
        counts[name] = counts.get(name, 0) + 1
    return {ns: (short[ns] if counts[short[ns]] == 1 else clean(_split(ns))) for ns in namespaces}


def _propose_cameras(topic_types: dict[str, str]) -> dict[str, CameraTopics]:
    streams = [s for t, ty in sorted(topic_types.items()) if ty in IMAGE_TYPES and (s := _stream(t, ty))]
    infos = {t for t, ty in topic_types.items() if ty == _INFO_TYPE}
    by_ns: dict[str, list[_Stream]] = {}
    for s in streams:
        by_ns.setdefault(s.ns, []).append(s)
    names = _camera_names(sorted(by_ns))
    cameras: dict[str, CameraTopics] = {}
    for ns, group in sorted(by_ns.items()):
        rgb = min((s for s in group if s.role == "rgb"), key=lambda s: s.rank, default=None)
        if rgb is None:
            continue  # depth without colour is not an RGB-D camera
        registered = [s for s in group if s.role == "registered_depth"]
        depth = min(registered or [s for s in group if s.role == "depth"], key=lambda s: s.rank, default=None)
        entry: dict[str, Any] = {"rgb": rgb.topic}
        if f"{rgb.dir}/camera_info" in infos:
            entry["camera_info"] = f"{rgb.dir}/camera_info"
        if depth is not None:
            entry["depth"] = depth.topic
            if f"{depth.dir}/camera_info" in infos:
                entry["depth_camera_info"] = f"{depth.dir}/camera_info"
            if depth.role == "depth":
                entry["depth_to_color"] = next(
                    (f"{ns}/{c.suffix}" for c in EXTRINSICS_CONVENTIONS
                     if topic_types.get(f"{ns}/{c.suffix}") in (*c.msgtypes, *TRANSFORM_TYPES)),
                    None,
                )
        cameras[names[ns]] = CameraTopics(**entry)
    return dict(sorted(cameras.items()))


GRIPPER_TOPIC_HINTS = ("gripper", "hand", "finger")
"""Words in a JointState topic's name that say it carries the gripper alone (``/franka_gripper/joint_states``)."""


def _joint_state_topics(joints: list[str]) -> tuple[str | None, str | None]:
    """The arm's JointState topic and, where the driver publishes it apart, the gripper's.

    The arm: ``/joint_states`` (a joint_state_publisher's merged output), else the first topic whose name is not a
    gripper's (franka_ros without the merger: ``/franka_state_controller/joint_states``), else the first. The
    gripper: another topic named like one (:data:`GRIPPER_TOPIC_HINTS`); joints it shares with the arm's topic are
    read from the arm's, so a merged ``/joint_states`` beside ``/franka_gripper/joint_states`` changes nothing.
    """
    grippers = [t for t in joints if any(h in t.lower() for h in GRIPPER_TOPIC_HINTS)]
    arms = [t for t in joints if t not in grippers]
    arm = "/joint_states" if "/joint_states" in joints else (arms[0] if arms else (joints[0] if joints else None))
    return arm, next((t for t in grippers if t != arm), None)


def propose_topic_map(topic_types: dict[str, str], tf_frames: list[str] | None = None) -> TopicMap:
    """Guess a topic map from ``{topic: msgtype}`` (ROS2-style type names) and the tf frames seen.

    Every image topic is a stream ``<camera ns>/<leaf>/image_*`` (an image_transport suffix such as
    ``/compressed`` is looked through). The leaf says what it carries (:data:`STREAM_CONVENTIONS`: realsense-ros
    ``color``, ``depth``, ``aligned_depth_to_color``; Azure Kinect ``rgb``, ``depth``, ``depth_to_rgb``; Orbbec
    ``color``, ``depth``, ``depth_registered``; IR and other streams are left out); a leaf that is none of these is
    the plain convention, where the stream namespace is itself the camera. Streams group into cameras by camera
    namespace (``/cam_front/color/...`` and ``/cam_front/depth/...`` are camera ``cam_front``; ``/camera/camera``
    of realsense-ros 4.x is ``camera``; the empty namespace of an Azure Kinect is ``camera``). Per camera:

    - ``rgb``: the colour stream (raw ``sensor_msgs/Image`` preferred over compressed, ``image_raw`` over rectified);
    - ``camera_info`` / ``depth_camera_info``: the sibling ``<stream ns>/camera_info`` of each chosen image
      (image_transport / camera_info_manager);
    - ``depth``: a registered depth stream when there is one, else the raw depth;
    - ``depth_to_color``: with raw depth only, the driver's extrinsics topic (:data:`EXTRINSICS_CONVENTIONS`),
      else none (the depth and colour frame ids are then looked up on ``/tf``, e.g. Azure Kinect's
      ``depth_camera_link`` -> ``rgb_camera_link``).
    """
    cameras = _propose_cameras(topic_types)
    joints = sorted(t for t, ty in topic_types.items() if ty == "sensor_msgs/msg/JointState")
    poses = sorted(t for t, ty in topic_types.items() if ty == "geometry_msgs/msg/PoseStamped")
    strings = sorted(t for t, ty in topic_types.items() if ty == "std_msgs/msg/String")
    ee_frame = None
    for hint in EE_FRAME_HINTS:
        match = [f for f in (tf_frames or []) if f.lower().endswith(hint)]
        if match:
            ee_frame = sorted(match, key=len)[0]
            break
    arm, gripper = _joint_state_topics(joints)
    robot = RobotTopics(
        joint_states=arm,
        gripper_joint_states=gripper,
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
