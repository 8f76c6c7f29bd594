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
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from dynarend_data.errors import DynarendError, SynthError
from dynarend_data.synthetic.writers import DEPTH_ENCODINGS, atomic_output

if TYPE_CHECKING:
    from dynarend_data.synthetic.types import CameraFrame, CameraSpec, SyntheticEpisodeLike

__all__ = [
    "DRIVER_LAYOUTS",
    "IMAGE_LATENCY_NS",
    "LAYOUTS",
    "ROBOT_LATENCY_NS",
    "R_LINK_OPTICAL",
    "DriverLayout",
    "RosMessage",
    "build_messages",
    "camera_topics",
    "depth_camera",
    "driver_namespace",
    "layout_transforms",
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


def build_messages(
    episode: SyntheticEpisodeLike, *, depth_encoding: str = "16UC1", layout: str = "dynarend", ros2: bool = True
) -> Iterator[RosMessage]:
    """Yield every message of the recording in log-time order (frames are rendered lazily as they are reached).

    Args:
        episode: the episode.
        depth_encoding: ``16UC1`` (millimetres) or ``32FC1`` (metres).
        layout: the topic layout, one of :data:`LAYOUTS` (see :data:`DRIVER_LAYOUTS`); the unaligned depth of a
            driver layout is rendered from its depth camera (:func:`depth_camera`) through ``episode.render``.
        ros2: message types and names of a ROS2 recording (realsense-ros 4.x namespaces, its header-less
            Extrinsics); False for ROS1.

    Raises:
        SynthError: unknown depth encoding or layout, a frame whose image size does not match its camera, a bad
            mount pose, a ROS2-only layout in ROS1, a driver layout for an episode that cannot render.
    """
    _layout(layout)
    if layout != "dynarend" and not callable(getattr(episode, "render", None)):
        raise SynthError(f"Layout {layout!r} renders a depth camera: expected an episode with render(), such as "
                         f"SyntheticEpisode; found {type(episode).__name__}")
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
        for parent, child, T in layout_transforms(episode, layout, ros2=ros2)
    ]
    yield RosMessage("/tf_static", t_first, _TF, {"transforms": transforms}, latched=True)
    yield RosMessage("/instruction", t_first, _STRING, {"data": episode.meta.instruction}, latched=True)
    yield from _extrinsics_messages(episode, layout, t_first, ros2=ros2)

    all_frames = frames if first_frame is None else itertools.chain([first_frame], frames)
    camera_stream = (
        msg for frame in all_frames for msg in (
            _frame_messages(frame, specs, depth_encoding) if layout == "dynarend"
            else _layout_frame_messages(frame, specs, depth_encoding, layout, episode, ros2=ros2)
        )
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
    layout: str | None = None,
) -> Path:
    """Write the episode as a ROS1 bag file (``rosbags.rosbag1``, Noetic message definitions).

    Args:
        episode: the episode.
        out: the ``.bag`` file to create.
        overwrite: replace an existing file.
        depth_encoding: ``16UC1`` or ``32FC1``.
        messages: write these instead of :func:`build_messages` of the episode (tests use it to record
            deliberately broken recordings through the real writer).
        layout: topic layout (:data:`LAYOUTS`); default the episode config's ``driver_layout``, else dynarend.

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
            _write_bag(
                writer, typestore, _stream(episode, messages, depth_encoding, layout, ros2=False),
                lambda msg: writer.add_connection(msg.topic, msg.msgtype, typestore=typestore,
                                                  callerid="/dynarend_synth", latching=1 if msg.latched else None),
                ros1=True,
            )
    except DynarendError:
        raise
    except Exception as err:
        raise SynthError(f"Writing ROS1 bag {out}: {err}") from err
    return out


def _stream(episode: SyntheticEpisodeLike, messages: Iterable[RosMessage] | None, depth_encoding: str,
            layout: str | None, *, ros2: bool) -> Iterable[RosMessage]:
    """``messages`` when given, else the episode's own (:func:`build_messages`)."""
    if messages is not None:
        return messages
    return build_messages(episode, depth_encoding=depth_encoding, layout=_layout_of(episode, layout), ros2=ros2)


def _write_bag(writer: Any, typestore: Any, stream: Iterable[RosMessage], add_connection: Any, *, ros1: bool) -> None:
    """Write ``stream`` through a rosbags writer: one connection per topic (``add_connection(msg)``), in order."""
    connections: dict[str, Any] = {}
    for msg in stream:
        conn = connections.get(msg.topic)
        if conn is None:
            conn = connections[msg.topic] = add_connection(msg)
        obj = _to_typestore(typestore, msg.msgtype, msg.fields, ros1=ros1)
        raw = typestore.serialize_ros1(obj, msg.msgtype) if ros1 else typestore.serialize_cdr(obj, msg.msgtype)
        writer.write(conn, msg.log_ns, raw)


def write_ros2(
    episode: SyntheticEpisodeLike,
    out: Path,
    *,
    storage: str = "sqlite3",
    overwrite: bool = False,
    depth_encoding: str = "16UC1",
    messages: Iterable[RosMessage] | None = None,
    layout: str | None = None,
) -> Path:
    """Write the episode as a ROS2 bag directory (``rosbags.rosbag2``, Humble message definitions, version 9).

    Args:
        episode: the episode.
        out: the bag directory to create.
        storage: ``sqlite3`` or ``mcap``.
        overwrite: replace an existing bag.
        depth_encoding: ``16UC1`` or ``32FC1``.
        messages: write these instead of :func:`build_messages` of the episode.
        layout: topic layout (:data:`LAYOUTS`); default the episode config's ``driver_layout``, else dynarend.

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
            _write_bag(
                writer, typestore, _stream(episode, messages, depth_encoding, layout, ros2=True),
                lambda msg: writer.add_connection(msg.topic, msg.msgtype, typestore=typestore,
                                                  offered_qos_profiles=[_qos(msg.latched)]),
                ros1=False,
            )
    except DynarendError:
        raise
    except Exception as err:
        raise SynthError(f"Writing ROS2 bag {out} ({storage}): {err}") from err
    return out


def write_mcap(
    episode: SyntheticEpisodeLike,
    out: Path,
    *,
    overwrite: bool = False,
    depth_encoding: str = "16UC1",
    layout: str | None = None,
) -> Path:
    """Write the episode as a bare MCAP file (``ros2`` profile, CDR messages, ``ros2msg`` schemas).

    Messages are encoded by mcap-ros2-support from plain dicts, with the ROS2 msg definitions generated from the
    rosbags Humble typestore. Log time and publish time are both the record time.

    Args:
        episode: the episode.
        out: the ``.mcap`` file to create.
        overwrite: replace an existing file.
        depth_encoding: ``16UC1`` or ``32FC1``.
        layout: topic layout (:data:`LAYOUTS`); default the episode config's ``driver_layout``, else dynarend.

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
            for msg in build_messages(
                episode, depth_encoding=depth_encoding, layout=_layout_of(episode, layout), ros2=True
            ):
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
    """The messages of one frame in the dynarend layout (:func:`camera_topics`)."""
    return _layout_frame_messages(frame, specs, depth_encoding, "dynarend", None, ros2=True)


def _layout_frame_messages(
    frame: CameraFrame,
    specs: dict[str, CameraSpec],
    depth_encoding: str,
    layout: str,
    episode: SyntheticEpisodeLike | None,
    *,
    ros2: bool,
) -> list[RosMessage]:
    """The messages of one frame in ``layout``: colour, then raw depth, then registered depth, each + camera_info.

    Raw depth (layouts with :attr:`DriverLayout.depth`) is the exact depth of the depth camera
    (:func:`depth_camera`), rendered by ``episode.render`` at the frame's true time; the colour frame's depth
    realism (noise, holes) is not applied to it. Registered depth is the colour camera's own depth.
    """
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
    lay = _layout(layout)
    ns, p = driver_namespace(layout, spec.name, len(specs), ros2=ros2)
    stamp = int(frame.t_ns)
    log_ns = frame.t_true_ns + IMAGE_LATENCY_NS  # the recorder's clock: true time + latency, not the stamp
    header = {"seq": int(frame.index), "stamp": stamp, "frame_id": lay.color_frame.format(p=p)}
    info = _camera_info(spec, header)
    if lay.rgb_encoding == "bgra8":  # Azure Kinect: BGRA32 straight from the sensor
        alpha = np.full((h, w, 1), 255, np.uint8)
        rgb_msg = _image_msg(header, np.concatenate([rgb[..., ::-1], alpha], axis=-1), "bgra8", 4)
    else:
        rgb_msg = _image_msg(header, rgb, "rgb8", 3)
    out = [RosMessage(f"{ns}/{lay.rgb[0]}", log_ns, _IMAGE, rgb_msg),
           RosMessage(f"{ns}/{lay.rgb[1]}", log_ns, _INFO, info)]
    if lay.depth is not None:
        if episode is None:
            raise SynthError(f"Layout {layout!r}: rendering the depth camera needs the episode")
        depth_K, T_color_depth = depth_camera(spec)
        T_base_depth = np.asarray(frame.T_base_cam, dtype=np.float64) @ T_color_depth
        raw = episode.render(depth_K, T_base_depth, frame.t_true_ns, spec.far).depth_m  # type: ignore[attr-defined]
        raw_data, raw_bpp = _depth_data(np.asarray(raw), depth_encoding)
        raw_header = {**header, "frame_id": lay.depth_frame.format(p=p)}
        raw_info = _camera_info(replace(spec, intrinsics=depth_K), raw_header)
        out += [RosMessage(f"{ns}/{lay.depth[0]}", log_ns, _IMAGE, _image_msg(raw_header, raw_data, depth_encoding,
                                                                            raw_bpp)),
                RosMessage(f"{ns}/{lay.depth[1]}", log_ns, _INFO, raw_info)]
    if lay.registered is not None:
        depth_data, bytes_per_pixel = _depth_data(depth, depth_encoding)
        out += [RosMessage(f"{ns}/{lay.registered[0]}", log_ns, _IMAGE,
                           _image_msg(header, depth_data, depth_encoding, bytes_per_pixel)),
                RosMessage(f"{ns}/{lay.registered[1]}", log_ns, _INFO, info)]
    return out


def _layout_of(episode: SyntheticEpisodeLike, layout: str | None) -> str:
    """``layout``, else the episode config's ``driver_layout``, else ``dynarend``."""
    if layout is not None:
        return layout
    return str(getattr(getattr(episode, "config", None), "driver_layout", "dynarend"))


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


# --- driver layouts -------------------------------------------------------------------------------------------

LAYOUTS = ("dynarend", "realsense-ros", "realsense-ros-unaligned", "azure-kinect", "orbbec", "plain")
"""Topic layouts of :func:`build_messages` (``layout=``); see :class:`DriverLayout` and :data:`DRIVER_LAYOUTS`."""

DEPTH_CAMERA_SCALE = 0.875
"""Depth image size of the unaligned layouts, as a fraction of the colour image size (rounded)."""
DEPTH_CAMERA_FOCAL_SCALE = 0.65
"""Depth focal length as a fraction of the colour one: a wider depth field of view, as on a D435 or Azure Kinect."""
DEPTH_CAMERA_PRINCIPAL_OFFSET = (0.7, -0.4)
"""Principal point of the depth camera, pixels from its image centre (off centre, so an x/y mix-up shows)."""
T_COLOR_DEPTH_TRANSLATION_M = (0.0149, 0.0010, 0.0005)
"""Depth camera origin in colour-camera (optical) coordinates: 1.49 cm to its right, as on a D435i (realsense-ros
README, 'Extrinsics from sensor A to sensor B': "DEPTH sensor is on the right of RGB by 0.0148m")."""
T_COLOR_DEPTH_EULER_DEG = (0.5, -1.0, 0.3)
"""Rotation of the depth camera in the colour camera (x, y, z Euler degrees): larger than a real D435's ~0.5 deg
so that a transposed (row- vs column-major) rotation moves points by more than 1 cm at 1 m."""

_RS1_EXTRINSICS = "realsense2_camera/msg/Extrinsics"
_RS2_EXTRINSICS = "realsense2_camera_msgs/msg/Extrinsics"
_OB_EXTRINSICS = "orbbec_camera_msgs/msg/Extrinsics"
EXTRINSICS_MSGDEF_ROS1 = "std_msgs/Header header\nfloat64[9] rotation\nfloat64[3] translation\n"
"""``realsense2_camera/msg/Extrinsics.msg`` of realsense-ros 2.x (ros1-legacy), also OrbbecSDK_ROS2's
``orbbec_camera_msgs/msg/Extrinsics.msg``."""
EXTRINSICS_MSGDEF_ROS2 = "float64[9] rotation\nfloat64[3] translation\n"
"""``realsense2_camera_msgs/msg/Extrinsics.msg`` of realsense-ros 4.x (no header)."""


@dataclass(frozen=True)
class DriverLayout:
    """Topic names, encodings and frames one RGB-D driver publishes, per camera.

    Topic fields are relative to the camera's namespace (:func:`driver_namespace`); ``None`` = not published.
    Frame fields are formatted with ``p``, the driver's camera name / tf prefix.

    Attributes:
        name: the layout name (:data:`LAYOUTS`).
        rgb: colour image and its camera_info.
        rgb_encoding: ``rgb8`` or ``bgra8``.
        depth: depth in the depth camera's own frame, size and intrinsics, and its camera_info.
        registered: depth registered onto the colour camera, and its camera_info (the colour intrinsics).
        extrinsics: ``(topic, ROS1 type, ROS2 type, numpy order of the rotation)`` of the depth-to-colour
            extrinsic, or None.
        color_frame: header.frame_id of colour images and registered depth.
        depth_frame: header.frame_id of depth images.
        source: the driver documentation / source followed.
    """

    name: str
    rgb: tuple[str, str]
    rgb_encoding: str
    depth: tuple[str, str] | None
    registered: tuple[str, str] | None
    extrinsics: tuple[str, str | None, str, str] | None
    color_frame: str
    depth_frame: str
    source: str


DRIVER_LAYOUTS: dict[str, DriverLayout] = {
    "dynarend": DriverLayout(
        "dynarend", ("color/image_raw", "color/camera_info"), "rgb8", None,
        ("aligned_depth_to_color/image_raw", "aligned_depth_to_color/camera_info"), None,
        "{p}_color_optical_frame", "{p}_color_optical_frame", "this module's own layout (the default)",
    ),
    "realsense-ros": DriverLayout(
        "realsense-ros", ("color/image_raw", "color/camera_info"), "rgb8",
        ("depth/image_rect_raw", "depth/camera_info"),
        ("aligned_depth_to_color/image_raw", "aligned_depth_to_color/camera_info"),
        ("extrinsics/depth_to_color", _RS1_EXTRINSICS, _RS2_EXTRINSICS, "F"),
        "{p}_color_optical_frame", "{p}_depth_optical_frame",
        "IntelRealSense/realsense-ros README 'Published Topics' with align_depth:=true; rs_node_setup.cpp; tfs.cpp",
    ),
    "realsense-ros-unaligned": DriverLayout(
        "realsense-ros-unaligned", ("color/image_raw", "color/camera_info"), "rgb8",
        ("depth/image_rect_raw", "depth/camera_info"), None,
        ("extrinsics/depth_to_color", _RS1_EXTRINSICS, _RS2_EXTRINSICS, "F"),
        "{p}_color_optical_frame", "{p}_depth_optical_frame",
        "IntelRealSense/realsense-ros README 'Published Topics' (default: align_depth off)",
    ),
    "azure-kinect": DriverLayout(
        "azure-kinect", ("rgb/image_raw", "rgb/camera_info"), "bgra8",
        ("depth/image_raw", "depth/camera_info"), ("depth_to_rgb/image_raw", "depth_to_rgb/camera_info"), None,
        "{p}rgb_camera_link", "{p}depth_camera_link",
        "microsoft/Azure_Kinect_ROS_Driver docs/usage.md 'Topics'; k4a_calibration_transform_data.cpp",
    ),
    "orbbec": DriverLayout(
        "orbbec", ("color/image_raw", "color/camera_info"), "rgb8", ("depth/image_raw", "depth/camera_info"), None,
        ("depth_to_color", None, _OB_EXTRINSICS, "C"), "{p}_color_optical_frame", "{p}_depth_optical_frame",
        "orbbec/OrbbecSDK_ROS2 ob_camera_node.cpp (image/camera_info publishers, depth_to_color extrinsics)",
    ),
    "plain": DriverLayout(
        "plain", ("image_raw", "camera_info"), "rgb8", None, ("depth/image_raw", "depth/camera_info"), None,
        "{p}_color_optical_frame", "{p}_color_optical_frame",
        "ros-perception/image_common: image_transport <ns>/image_raw + camera_info_manager <ns>/camera_info",
    ),
}
"""Every layout: the per-camera topics, encodings, frames and extrinsics publication of its driver.

- ``dynarend``: ``/{cam}/color/*`` + ``/{cam}/aligned_depth_to_color/*`` (module docstring).
- ``realsense-ros``: realsense-ros with ``align_depth:=true``: ``color/image_raw`` (``rgb8``),
  ``depth/image_rect_raw`` (``16UC1`` mm in ``camera_depth_optical_frame``, the depth camera's own size and
  intrinsics), ``aligned_depth_to_color/image_raw`` (colour grid and frame) with their ``camera_info``s, and the
  latched ``extrinsics/depth_to_color`` (``realsense2_camera/Extrinsics`` with a header, frame_id
  ``depth_to_color_extrinsics``, in ROS1; ``realsense2_camera_msgs/msg/Extrinsics`` without one in ROS2):
  ``depth_profile.get_extrinsics_to(color_profile)``, rotation column-major, translation in metres.
  ``realsense-ros-unaligned`` is the default ``align_depth:=false``: no ``aligned_depth_to_color``.
  Namespace ``/camera`` (ROS1 2.x) or ``/camera/camera`` (ROS2 4.x: ``/<camera_namespace>/<camera_name>``).
  tf: ``camera_link`` (at the depth camera, the base stream) -> ``camera_depth_frame`` -> ``*_optical_frame``,
  ``camera_link`` -> ``camera_color_frame`` -> ``camera_color_optical_frame``; in ROS1 with ``align_depth:=true``
  the latched ``/tf_static`` holds ``camera_link`` -> ``camera_aligned_depth_to_color_frame`` ->
  ``camera_color_optical_frame`` in place of the last edge (tf2_ros's StaticTransformBroadcaster keeps one
  transform per child frame; ros1-legacy base_realsense_node.cpp publishes both), leaving ``camera_color_frame``
  a leaf. Colour ``rgb8``, depth ``16UC1`` (``Z16``, millimetres at the default depth units).
- ``azure-kinect``: ``rgb/image_raw`` (``bgra8``), ``depth/image_raw`` (in ``depth_camera_link``; ``16UC1`` mm,
  the driver's ``depth_unit`` default, or ``32FC1`` metres; docs/usage.md still says 32FC1 only),
  ``depth_to_rgb/image_raw`` (registered, in ``rgb_camera_link``), each with its ``camera_info``; no extrinsics
  topic: ``/tf_static`` holds ``camera_base`` -> ``depth_camera_link`` -> ``rgb_camera_link`` (the driver's
  ``publishRgbToDepthTf``: parent depth, child rgb). Topics without a namespace, frames without a tf_prefix.
  (The driver's cosmetic ``camera_base`` tilt is not reproduced: ``camera_base`` is the depth camera's REP 103
  body frame here.)
- ``orbbec``: OrbbecSDK_ROS2 with ``depth_registration`` off (its default): ``/camera/color/image_raw``
  (``rgb8``), ``/camera/depth/image_raw`` (``16UC1`` mm, depth camera), their ``camera_info``s and
  ``/camera/depth_to_color`` (``orbbec_camera_msgs/msg/Extrinsics``: header frame_id ``depth_to_color_extrinsics``,
  rotation row-major as the driver's ``rotationMatrixToQuaternion`` reads it, translation in metres after
  ``obExtrinsicsToMsg``'s / 1000), published by the 1.x driver (``main``) always and by 2.x (``v2-main``) only with
  ``enable_publish_extrinsic:=true``: without it the extrinsic is on ``/tf_static`` only. tf: ``camera_link`` ->
  ``camera_depth_frame`` (identity) -> ``camera_depth_optical_frame``, ``camera_depth_frame`` ->
  ``camera_color_frame`` -> ``camera_color_optical_frame``. ROS2 only (the driver is a ROS2 package).
- ``plain``: ``/{ns}/image_raw`` + ``/{ns}/camera_info`` and a registered ``/{ns}/depth/image_raw`` +
  ``/{ns}/depth/camera_info``.

With one camera the namespace is the driver's default (``/camera``, ``/camera/camera``, none for Azure); with
several, each camera's name (``/front/...``, ``/front/front/...`` in ROS2 realsense-ros, tf prefix ``front_``
for Azure), as the drivers' multi-camera launch files do.
"""


def driver_namespace(layout: str, camera: str, n_cameras: int, *, ros2: bool) -> tuple[str, str]:
    """The topic namespace and frame prefix ``p`` of one camera in a layout.

    Args:
        layout: one of :data:`LAYOUTS`.
        camera: the camera's name.
        n_cameras: number of cameras in the recording (one camera takes the driver's default name).
        ros2: a ROS2 recording (realsense-ros 4.x nests ``/<camera_namespace>/<camera_name>``).

    Returns:
        ``(namespace, p)``: e.g. ``("/camera/camera", "camera")``; Azure ``("", "")`` or ``("/front", "front_")``.
    """
    single = n_cameras == 1
    if layout == "dynarend":
        return f"/{camera}", camera
    if layout == "azure-kinect":
        return ("", "") if single else (f"/{camera}", f"{camera}_")
    name = "camera" if single else camera
    if layout.startswith("realsense-ros") and ros2:
        return f"/{name}/{name}", name
    return f"/{name}", name


def depth_camera(spec: CameraSpec) -> tuple[Any, np.ndarray]:
    """The depth camera of an unaligned layout: its intrinsics and ``T_color_depth``.

    Its image is :data:`DEPTH_CAMERA_SCALE` of the colour size with a :data:`DEPTH_CAMERA_FOCAL_SCALE` focal
    length (a wider view), off-centre by :data:`DEPTH_CAMERA_PRINCIPAL_OFFSET`, undistorted (realsense-ros's
    ``image_rect_raw``); it sits at :data:`T_COLOR_DEPTH_TRANSLATION_M`, rotated by
    :data:`T_COLOR_DEPTH_EULER_DEG`, in the colour camera.

    Returns:
        ``(depth intrinsics, (4, 4) T_color_depth)``: depth-camera coordinates into colour-camera coordinates.
    """
    from dynarend_data.geometry.cameras import CameraIntrinsics
    from dynarend_data.geometry.se3 import euler_xyz_to_matrix, make_transform

    c = spec.intrinsics
    w = max(16, round(c.width * DEPTH_CAMERA_SCALE))
    h = max(16, round(c.height * DEPTH_CAMERA_SCALE))
    f = DEPTH_CAMERA_FOCAL_SCALE * w / c.width
    dx, dy = DEPTH_CAMERA_PRINCIPAL_OFFSET
    K = CameraIntrinsics(w, h, c.fx * f, c.fy * f, w / 2 + dx, h / 2 + dy)
    R = euler_xyz_to_matrix(np.radians(np.asarray(T_COLOR_DEPTH_EULER_DEG)))
    return K, make_transform(R, np.asarray(T_COLOR_DEPTH_TRANSLATION_M))


def layout_transforms(episode: SyntheticEpisodeLike, layout: str, *, ros2: bool) -> list[tuple[str, str, np.ndarray]]:
    """The static transforms a layout's driver publishes, as (parent, child, (4, 4) T_parent_child).

    ``dynarend`` and ``plain``: :func:`static_transforms` (with the plain layout's frame names). The realsense-ros and
    Orbbec layouts: ``{p}_link`` at the depth camera (the base stream), ``{p}_link`` -> ``{p}_depth_frame`` (identity)
    -> ``{p}_depth_optical_frame`` and ``{p}_link`` (Orbbec: ``{p}_depth_frame``) -> ``{p}_color_frame`` ->
    ``{p}_color_optical_frame`` (ROS1 realsense-ros with aligned depth: via ``{p}_aligned_depth_to_color_frame``, see
    :data:`DRIVER_LAYOUTS`). Azure Kinect: ``{p}camera_base`` -> ``{p}depth_camera_link`` -> ``{p}rgb_camera_link``
    (parent depth, child colour: the inverse of the depth-to-colour extrinsic). The first edge hangs off
    ``meta.base_frame`` (fixed camera) or ``meta.ee_frame`` (wrist camera), so every chain gives ``T_base_cam``.

    Raises:
        SynthError: unknown layout or a bad mount pose.
    """
    spec_layout = _layout(layout)
    base = static_transforms(episode)
    if layout == "dynarend":
        return base
    from dynarend_data.geometry.se3 import invert

    T_link_optical = np.eye(4)
    T_link_optical[:3, :3] = R_LINK_OPTICAL
    out: list[tuple[str, str, np.ndarray]] = []
    n = len(episode.cameras)
    for k, cam in enumerate(episode.cameras):
        parent = base[2 * k][0]
        T_parent_color = base[2 * k][2] @ base[2 * k + 1][2]
        _, p = driver_namespace(layout, cam.name, n, ros2=ros2)
        color = spec_layout.color_frame.format(p=p)
        if layout == "plain":
            link = f"{p}_link"
            out += [(parent, link, T_parent_color @ invert(T_link_optical)), (link, color, T_link_optical)]
            continue
        _, T_color_depth = depth_camera(cam)
        T_parent_depth = T_parent_color @ T_color_depth
        depth = spec_layout.depth_frame.format(p=p)
        if layout == "azure-kinect":
            body = f"{p}camera_base"
            out += [(parent, body, T_parent_depth @ invert(T_link_optical)), (body, depth, T_link_optical),
                    (depth, color, invert(T_color_depth))]
            continue
        T_parent_link = T_parent_depth @ invert(T_link_optical)
        T_link_color_body = invert(T_parent_link) @ T_parent_color @ invert(T_link_optical)
        # Orbbec hangs the colour frame off the base stream's frame (ob_camera_node.cpp publishStaticTransforms:
        # frame_id_[base_stream_] -> frame_id_[COLOR]); realsense-ros off camera_link (tfs.cpp, _base_frame_id).
        # Both are the same place here: camera_link -> depth_frame is the identity.
        color_parent = f"{p}_depth_frame" if layout == "orbbec" else f"{p}_link"
        edges = [
            (parent, f"{p}_link", T_parent_link),
            (f"{p}_link", f"{p}_depth_frame", np.eye(4)),
            (f"{p}_depth_frame", depth, T_link_optical.copy()),
            (color_parent, f"{p}_color_frame", T_link_color_body),
            (f"{p}_color_frame", color, T_link_optical.copy()),
        ]
        if layout == "realsense-ros" and not ros2:
            # ros1-legacy with align_depth:=true also publishes camera_link -> camera_aligned_depth_to_color_frame
            # -> camera_color_optical_frame (base_realsense_node.cpp calcAndPublishStaticTransform); tf2_ros's
            # StaticTransformBroadcaster keeps one transform per child_frame_id, so that edge replaces
            # camera_color_frame -> camera_color_optical_frame in place in the latched /tf_static message.
            aligned = f"{p}_aligned_depth_to_color_frame"
            edges[4] = (aligned, color, T_link_optical.copy())
            edges.append((f"{p}_link", aligned, T_link_color_body.copy()))
        out += edges
    return out


def _layout(layout: str) -> DriverLayout:
    if layout not in DRIVER_LAYOUTS:
        raise SynthError(f"Unknown topic layout {layout!r}; expected one of: {', '.join(LAYOUTS)}")
    return DRIVER_LAYOUTS[layout]


def _extrinsics_messages(
    episode: SyntheticEpisodeLike, layout: str, t_first: int, *, ros2: bool
) -> list[RosMessage]:
    """The latched depth-to-colour Extrinsics message of each camera, where the layout's driver publishes one."""
    spec = _layout(layout)
    if spec.extrinsics is None:
        return []
    suffix, type1, type2, order = spec.extrinsics
    msgtype = type2 if ros2 else type1
    if msgtype is None:
        raise SynthError(
            f"Layout {layout!r} follows a ROS2-only driver ({spec.source}); write it as a ROS2 bag or mcap"
        )
    out = []
    for cam in episode.cameras:
        ns, _ = driver_namespace(layout, cam.name, len(episode.cameras), ros2=ros2)
        _, T_color_depth = depth_camera(cam)
        fields: dict[str, Any] = {
            "rotation": T_color_depth[:3, :3].reshape(-1, order=order),  # type: ignore[call-overload]
            "translation": T_color_depth[:3, 3].copy(),
        }
        if msgtype != _RS2_EXTRINSICS:  # the ROS1 message and Orbbec's carry a header
            fields["header"] = {"stamp": t_first, "frame_id": "depth_to_color_extrinsics"}
        out.append(RosMessage(f"{ns}/{suffix}", t_first, msgtype, fields, latched=True))
    return out


def _image_msg(header: dict[str, Any], data: np.ndarray, encoding: str, bytes_per_pixel: int) -> dict[str, Any]:
    h, w = data.shape[:2]
    return {
        "header": header,
        "height": h,
        "width": w,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": w * bytes_per_pixel,
        "data": np.ascontiguousarray(data).view(np.uint8).reshape(-1),
    }


def _depth_data(depth: np.ndarray, depth_encoding: str) -> tuple[np.ndarray, int]:
    """Depth in metres as the recorded array: ``16UC1`` rounded millimetres (0 = none) or ``32FC1`` (NaN = none)."""
    if depth_encoding == "16UC1":
        d = np.nan_to_num(depth.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0)
        return np.clip(np.rint(d * 1000.0), 0, 65535).astype("<u2"), 2
    data = depth.astype("<f4")
    data[~(data > 0)] = np.nan
    return data, 4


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
    typestore.register(get_types_from_msg(EXTRINSICS_MSGDEF_ROS1, _RS1_EXTRINSICS))
    return typestore


@lru_cache(maxsize=1)
def _ros2_typestore() -> Any:
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    typestore = get_typestore(Stores.ROS2_HUMBLE)
    typestore.register(get_types_from_msg(EXTRINSICS_MSGDEF_ROS2, _RS2_EXTRINSICS))
    typestore.register(get_types_from_msg(EXTRINSICS_MSGDEF_ROS1, _OB_EXTRINSICS))
    return typestore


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
