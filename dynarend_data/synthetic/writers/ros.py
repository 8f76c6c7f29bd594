"""Write a synthetic episode as a ROS1 bag, a ROS2 bag (sqlite3 or mcap storage) or a bare MCAP file.

All three outputs carry identical content, built once by :func:`build_messages` as :class:`RosMessage` records
(topic, log time, message type, fields); only the serialisation differs.

Topics, for every camera ``{cam}`` (e.g. ``front``, ``wrist``):

- ``/{cam}/color/image_raw`` (``sensor_msgs/Image``, ``rgb8``): header.frame_id ``{cam}_color_optical_frame``,
  header.stamp = the frame's ``t_ns`` (true capture time plus the stream's clock offset and jitter).
- ``/{cam}/color/camera_info`` (``sensor_msgs/CameraInfo``), same stamp and frame: width, height,
  distortion_model, D, K, R = identity, P = [K | 0] (ROS1 field names ``K, D, R, P``; ROS2 ``k, d, r, p``).
  A camera with distortion model ``none`` is published as ``plumb_bob`` with five zero coefficients, as real
  drivers publish an undistorted stream.
- ``/{cam}/aligned_depth_to_color/image_raw`` (``sensor_msgs/Image``), registered to the colour image, same stamp
  and frame: ``16UC1`` millimetres (rounded, clipped to 65535, 0 = no measurement; the default) or ``32FC1``
  metres (NaN = no measurement, as REP 118). Little endian (``is_bigendian`` = 0).
- ``/{cam}/aligned_depth_to_color/camera_info``: the same intrinsics as the colour camera_info.

Robot, at the robot rate, stamped with the robot clock:

- ``/joint_states`` (``sensor_msgs/JointState``): name = the 7 arm joints then the 2 finger joints; position;
  velocity (finger velocities by finite differences); effort empty; header.frame_id "".
- ``/tf`` (``tf2_msgs/TFMessage``): ``meta.base_frame`` -> ``meta.ee_frame`` from the end-effector pose.

Once, at the first stamp of the recording (latched in ROS1 with ``latching=1``; ``transient_local`` durability
in the ROS2 bags' offered QoS):

- ``/tf_static`` (``tf2_msgs/TFMessage``): for a fixed camera ``base_frame -> {cam}_link`` and
  ``{cam}_link -> {cam}_color_optical_frame``; for a wrist camera ``ee_frame -> {cam}_link -> ...optical_frame``.
  ``{cam}_link`` is a REP 103 body frame (x forward, y left, z up); the optical frame is OpenCV's (x right,
  y down, z forward): optical z = link x, optical x = -link y, optical y = -link z (:data:`R_LINK_OPTICAL`).
  Composing the two transforms gives ``CameraSpec.T_base_cam`` (or ``T_ee_cam``).
- ``/instruction`` (``std_msgs/String``): the episode's language instruction.

Record (log) time = true capture time + a deterministic transport latency (so a camera whose clock is offset
has stamps that differ from its log times by the offset): :data:`IMAGE_LATENCY_NS` for camera topics,
:data:`ROBOT_LATENCY_NS` for ``/joint_states`` and ``/tf``; the two static messages are logged at the first stamp.
So, as on a real robot, log times and header stamps differ. Messages are written in log-time order.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.errors import DynarendError, SynthError
from dynarend_data.synthetic.writers import DEPTH_ENCODINGS, atomic_output

if TYPE_CHECKING:
    from dynarend_data.synthetic.types import CameraFrame, CameraSpec, SyntheticEpisodeLike

__all__ = [
    "IMAGE_LATENCY_NS",
    "ROBOT_LATENCY_NS",
    "R_LINK_OPTICAL",
    "RosMessage",
    "build_messages",
    "camera_topics",
    "static_transforms",
    "write_mcap",
    "write_ros1",
    "write_ros2",
]

IMAGE_LATENCY_NS = 3_000_000
"""Transport latency added to camera stamps to get their record time (3 ms)."""
ROBOT_LATENCY_NS = 1_000_000
"""Transport latency added to robot stamps (``/joint_states``, ``/tf``) to get their record time (1 ms)."""

R_LINK_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
"""(3, 3) rotation of the optical frame in the link frame; columns are the optical x, y, z axes in link axes."""

TF_MSGDEF_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"
"""The msg definition of ``tf2_msgs/TFMessage``, registered into the ROS1 Noetic typestore (which lacks it)."""

_IMAGE = "sensor_msgs/msg/Image"
_INFO = "sensor_msgs/msg/CameraInfo"
_JOINTS = "sensor_msgs/msg/JointState"
_TF = "tf2_msgs/msg/TFMessage"
_STRING = "std_msgs/msg/String"
_TIME = "builtin_interfaces/msg/Time"
_ROS1_ONLY_FIELDS = frozenset({"seq"})


@dataclass(frozen=True)
class RosMessage:
    """One message to record, independent of the bag format.

    Attributes:
        topic: topic name.
        log_ns: record (log) time in nanoseconds.
        msgtype: ROS2-style type name, e.g. ``sensor_msgs/msg/Image``.
        fields: the message as nested dicts with ROS2 field names (lower case ``k, d, r, p``); numeric arrays as
            numpy arrays, ``builtin_interfaces/Time`` values as integer nanoseconds. Fields left out take their
            default (0, "", empty); ``seq`` exists only in ROS1 headers and is dropped for ROS2.
        latched: publish latched (ROS1) / transient local (ROS2).
    """

    topic: str
    log_ns: int
    msgtype: str
    fields: dict[str, Any]
    latched: bool = False


def camera_topics(camera: str) -> dict[str, str]:
    """Topic names of one camera: keys ``rgb``, ``rgb_info``, ``depth``, ``depth_info``."""
    return {
        "rgb": f"/{camera}/color/image_raw",
        "rgb_info": f"/{camera}/color/camera_info",
        "depth": f"/{camera}/aligned_depth_to_color/image_raw",
        "depth_info": f"/{camera}/aligned_depth_to_color/camera_info",
    }


def static_transforms(episode: SyntheticEpisodeLike) -> list[tuple[str, str, np.ndarray]]:
    """The static transforms of the camera mounts as (parent, child, (4, 4) T_parent_child).

    For each camera: ``base_frame`` (fixed camera) or ``ee_frame`` (wrist camera) -> ``{cam}_link``, then
    ``{cam}_link`` -> ``{cam}_color_optical_frame``. The product of the two is ``T_base_cam`` (or ``T_ee_cam``).

    Raises:
        SynthError: a camera has neither (or both of) ``T_base_cam`` and ``T_ee_cam``.
    """
    T_link_optical = np.eye(4)
    T_link_optical[:3, :3] = R_LINK_OPTICAL
    T_optical_link = np.eye(4)
    T_optical_link[:3, :3] = R_LINK_OPTICAL.T
    out: list[tuple[str, str, np.ndarray]] = []
    for cam in episode.cameras:
        if (cam.T_base_cam is None) == (cam.T_ee_cam is None):
            raise SynthError(f"Camera {cam.name!r}: expected exactly one of T_base_cam and T_ee_cam to be set")
        if cam.T_ee_cam is not None:
            parent, T_parent_cam = episode.meta.ee_frame, np.asarray(cam.T_ee_cam, dtype=np.float64)
        else:
            parent, T_parent_cam = episode.meta.base_frame, np.asarray(cam.T_base_cam, dtype=np.float64)
        if T_parent_cam.shape != (4, 4):
            raise SynthError(f"Camera {cam.name!r}: expected a (4, 4) mount pose, found shape {T_parent_cam.shape}")
        link = f"{cam.name}_link"
        out.append((parent, link, T_parent_cam @ T_optical_link))
        out.append((link, cam.optical_frame, T_link_optical.copy()))
    return out


def build_messages(episode: SyntheticEpisodeLike, *, depth_encoding: str = "16UC1") -> Iterator[RosMessage]:
    """Yield every message of the recording in log-time order (frames are rendered lazily as they are reached).

    Args:
        episode: the episode.
        depth_encoding: ``16UC1`` (millimetres) or ``32FC1`` (metres).

    Raises:
        SynthError: unknown depth encoding, a frame whose image size does not match its camera, a bad mount pose.
    """
    if depth_encoding not in DEPTH_ENCODINGS:
        raise SynthError(f"Unknown depth encoding {depth_encoding!r}; expected one of: {', '.join(DEPTH_ENCODINGS)}")
    robot = episode.robot
    specs = {cam.name: cam for cam in episode.cameras}
    frames = iter(episode.camera_frames())
    first_frame = next(frames, None)
    t_robot = np.asarray(robot.t_ns, dtype=np.int64)
    stamps = [int(t_robot[0])] if len(t_robot) else []
    if first_frame is not None:
        stamps.append(int(first_frame.t_ns))
    if not stamps:
        raise SynthError(f"Episode {episode.meta.episode_id!r} has neither robot samples nor camera frames")
    t_first = min(stamps)

    transforms = [
        {"header": {"stamp": t_first, "frame_id": parent}, "child_frame_id": child, "transform": _transform(T)}
        for parent, child, T in static_transforms(episode)
    ]
    yield RosMessage("/tf_static", t_first, _TF, {"transforms": transforms}, latched=True)
    yield RosMessage("/instruction", t_first, _STRING, {"data": episode.meta.instruction}, latched=True)

    all_frames = frames if first_frame is None else itertools.chain([first_frame], frames)
    camera_stream = (
        msg for frame in all_frames for msg in _frame_messages(frame, specs, depth_encoding)
    )
    merged = heapq.merge(camera_stream, _robot_messages(episode), key=lambda m: m.log_ns)
    yield from merged


def write_ros1(
    episode: SyntheticEpisodeLike,
    out: Path,
    *,
    overwrite: bool = False,
    depth_encoding: str = "16UC1",
    messages: Iterable[RosMessage] | None = None,
) -> Path:
    """Write the episode as a ROS1 bag file (``rosbags.rosbag1``, Noetic message definitions).

    Args:
        episode: the episode.
        out: the ``.bag`` file to create.
        overwrite: replace an existing file.
        depth_encoding: ``16UC1`` or ``32FC1``.
        messages: write these instead of :func:`build_messages` of the episode (tests use it to record
            deliberately broken recordings through the real writer).

    Returns:
        ``out``.

    Raises:
        SynthError: bad suffix, existing output without ``overwrite``, or a failed write.
    """
    from rosbags.rosbag1 import Writer

    out = Path(out)
    _check_suffix(out, ".bag", "ros1")
    typestore = _ros1_typestore()
    try:
        with atomic_output(out, overwrite=overwrite) as staged, Writer(staged) as writer:
            connections: dict[str, Any] = {}
            stream = build_messages(episode, depth_encoding=depth_encoding) if messages is None else messages
            for msg in stream:
                conn = connections.get(msg.topic)
                if conn is None:
                    conn = writer.add_connection(
                        msg.topic,
                        msg.msgtype,
                        typestore=typestore,
                        callerid="/dynarend_synth",
                        latching=1 if msg.latched else None,
                    )
                    connections[msg.topic] = conn
                obj = _to_typestore(typestore, msg.msgtype, msg.fields, ros1=True)
                writer.write(conn, msg.log_ns, typestore.serialize_ros1(obj, msg.msgtype))
    except DynarendError:
        raise
    except Exception as err:
        raise SynthError(f"Writing ROS1 bag {out}: {err}") from err
    return out


def write_ros2(
    episode: SyntheticEpisodeLike,
    out: Path,
    *,
    storage: str = "sqlite3",
    overwrite: bool = False,
    depth_encoding: str = "16UC1",
    messages: Iterable[RosMessage] | None = None,
) -> Path:
    """Write the episode as a ROS2 bag directory (``rosbags.rosbag2``, Humble message definitions, version 9).

    Args:
        episode: the episode.
        out: the bag directory to create.
        storage: ``sqlite3`` or ``mcap``.
        overwrite: replace an existing bag.
        depth_encoding: ``16UC1`` or ``32FC1``.
        messages: write these instead of :func:`build_messages` of the episode.

    Returns:
        ``out``.

    Raises:
        SynthError: unknown storage, existing output without ``overwrite``, or a failed write.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugins = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
    if storage not in plugins:
        raise SynthError(f"Unknown ROS2 bag storage {storage!r}; expected one of: {', '.join(plugins)}")
    out = Path(out)
    typestore = _ros2_typestore()
    try:
        with (
            atomic_output(out, overwrite=overwrite) as staged,
            Writer(staged, version=9, storage_plugin=plugins[storage]) as writer,
        ):
            connections: dict[str, Any] = {}
            stream = build_messages(episode, depth_encoding=depth_encoding) if messages is None else messages
            for msg in stream:
                conn = connections.get(msg.topic)
                if conn is None:
                    conn = writer.add_connection(
                        msg.topic, msg.msgtype, typestore=typestore, offered_qos_profiles=[_qos(msg.latched)]
                    )
                    connections[msg.topic] = conn
                obj = _to_typestore(typestore, msg.msgtype, msg.fields, ros1=False)
                writer.write(conn, msg.log_ns, typestore.serialize_cdr(obj, msg.msgtype))
    except DynarendError:
        raise
    except Exception as err:
        raise SynthError(f"Writing ROS2 bag {out} ({storage}): {err}") from err
    return out


def write_mcap(
    episode: SyntheticEpisodeLike, out: Path, *, overwrite: bool = False, depth_encoding: str = "16UC1"
) -> Path:
    """Write the episode as a bare MCAP file (``ros2`` profile, CDR messages, ``ros2msg`` schemas).

    Messages are encoded by mcap-ros2-support from plain dicts, with the ROS2 msg definitions generated from the
    rosbags Humble typestore. Log time and publish time are both the record time.

    Args:
        episode: the episode.
        out: the ``.mcap`` file to create.
        overwrite: replace an existing file.
        depth_encoding: ``16UC1`` or ``32FC1``.
        messages: write these instead of :func:`build_messages` of the episode (tests use it to record
            deliberately broken recordings through the real writer).

    Returns:
        ``out``.

    Raises:
        SynthError: bad suffix, existing output without ``overwrite``, or a failed write.
    """
    from mcap_ros2.writer import Writer

    out = Path(out)
    _check_suffix(out, ".mcap", "mcap")
    typestore = _ros2_typestore()
    try:
        with atomic_output(out, overwrite=overwrite) as staged, staged.open("xb") as stream:
            writer = Writer(stream)
            schemas: dict[str, Any] = {}
            for msg in build_messages(episode, depth_encoding=depth_encoding):
                schema = schemas.get(msg.msgtype)
                if schema is None:
                    msgdef, _ = typestore.generate_msgdef(msg.msgtype, ros_version=2)
                    schema = writer.register_msgdef(msg.msgtype, msgdef)
                    schemas[msg.msgtype] = schema
                data = _to_plain(typestore, msg.msgtype, msg.fields)
                writer.write_message(msg.topic, schema, data, log_time=msg.log_ns, publish_time=msg.log_ns)
            writer.finish()
    except DynarendError:
        raise
    except Exception as err:
        raise SynthError(f"Writing MCAP file {out}: {err}") from err
    return out


# --- message content ------------------------------------------------------------------------------------------


def _frame_messages(frame: CameraFrame, specs: dict[str, CameraSpec], depth_encoding: str) -> list[RosMessage]:
    spec = specs.get(frame.camera)
    if spec is None:
        raise SynthError(f"Frame of unknown camera {frame.camera!r}; cameras are: {', '.join(specs)}")
    intr = spec.intrinsics
    h, w = int(intr.height), int(intr.width)
    rgb = np.asarray(frame.rgb)
    depth = np.asarray(frame.depth_m)
    if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
        raise SynthError(
            f"Camera {frame.camera!r} frame {frame.index}: expected rgb (H, W, 3) = ({h}, {w}, 3) uint8, "
            f"found {rgb.shape} {rgb.dtype}"
        )
    if depth.shape != (h, w):
        raise SynthError(
            f"Camera {frame.camera!r} frame {frame.index}: expected depth (H, W) = ({h}, {w}), found {depth.shape}"
        )
    if depth_encoding == "16UC1":
        d = np.nan_to_num(depth.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        depth_data = np.clip(np.rint(d * 1000.0), 0, 65535).astype("<u2")
        bytes_per_pixel = 2
    else:
        depth_data = depth.astype("<f4")
        depth_data[~(depth_data > 0)] = np.nan
        bytes_per_pixel = 4
    stamp = int(frame.t_ns)
    log_ns = frame.t_true_ns + IMAGE_LATENCY_NS  # the recorder's clock: true time + latency, not the stamp
    header = {"seq": int(frame.index), "stamp": stamp, "frame_id": spec.optical_frame}
    info = _camera_info(spec, header)
    topics = camera_topics(spec.name)
    rgb_msg = {
        "header": header,
        "height": h,
        "width": w,
        "encoding": "rgb8",
        "is_bigendian": 0,
        "step": w * 3,
        "data": np.ascontiguousarray(rgb).reshape(-1),
    }
    depth_msg = {
        "header": header,
        "height": h,
        "width": w,
        "encoding": depth_encoding,
        "is_bigendian": 0,
        "step": w * bytes_per_pixel,
        "data": np.ascontiguousarray(depth_data).view(np.uint8).reshape(-1),
    }
    return [
        RosMessage(topics["rgb"], log_ns, _IMAGE, rgb_msg),
        RosMessage(topics["rgb_info"], log_ns, _INFO, info),
        RosMessage(topics["depth"], log_ns, _IMAGE, depth_msg),
        RosMessage(topics["depth_info"], log_ns, _INFO, info),
    ]


def _camera_info(spec: CameraSpec, header: dict[str, Any]) -> dict[str, Any]:
    intr = spec.intrinsics
    K = np.asarray(intr.K, dtype=np.float64).reshape(3, 3)
    model = str(intr.distortion_model)
    D = np.asarray(intr.D, dtype=np.float64).reshape(-1)
    if model == "none":
        if np.any(D != 0):
            raise SynthError(f"Camera {spec.name!r}: distortion model 'none' with non-zero coefficients {D.tolist()}")
        model, D = "plumb_bob", np.zeros(5)
    P = np.zeros((3, 4))
    P[:, :3] = K
    return {
        "header": header,
        "height": int(intr.height),
        "width": int(intr.width),
        "distortion_model": model,
        "d": D,
        "k": K.reshape(-1),
        "r": np.eye(3).reshape(-1),
        "p": P.reshape(-1),
    }


def _robot_messages(episode: SyntheticEpisodeLike) -> Iterator[RosMessage]:
    robot = episode.robot
    t_ns = np.asarray(robot.t_ns, dtype=np.int64)
    n = len(t_ns)
    joint_pos = np.asarray(robot.joint_pos, dtype=np.float64).reshape(n, -1)
    joint_vel = np.asarray(robot.joint_vel, dtype=np.float64).reshape(n, -1)
    finger_pos = np.asarray(robot.finger_pos, dtype=np.float64).reshape(n, -1)
    ee_pose = np.asarray(robot.ee_pose, dtype=np.float64).reshape(n, 7)
    finger_vel: np.ndarray = np.zeros_like(finger_pos)
    if n >= 2:
        finger_vel = np.asarray(np.gradient(finger_pos, t_ns.astype(np.float64) * 1e-9, axis=0))
    names = [*robot.joint_names, *robot.finger_names]
    if len(names) != joint_pos.shape[1] + finger_pos.shape[1]:
        raise SynthError(
            f"Robot: {len(names)} joint names but {joint_pos.shape[1]} arm + {finger_pos.shape[1]} finger positions"
        )
    base, ee = episode.meta.base_frame, episode.meta.ee_frame
    for i in range(n):
        stamp = int(t_ns[i])
        log_ns = stamp + ROBOT_LATENCY_NS
        joints = {
            "header": {"seq": i, "stamp": stamp, "frame_id": ""},
            "name": names,
            "position": np.concatenate([joint_pos[i], finger_pos[i]]),
            "velocity": np.concatenate([joint_vel[i], finger_vel[i]]),
            "effort": np.zeros(0),
        }
        yield RosMessage("/joint_states", log_ns, _JOINTS, joints)
        tf = {
            "header": {"seq": i, "stamp": stamp, "frame_id": base},
            "child_frame_id": ee,
            "transform": {
                "translation": dict(zip("xyz", map(float, ee_pose[i, :3]))),
                "rotation": dict(zip("xyzw", map(float, ee_pose[i, 3:]))),
            },
        }
        yield RosMessage("/tf", log_ns, _TF, {"transforms": [tf]})


def _transform(T: np.ndarray) -> dict[str, Any]:
    from dynarend_data.geometry.se3 import matrix_to_quat_xyzw

    q = matrix_to_quat_xyzw(T[:3, :3])
    return {
        "translation": dict(zip("xyz", map(float, T[:3, 3]))),
        "rotation": dict(zip("xyzw", map(float, q))),
    }


# --- serialisation ----------------------------------------------------------------------------------------------


def _check_suffix(out: Path, suffix: str, fmt: str) -> None:
    if out.suffix != suffix:
        raise SynthError(f"Output {out} for format {fmt!r}: expected a file name ending in {suffix!r}")


@lru_cache(maxsize=1)
def _ros1_typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.ROS1_NOETIC)
    if _TF not in typestore.fielddefs:
        typestore.register(get_types_from_msg(TF_MSGDEF_ROS1, _TF))
    return typestore


@lru_cache(maxsize=1)
def _ros2_typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def _qos(latched: bool) -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    infinite = QosTime(sec=2147483647, nsec=4294967295)
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=1 if latched else 10,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        deadline=infinite,
        lifespan=infinite,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=infinite,
        avoid_ros_namespace_conventions=False,
    )


_NUMPY_DTYPES = {
    "bool": np.bool_,
    "byte": np.uint8,
    "char": np.uint8,
    "int8": np.int8,
    "uint8": np.uint8,
    "int16": np.int16,
    "uint16": np.uint16,
    "int32": np.int32,
    "uint32": np.uint32,
    "int64": np.int64,
    "uint64": np.uint64,
    "float32": np.float32,
    "float64": np.float64,
}


def _to_typestore(typestore: Any, msgtype: str, fields: dict[str, Any], *, ros1: bool) -> Any:
    """Build a rosbags message object of ``msgtype`` from neutral fields (ROS1 upper-case names matched too)."""
    return _walk(typestore, msgtype, fields, lambda name, kwargs: typestore.types[name](**kwargs), ros1=ros1)


def _to_plain(typestore: Any, msgtype: str, fields: dict[str, Any]) -> dict[str, Any]:
    """Build the plain-dict form of a message that mcap-ros2-support encodes (bytes for uint8 arrays)."""
    out = _walk(typestore, msgtype, fields, lambda _name, kwargs: kwargs, ros1=False, plain=True)
    return dict(out)


def _walk(
    typestore: Any,
    msgtype: str,
    fields: dict[str, Any],
    make: Callable[[str, dict[str, Any]], Any],
    *,
    ros1: bool,
    plain: bool = False,
) -> Any:
    from rosbags.interfaces import Nodetype

    if msgtype == _TIME and not isinstance(fields, dict):
        ns = int(fields)
        return make(msgtype, {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000})
    _, fielddefs = typestore.fielddefs[msgtype]
    used: set[str] = set()
    kwargs: dict[str, Any] = {}
    for name, (nodetype, detail) in fielddefs:
        key = name if name in fields else name.lower()
        value = fields.get(key)
        if key in fields:
            used.add(key)
        if nodetype == Nodetype.BASE:
            kwargs[name] = _base_value(detail[0], value)
        elif nodetype == Nodetype.NAME:
            kwargs[name] = _walk(typestore, detail, {} if value is None else value, make, ros1=ros1, plain=plain)
        else:
            (subtype, subdetail), count = detail
            if subtype == Nodetype.BASE:
                kwargs[name] = _base_array(subdetail[0], value, count if nodetype == Nodetype.ARRAY else 0, plain)
            else:
                items = [] if value is None else list(value)
                kwargs[name] = [_walk(typestore, subdetail, item, make, ros1=ros1, plain=plain) for item in items]
    unknown = set(fields) - used - (set() if ros1 else set(_ROS1_ONLY_FIELDS))
    if unknown:
        raise SynthError(f"Message {msgtype}: unknown fields {sorted(unknown)}")
    return make(msgtype, kwargs)


def _base_value(typename: str, value: Any) -> Any:
    if typename == "string":
        return "" if value is None else str(value)
    if typename == "bool":
        return bool(value) if value is not None else False
    if typename.startswith("float"):
        return 0.0 if value is None else float(value)
    return 0 if value is None else int(value)


def _base_array(typename: str, value: Any, count: int, plain: bool) -> Any:
    if typename == "string":
        return [] if value is None else [str(v) for v in value]
    dtype = _NUMPY_DTYPES[typename]
    arr: np.ndarray
    arr = np.zeros(count, dtype=dtype) if value is None else np.ascontiguousarray(value, dtype=dtype).reshape(-1)
    if count and arr.size != count:
        raise SynthError(f"Array of {typename}: expected {count} values, found {arr.size}")
    if not plain:
        return arr
    return arr.tobytes() if dtype is np.uint8 else arr.tolist()
