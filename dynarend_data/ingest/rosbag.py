"""ROS1 bags, ROS2 bag folders (sqlite3 or mcap storage) and bare MCAP files, read with rosbags' ``AnyReader``.

Reading happens in two passes over the recording, both streaming:

1. **Index.** Every message of the mapped topics is visited once: image messages only for their header stamp
   (parsed from the raw bytes, without deserialising the pixels), everything small (camera_info, tf, joint states,
   poses, the instruction) deserialised and kept.
2. **Plan.** Each stream is resampled onto the reference camera's stamps (or a fixed ``rate_hz`` grid): the nearest
   image within the tolerance (default half the reference period), joint states and poses interpolated (slerp for
   rotations). Frames without a full set of images are dropped and counted. A constant clock offset between streams
   is estimated from (log time - header stamp) and reported per stream; it is subtracted before matching only with
   ``clock_offsets: correct`` (transport latencies differ between drivers, so the estimate is a hint, not a fact).
3. **Stream.** The image messages are read again in log order; each needed one is decoded once, assigned to the
   frames that use it, and a frame is handed on as soon as it is complete, so memory holds a few frames only.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import CalibrationError, DynarendError, IngestError
from dynarend_data.ingest.topics import TopicMap, depth_to_color_matrix, propose_topic_map
from dynarend_data.ingest.types import CameraInfo, DepthRegistration, SourceEpisode, StreamReport, SyncedFrame

NS = 1_000_000_000


def detect_kind(path: Path) -> str | None:
    """``ros1`` for a ``.bag`` file, ``ros2`` for a bag folder (``metadata.yaml``), ``mcap`` for a ``.mcap`` file."""
    path = Path(path)
    if path.is_file() and path.suffix == ".bag":
        return "ros1"
    if path.is_file() and path.suffix == ".mcap":
        return "mcap"
    if path.is_dir() and (path / "metadata.yaml").is_file():
        return "ros2"
    return None


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader

    return AnyReader([Path(path)])


def _repair_hint(path: Path) -> str:
    """How a recording cut short (the recorder killed, the disk full) is usually repaired, by its own tools."""
    path = Path(path)
    if path.suffix == ".bag":
        return f"; if the recording was cut short, `rosbag reindex {path}` rebuilds its index (it keeps a .orig.bag)"
    if path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap"))):
        target = path if path.suffix == ".mcap" else next(path.glob("*.mcap"))
        return (f"; if the recording was cut short, `mcap recover -o recovered.mcap {target}` writes what survives "
                f"to a new file")
    if path.is_dir():
        return (f"; if the recording was cut short, sqlite3's `.recover` salvages a .db3's rows into a new file and "
                f"`ros2 bag reindex {path}` rebuilds metadata.yaml")
    return ""


def _read_errors() -> tuple[type[BaseException], ...]:
    """Exceptions that mean a truncated, corrupt or unreadable recording (not a bug of ours)."""
    import sqlite3

    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    errors: list[type[BaseException]] = [AnyReaderError, Reader1Error, Reader2Error, SerdeError, OSError, EOFError,
                                         struct.error, sqlite3.Error, UnicodeDecodeError, KeyError]
    # a corrupt zstd chunk of an MCAP or a ROS2 bag: rosbags decompresses with ``compression.zstd`` (Python 3.14) or
    # its backport ``backports.zstd``, mcap with ``zstandard``; each has its own ZstdError
    import contextlib
    import importlib

    for module in ("zstandard", "backports.zstd", "compression.zstd"):
        with contextlib.suppress(ImportError, AttributeError):
            errors.append(importlib.import_module(module).ZstdError)
    try:
        from mcap.exceptions import McapError

        errors.append(McapError)
    except ImportError:  # pragma: no cover
        pass
    return tuple(errors)


def _stamp_from_raw(raw: memoryview | bytes, is2: bool) -> int:
    """Header stamp of a message that starts with std_msgs/Header, from its serialised bytes."""
    if is2:  # CDR: 4-byte encapsulation, int32 sec, uint32 nanosec
        sec, nsec = struct.unpack_from("<iI", raw, 4)
    else:  # ROS1: uint32 seq, uint32 sec, uint32 nsec
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return int(sec) * NS + int(nsec)


def _stamp(header: Any) -> int:
    stamp = header.stamp
    nsec = getattr(stamp, "nanosec", None)
    if nsec is None:
        nsec = stamp.nsec
    return int(stamp.sec) * NS + int(nsec)


@dataclass
class _Index:
    """Pass 1: what the recording holds."""

    topic_types: dict[str, str]
    counts: dict[str, int]
    stamps: dict[str, list[int]] = field(default_factory=dict)
    logs: dict[str, list[int]] = field(default_factory=dict)
    first: dict[str, Any] = field(default_factory=dict)
    joint_t: list[int] = field(default_factory=list)
    joint_msgs: list[Any] = field(default_factory=list)
    gripper_t: list[int] = field(default_factory=list)  # the map's gripper_joint_states topic
    gripper_msgs: list[Any] = field(default_factory=list)
    pose_t: list[int] = field(default_factory=list)
    pose_frame: str | None = None  # header.frame_id of the ee pose topic's first message
    pose7: list[np.ndarray] = field(default_factory=list)
    bool_t: list[int] = field(default_factory=list)
    bools: list[bool] = field(default_factory=list)
    instruction: str | None = None
    markers: list[int] = field(default_factory=list)
    tf: Any = None


def list_topics(path: Path) -> dict[str, str]:
    """``{topic: msgtype}`` of a recording (message types in ROS2 style, ``sensor_msgs/msg/Image``)."""
    try:
        with _reader(path) as reader:
            return {c.topic: c.msgtype for c in reader.connections}
    except _read_errors() as err:
        raise IngestError(f"{path}: cannot open the recording: {err}{_repair_hint(path)}") from err


def _index(path: Path, tmap: TopicMap, image_topics: set[str], extra: set[str] | None = None) -> _Index:
    from dynarend_data.ingest.calibration import TfBuffer

    with _reader(path) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        idx = _Index(topic_types=types, counts=counts, tf=TfBuffer())
        wanted = tmap.topics() | {"/tf", "/tf_static"} | (extra or set())
        missing = sorted(t for t in tmap.topics() if t not in types)
        if missing:
            raise IngestError(
                f"{path}: topic {missing[0]} of the topic map is not in the recording "
                f"(expected it; found topics: {', '.join(sorted(types)) or 'none'})"
            )
        r = tmap.robot
        _check_types(path, tmap, types)
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, log_ns, raw in reader.messages(connections=conns):
            topic = conn.topic
            if topic in image_topics:
                idx.stamps.setdefault(topic, []).append(_stamp_from_raw(raw, reader.is2))
                idx.logs.setdefault(topic, []).append(int(log_ns))
                if topic not in idx.first:
                    idx.first[topic] = reader.deserialize(raw, conn.msgtype)
                continue
            msg = reader.deserialize(raw, conn.msgtype)
            if topic in ("/tf", "/tf_static"):
                idx.tf.add_message(msg, static=topic == "/tf_static")
            elif topic == r.joint_states:
                idx.joint_t.append(_stamp(msg.header) or int(log_ns))
                idx.joint_msgs.append(msg)
                idx.logs.setdefault(topic, []).append(int(log_ns))
            elif topic == r.gripper_joint_states:
                idx.gripper_t.append(_stamp(msg.header) or int(log_ns))
                idx.gripper_msgs.append(msg)
                idx.logs.setdefault(topic, []).append(int(log_ns))
            elif topic == r.ee_pose_topic:
                p, q = msg.pose.position, msg.pose.orientation
                if idx.pose_frame is None:
                    idx.pose_frame = str(msg.header.frame_id).lstrip("/")
                idx.pose_t.append(_stamp(msg.header))
                idx.pose7.append(np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w]))
            elif topic == r.gripper_bool_topic:
                idx.bool_t.append(int(log_ns))
                idx.bools.append(bool(msg.data))
            elif topic == tmap.keyframe_marker_topic:
                header = getattr(msg, "header", None)
                idx.markers.append(_stamp(header) if header is not None else int(log_ns))
            elif topic == tmap.instruction_topic:
                if idx.instruction is None:
                    idx.instruction = str(msg.data)
            elif topic not in idx.first:
                idx.first[topic] = msg
    return idx


_JOINT_STATE = "sensor_msgs/msg/JointState"


def _check_types(path: Path, tmap: TopicMap, types: dict[str, str]) -> None:
    """Each mapped topic whose fields ingest reads carries the message type it reads them from."""
    r = tmap.robot
    expected: list[tuple[str, str | None, tuple[str, ...]]] = [
        ("joint_states", r.joint_states, (_JOINT_STATE,)),
        ("gripper_joint_states", r.gripper_joint_states, (_JOINT_STATE,)),
        ("ee_pose_topic", r.ee_pose_topic, ("geometry_msgs/msg/PoseStamped",)),
        ("gripper_bool_topic", r.gripper_bool_topic, ("std_msgs/msg/Bool",)),
        ("instruction_topic", tmap.instruction_topic, ("std_msgs/msg/String",)),
    ]
    for name, cam in tmap.cameras.items():
        expected += [(f"camera {name} camera_info", cam.camera_info, ("sensor_msgs/msg/CameraInfo",)),
                     (f"camera {name} depth_camera_info", cam.depth_camera_info, ("sensor_msgs/msg/CameraInfo",))]
    for field_name, topic, allowed in expected:
        if topic and topic in types and types[topic] not in allowed:
            raise IngestError(f"{path}: topic {topic} (the topic map's {field_name}) carries {types[topic]}; expected "
                              f"{' or '.join(allowed)}")


def _propose(path: Path, topic_types: dict[str, str], tf_frames: list[str]) -> TopicMap:
    from dynarend_data.ingest import librealsense

    if librealsense.is_librealsense(topic_types):
        return librealsense.propose_topic_map(path, topic_types)
    try:
        return propose_topic_map(topic_types, tf_frames)
    except ValueError as err:
        raise IngestError(
            f"{path}: no camera or joint state topic found to propose a topic map from "
            f"(topics: {', '.join(sorted(topic_types))}); pass --topics MAP.yaml"
        ) from err


def propose_for_recording(path: Path) -> TopicMap:
    """The topic map ingest would propose for the recording at ``path`` (its driver layout recognised).

    What ``dynarend ingest --print-topics`` prints: librealsense bags get their own map (with the depth units read
    from the recording), any other recording the proposer of :mod:`dynarend_data.ingest.topics`.

    Raises:
        IngestError: the recording cannot be opened, or has no camera or joint state topic to propose from.
    """
    path = Path(path)
    return _propose(path, list_topics(path), _tf_frames(path))


def _tf_frames(path: Path) -> list[str]:
    """Every frame named on /tf and /tf_static: what the proposer picks the end-effector frame from.

    Ingest proposes ``ee_frame`` from these after indexing; ``--print-topics`` must propose the same, or its map,
    saved and passed back with ``--topics``, would ingest no end-effector pose.

    Raises:
        IngestError: the recording cannot be read.
    """
    frames: set[str] = set()
    try:
        with _reader(path) as reader:
            conns = [c for c in reader.connections if c.topic in ("/tf", "/tf_static")]
            for conn, _, raw in reader.messages(connections=conns):
                for tr in reader.deserialize(raw, conn.msgtype).transforms:
                    frames.update((str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/")))
    except _read_errors() as err:
        raise IngestError(f"{path}: cannot read the recording ({type(err).__name__}: {err})") from err
    frames.discard("")
    return sorted(frames)


def _check_monotonic(path: Path, topic: str, stamps: np.ndarray) -> None:
    if len(stamps) > 1:
        bad = np.flatnonzero(np.diff(stamps) <= 0)
        if len(bad):
            i = int(bad[0])
            if stamps[i + 1] == 0:  # the publisher did not fill header.stamp: no capture time to pair by
                raise IngestError(
                    f"{path}: topic {topic}: {int((stamps == 0).sum())} of its {len(stamps)} messages have header "
                    f"stamp 0 (unset by the publisher), so their capture times are unknown; expected stamps that "
                    f"increase. Re-record with the driver filling header.stamp (or rewrite the stamps from the log "
                    f"times, if the transport latency is known to be small)"
                )
            raise IngestError(
                f"{path}: topic {topic}: header stamps must increase, but message {i + 1} is stamped "
                f"{stamps[i + 1] / NS:.6f} s after message {i} at {stamps[i] / NS:.6f} s"
            )


def _check_joint_stamps(path: Path, topic: str, stamps: list[int], msgs: list[Any]) -> None:
    """The header stamps of a JointState topic must increase for each joint.

    Not across the topic: drivers that publish the arm and the gripper as separate messages stamp both with the same
    time (or interleave them), so only the messages that name a joint are ordered for that joint.
    """
    last: dict[str, tuple[int, int]] = {}
    for k, (stamp, m) in enumerate(zip(stamps, msgs)):
        for name in m.name:
            prev = last.get(str(name))
            if prev is not None and stamp <= prev[1]:
                raise IngestError(
                    f"{path}: topic {topic}: header stamps must increase, but message {k} (joint {str(name)!r}) is "
                    f"stamped {stamp / NS:.6f} s after message {prev[0]} at {prev[1] / NS:.6f} s"
                )
            last[str(name)] = (k, int(stamp))


def _nearest(stamps: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest stamp to each ``t`` and the signed offset ``stamp - t`` (ns)."""
    j = np.searchsorted(stamps, t)
    lo = np.clip(j - 1, 0, len(stamps) - 1)
    hi = np.clip(j, 0, len(stamps) - 1)
    pick = np.where(np.abs(stamps[hi] - t) < np.abs(stamps[lo] - t), hi, lo)
    return pick, stamps[pick] - t


@dataclass(frozen=True)
class RosbagOptions:
    """Options of the ROS reader (filled from ``IngestConfig``)."""

    rate_hz: float | None = None
    tolerance_ms: float | None = None
    undistort: bool = False
    instruction: str | None = None
    clock_offsets: str | None = None
    markers_s: tuple[float, ...] = ()  # manual keyframe markers, seconds after the first frame
    calibration: tuple[Any, ...] = ()  # CalibrationFile objects from --calib


def open_rosbag_episode(
    path: Path,
    *,
    episode_id: str,
    kind: str,
    topic_map: TopicMap | None = None,
    options: RosbagOptions | None = None,
) -> tuple[SourceEpisode, TopicMap]:
    """Index and plan a ROS recording; returns the episode (frames stream lazily) and the topic map used."""
    path = Path(path)
    opts = options or RosbagOptions()
    try:
        return _open(path, episode_id, kind, topic_map, opts)
    except DynarendError as err:
        if isinstance(err, IngestError):
            raise
        raise IngestError(f"{path}: {err}") from err
    except _read_errors() as err:  # truncated / corrupt files
        raise IngestError(f"{path}: cannot read the recording ({type(err).__name__}: {err}){_repair_hint(path)}") \
            from err


def _open(
    path: Path, episode_id: str, kind: str, topic_map: TopicMap | None, opts: RosbagOptions
) -> tuple[SourceEpisode, TopicMap]:
    topic_types = list_topics(path)
    if not topic_types:
        raise IngestError(f"{path}: the recording has no topics (expected camera and/or joint state topics)")
    tmap = topic_map or _propose(path, topic_types, [])
    if opts.rate_hz is not None or opts.tolerance_ms is not None or opts.clock_offsets is not None:
        update: dict[str, Any] = {}
        if opts.rate_hz is not None:
            update["rate_hz"] = opts.rate_hz
        if opts.tolerance_ms is not None:
            update["tolerance_ms"] = opts.tolerance_ms
        if opts.clock_offsets is not None:
            update["clock_offsets"] = opts.clock_offsets
        tmap = tmap.model_copy(update=update)
    image_topics = {t for c in tmap.cameras.values() for t in (c.rgb, c.depth) if t}
    from dynarend_data.ingest import librealsense

    extra = librealsense.support_topics(tmap, topic_types) if librealsense.is_librealsense(topic_types) else set()
    idx = _index(path, tmap, image_topics, extra)
    if topic_map is None and tmap.robot.ee_frame is None and idx.tf.frames():
        guess = _propose(path, topic_types, sorted(idx.tf.frames())).robot.ee_frame
        tmap = tmap.model_copy(update={"robot": tmap.robot.model_copy(update={"ee_frame": guess})})
    if sum(idx.counts.get(t, 0) for t in tmap.topics()) == 0:
        raise IngestError(f"{path}: the mapped topics hold no messages (empty recording)")
    for topic in image_topics:
        if not idx.stamps.get(topic):
            raise IngestError(f"{path}: topic {topic} has no messages (expected images)")
        _check_monotonic(path, topic, np.asarray(idx.stamps[topic], np.int64))
    plan = _plan(path, tmap, idx, opts)
    return plan, tmap


# ------------------------------------------------------------------------------------------------------ planning
@dataclass
class _Camera:
    name: str
    info: CameraInfo
    rgb: str
    depth: str | None
    frame_id: str
    depth_reg: tuple[Any, Any, np.ndarray] | None  # (depth_K, color_K, T_color_depth) when not registered
    depth_unit_m: float
    undistort: bool
    raw_intrinsics: Any


def _intrinsics(path: Path, idx: _Index, topic: str | None, image_topic: str) -> Any:
    from dynarend_data.geometry.cameras import CameraIntrinsics
    from dynarend_data.ingest.calibration import intrinsics_from_camera_info

    first = idx.first[image_topic]
    if topic is None:
        raise IngestError(f"{path}: no camera_info topic for {image_topic} (expected one in the topic map)")
    if topic not in idx.first:
        raise IngestError(f"{path}: topic {topic} has no CameraInfo message")
    from dynarend_data.ingest import librealsense

    info = idx.first[topic]
    K: CameraIntrinsics
    if librealsense.is_rs_distortion(str(getattr(info, "distortion_model", ""))):
        K = librealsense.camera_info_intrinsics(info, topic=topic)
    else:
        K = intrinsics_from_camera_info(info, topic=topic)
    h, w = _image_size(first)
    if (h, w) != (-1, -1) and (K.width, K.height) != (w, h):
        raise IngestError(
            f"{path}: topic {image_topic}: image size {w}x{h} does not match {topic} "
            f"({K.width}x{K.height})"
        )
    return K


def _image_size(msg: Any) -> tuple[int, int]:
    if hasattr(msg, "height") and hasattr(msg, "width"):
        return int(msg.height), int(msg.width)
    return -1, -1  # compressed: known after decoding


def _plan(path: Path, tmap: TopicMap, idx: _Index, opts: RosbagOptions) -> SourceEpisode:
    tf = idx.tf
    calib_notes: list[str] = []
    calibration = _apply_calibration(path, tmap, idx, opts.calibration, calib_notes)
    cams: list[_Camera] = []
    calib_frames = {f: str(c.path) for c in calibration for e in c.cameras.values()
                    for f in (e.frame, e.parent_frame) if f}
    for name, ct in tmap.cameras.items():
        K = _intrinsics(path, idx, ct.camera_info, ct.rgb)
        frame_id = (ct.frame_id or str(idx.first[ct.rgb].header.frame_id)).lstrip("/")
        reg = None
        registration: DepthRegistration | None = None
        if ct.depth:
            dK = K
            own_info = bool(ct.depth_camera_info and ct.depth_camera_info in idx.first)
            if own_info:
                dK = _intrinsics(path, idx, ct.depth_camera_info, ct.depth)
            registration = _depth_registration(path, name, ct, idx, tf, frame_id, dK, K, calib_frames)
            if not own_info and registration.source not in ("driver", "assumed_aligned"):
                raise IngestError(_depth_without_intrinsics(path, name, ct, idx, registration))
            T_color_depth = registration.T_color_depth
            if registration.source != "assumed_aligned" and (
                    dK != K or not np.allclose(T_color_depth, np.eye(4), atol=1e-12)):
                reg = (dK, K, T_color_depth)
        for calib in calibration:  # intrinsics from a calibration file override camera_info
            entry = _calib_entry(calib, name, ct.rgb, frame_id)
            if entry is not None and entry.intrinsics is not None:
                K = entry.intrinsics
        stored = K.without_distortion() if opts.undistort and K.is_distorted else K
        cams.append(_Camera(name, CameraInfo(name, stored, None, ct.depth is not None, registration), ct.rgb,
                            ct.depth, frame_id, reg, ct.depth_unit_m, opts.undistort and K.is_distorted, K))

    # ---- reference times
    warnings: list[str] = list(calib_notes)
    robot_topic = tmap.robot.joint_states
    if cams:
        ref_cam = next(c for c in cams if c.name == (tmap.reference or cams[0].name))
        ref_stamps = np.asarray(idx.stamps[ref_cam.rgb], np.int64)
        ref_logs = np.asarray(idx.logs[ref_cam.rgb], np.int64)
    else:
        if not idx.joint_t:
            raise IngestError(f"{path}: no camera and no joint state messages: nothing to ingest")
        _check_joint_stamps(path, robot_topic or "joint states", idx.joint_t, idx.joint_msgs)
        ref_stamps = np.asarray(idx.joint_t, np.int64)
        ref_logs = np.asarray(idx.logs[robot_topic], np.int64) if robot_topic else ref_stamps
        # split publishers (arm, gripper) share stamps: one frame per stamp
        ref_stamps, first = np.unique(ref_stamps, return_index=True)
        ref_logs = ref_logs[first] if len(ref_logs) == len(idx.joint_t) else ref_stamps
    if tmap.rate_hz:
        for cam in cams:  # a grid faster than a camera repeats its images under a rate the frames do not have
            for topic in (cam.rgb, cam.depth):
                own = _stream_period_ns(idx, topic, np.asarray(idx.stamps[topic], np.int64)) if topic else None
                if own is not None and tmap.rate_hz > 1.05 * NS / own:
                    raise IngestError(
                        f"{path}: rate {tmap.rate_hz:g} Hz (--rate or rate_hz) is faster than topic {topic} of camera "
                        f"{cam.name} ({NS / own:.1f} Hz): frames would repeat its images and be labelled with a rate "
                        f"they do not have; choose a rate of at most {NS / own:.1f} Hz, or leave it out to take the "
                        f"reference camera's stamps"
                    )
        starts = [idx.stamps[t][0] for c in cams for t in (c.rgb, c.depth) if t] or [int(ref_stamps[0])]
        ends = [idx.stamps[t][-1] for c in cams for t in (c.rgb, c.depth) if t] or [int(ref_stamps[-1])]
        t0, t1 = max(starts), min(ends)
        period = NS / tmap.rate_hz
        times = np.round(t0 + np.arange(int(np.floor((t1 - t0) / period + 1e-9)) + 1) * period).astype(np.int64)
        rate = float(tmap.rate_hz)
    else:
        times = ref_stamps.copy()
        ref_topic = ref_cam.rgb if cams else (robot_topic or "")
        own = _stream_period_ns(idx, ref_topic, times)
        if own is not None:
            period = own
        else:  # a single reference stamp: the other streams' period says how far apart frames are
            others = [p for c in cams for t in (c.rgb, c.depth) if t and t != ref_topic
                      for p in [_stream_period_ns(idx, t, np.asarray(idx.stamps[t], np.int64))] if p is not None]
            period = max(others) if others else NS / 30.0
        rate = round(NS / period, 6)  # a median of integer ns periods: 30.000000300000004 Hz is 30.0
    tol_ns = (tmap.tolerance_ms * 1e6) if tmap.tolerance_ms else period / 2.0
    ref_latency = float(np.median(ref_logs - ref_stamps))

    keep = np.ones(len(times), bool)
    matches: dict[str, np.ndarray] = {}
    reports: dict[str, StreamReport] = {}
    offsets_ns: dict[str, float] = {}
    offsets_abs: dict[str, np.ndarray] = {}
    for cam in cams:
        for topic in (cam.rgb, cam.depth):
            if not topic:
                continue
            stamps = np.asarray(idx.stamps[topic], np.int64)
            logs = np.asarray(idx.logs[topic], np.int64)
            offset = ref_latency - float(np.median(logs - stamps))
            offsets_ns[topic] = offset
            if abs(offset) > tol_ns:
                warnings.append(
                    f"{topic}: its clock appears offset by {offset / 1e6:+.1f} ms from the reference "
                    f"{ref_cam.rgb} (from log time - header stamp), more than the matching tolerance "
                    f"{tol_ns / 1e6:.1f} ms; "
                    + ("subtracted before matching" if tmap.clock_offsets == "correct"
                       else "frames may be paired with the wrong neighbours: set clock_offsets: correct in the "
                            "topic map to subtract it")
                )
            if tmap.clock_offsets == "correct":
                stamps = stamps - round(offset)
            pick, dt = _nearest(stamps, times)
            keep &= np.abs(dt) <= tol_ns
            matches[topic] = pick
            offsets_abs[topic] = np.abs(dt)
    # ---- robot state coverage
    joint_t = np.unique(np.asarray(idx.joint_t, np.int64))
    if len(joint_t):
        _check_joint_stamps(path, robot_topic or "joint states", idx.joint_t, idx.joint_msgs)
        keep &= (times >= joint_t[0] - tol_ns) & (times <= joint_t[-1] + tol_ns)
    if not keep.any():
        raise IngestError(_sync_failure(path, tol_ns, times, offsets_abs, joint_t))
    times = times[keep]
    for topic in list(matches):
        matches[topic] = matches[topic][keep]
        stamps = np.asarray(idx.stamps[topic], np.int64)
        shift = round(offsets_ns[topic]) if tmap.clock_offsets == "correct" else 0
        dt = np.abs(stamps[matches[topic]] - shift - times) / 1e6
        used = len(np.unique(matches[topic]))
        reports[topic] = StreamReport(
            seen=len(stamps), kept=used, dropped=len(stamps) - used, max_offset_ms=float(dt.max()),
            median_offset_ms=float(np.median(dt)), clock_offset_ms=round(offsets_ns[topic] / 1e6, 3), kind="image",
            clock_offset_corrected=tmap.clock_offsets == "correct",
        )

    # ---- the base frame: one for the cameras and the end effector
    base = tmap.base_frame or _root_frame(tf, [c.frame_id for c in cams] + ([tmap.robot.ee_frame] if
                                                                              tmap.robot.ee_frame else []))
    # ---- robot state at frame times
    state = _robot_state(path, tmap, idx, times, reports, ref_latency, base)
    # ---- camera poses
    has_robot = bool(idx.joint_t or idx.pose7 or idx.bools) or bool(tmap.robot.ee_frame and tmap.robot.ee_frame
                                                                     in tf.frames())
    camera_frames = {c.frame_id for c in cams}
    if not tmap.base_frame and cams and not has_robot and (base is None or base in camera_frames):
        # camera-only: no robot, and no tf frame above the cameras (none at all, or a tree rooted at a camera)
        tf_note = "no tf to the cameras" if base is None else f"the tf tree's root is camera frame {base!r}"
        base = ref_cam.frame_id
        relative = [c.name for c in cams if c.frame_id != base]
        placed = f"; cameras {', '.join(relative)} are placed relative to it by tf" if relative else ""
        warnings.append(
            f"camera-only recording (no robot state, {tf_note}): the base frame is camera {ref_cam.name}'s frame "
            f"{base!r} (identity pose){placed}; set base_frame in the topic map or pass --calib to place the "
            f"cameras in another frame"
        )
    poses: dict[str, np.ndarray] = {}
    for i, cam in enumerate(cams):
        if base is not None and cam.frame_id == base:  # the base frame is this camera: identity, tf or not
            cams[i].info = dataclasses.replace(cam.info, T_base_cam=np.eye(4))
            continue
        if base is None or not tf.can_transform(base, cam.frame_id):
            raise IngestError(
                f"{path}: camera {cam.name}: no transform from {base or 'the base frame'} to its frame "
                f"{cam.frame_id!r} in /tf or /tf_static (known frames: {', '.join(sorted(tf.frames())) or 'none'})"
                f"{_tf_static_note(idx)}; pass --calib FILE or set base_frame in the topic map"
            )
        cam_t = np.asarray(idx.stamps[cam.rgb], np.int64)[matches[cam.rgb]]
        T_all = tf.lookup_many(base, cam.frame_id, cam_t)
        deviation = tf.rotation_deviation(base, cam.frame_id)  # of a --calib file's float32 / printed matrices
        if np.abs(T_all - T_all[0]).max() < 1e-9:
            cams[i].info = dataclasses.replace(cam.info, T_base_cam=T_all[0], pose_rotation_deviation=deviation)
        else:
            cams[i].info = dataclasses.replace(cam.info, pose_rotation_deviation=deviation)
            poses[cam.name] = T_all

    instruction = opts.instruction or tmap.instruction or idx.instruction or ""
    cam_infos = [c.info for c in cams]
    sync = {**reports}
    frames = _stream(path, cams, matches, times, state, poses)
    return SourceEpisode(
        episode_id="",
        source_path=str(path),
        source_kind="",
        cameras=cam_infos,
        joint_names=state["joint_names"],
        frame_count=len(times),
        frame_rate_hz=rate,
        frames=frames,
        instruction=instruction,
        base_frame=base or "base",
        ee_frame=tmap.robot.ee_frame or "",
        sync=sync,
        warnings=warnings,
        keyframe_markers_ns=sorted(idx.markers) + [int(times[0] + m * NS) for m in opts.markers_s],
    )


def _stream_period_ns(idx: _Index, topic: str, stamps: np.ndarray) -> float | None:
    """Return a stream's frame period (ns), or None for a single stamp with no stated rate.

    The period comes from the stream's librealsense ``StreamInfo.fps`` when present, else the median stamp difference.
    """
    from dynarend_data.ingest import librealsense

    fps = librealsense.stream_rate_hz(idx.first, topic)
    if fps is not None:
        return NS / fps
    if len(stamps) > 1:
        return float(np.median(np.diff(stamps)))
    return None


def _sync_failure(path: Path, tol_ns: float, times: np.ndarray, offsets_abs: dict[str, np.ndarray],
                  joint_t: np.ndarray) -> str:
    """The message of a failed synchronisation: the closest the streams came and the tolerance that pairs them.

    The smallest offset is taken over the reference times of the worst-matched stream's offset (what a frame needs
    to be complete), so the tolerance it names pairs at least that frame.
    """
    head = (f"{path}: no frame has a complete set of streams within {tol_ns / 1e6:.1f} ms "
            f"(reference {len(times)} stamps)")
    if not offsets_abs:
        return f"{head}; check the topic map"
    need = np.max(np.stack(list(offsets_abs.values())), axis=0)  # per reference time: the worst stream's offset
    best = int(np.argmin(need))
    if need[best] <= tol_ns and len(joint_t):
        return (f"{head}: the images pair, but no paired frame lies within the joint states' time range "
                f"[{joint_t[0] / NS:.3f}, {joint_t[-1] / NS:.3f}] s; check the topic map")
    worst = max(offsets_abs, key=lambda t: offsets_abs[t][best])
    return (f"{head}: the smallest offset found was {need[best] / 1e6:.1f} ms ({worst} from reference frame {best}, "
            f"{(times[best] - times[0]) / NS:.3f} s after the first); tolerance_ms: "
            f"{np.ceil(need[best] / 1e5) / 10:.1f} would pair the streams (set it in the topic map or pass "
            f"--tolerance-ms), or check the topic map")


def _depth_registration(
    path: Path, name: str, ct: Any, idx: _Index, tf: Any, frame_id: str, dK: Any, K: Any, calib_frames: dict[str, str]
) -> DepthRegistration:
    """Which ``T_color_depth`` puts the depth images onto the colour camera, and where it came from.

    First, depth the driver already registered (same size and intrinsics as the colour images, in the colour frame)
    is used as it is, even when a ``depth_to_color`` topic is mapped: Orbbec's driver with ``depth_registration``
    publishes registered depth on ``depth/image_raw`` and still publishes ``depth_to_color``, and applying it would
    move the depth a second time. Then, in order: the map's ``depth_to_color`` topic; librealsense's per-stream
    ``tf/<ref>`` topics; the tf tree (with the --calib files' poses) from the colour frame to the depth frame;
    ``assume_aligned: true`` in the map. Anything else is an IngestError: depth is never registered on a guessed
    (identity) extrinsic.
    """
    from dynarend_data.ingest import librealsense

    rgb_frame = str(idx.first[ct.rgb].header.frame_id).lstrip("/")
    depth_frame = str(idx.first[ct.depth].header.frame_id).lstrip("/")
    is_rs = librealsense.stream_of(ct.rgb) is not None and librealsense.stream_of(ct.depth) is not None
    if dK == K and depth_frame and depth_frame == rgb_frame and not is_rs:
        unused = f"; topic {ct.depth_to_color} not applied" if ct.depth_to_color else ""
        return DepthRegistration("driver", f"{ct.depth} shares the colour camera's intrinsics and frame "
                                           f"{depth_frame!r}{unused}", np.eye(4))
    if ct.depth_to_color and ct.depth_to_color in idx.first:
        try:  # geometry_msgs/Transform(Stamped) or a driver's Extrinsics (realsense-ros, Orbbec)
            T_msg = depth_to_color_matrix(idx.first[ct.depth_to_color], idx.topic_types[ct.depth_to_color])
        except ValueError as err:
            raise IngestError(f"{path}: camera {name}: topic {ct.depth_to_color}: {err}") from err
        return DepthRegistration("topic", ct.depth_to_color, T_msg)
    if is_rs:
        try:
            found = librealsense.depth_to_color(idx.first, ct.rgb, ct.depth)
        except IngestError as err:
            raise IngestError(f"{path}: camera {name}: {err}") from err
        if found is not None:
            return DepthRegistration("librealsense", found[1], found[0])
    same_frame = bool(depth_frame) and depth_frame in (frame_id, rgb_frame) and not is_rs  # librealsense ids are "0"
    if depth_frame and not same_frame and tf.can_transform(frame_id, depth_frame):
        T = tf.lookup(frame_id, depth_frame, idx.stamps[ct.depth][0])
        where = calib_frames.get(depth_frame) or calib_frames.get(frame_id)
        if where is not None:
            return DepthRegistration("calibration", f"{where}: {frame_id} <- {depth_frame}", T)
        return DepthRegistration("tf", f"{frame_id} <- {depth_frame}", T)
    if getattr(ct, "assume_aligned", False):
        if (dK.width, dK.height) != (K.width, K.height):
            raise IngestError(
                f"{path}: camera {name}: assume_aligned is set, but depth {ct.depth} is {dK.width}x{dK.height} and "
                f"colour {ct.rgb} is {K.width}x{K.height}: images of different sizes cannot be pixel-aligned"
            )
        return DepthRegistration("assumed_aligned", "assume_aligned: true in the topic map", np.eye(4))
    if dK == K and same_frame:
        return DepthRegistration("driver", f"{ct.depth} shares the colour camera's intrinsics and frame "
                                           f"{depth_frame!r}", np.eye(4))
    differ = [w for w, d in (("size", (dK.width, dK.height) != (K.width, K.height)), ("intrinsics", dK != K),
                             ("frame", not same_frame)) if d]
    silent = f" ({ct.depth_to_color} has no message)" if ct.depth_to_color else ""
    looked = [f"no depth_to_color topic in the map{silent}"]
    looked.append(f"no tf from {frame_id!r} to {depth_frame!r}" if depth_frame and not is_rs else
                  "librealsense frame ids are all '0'" if is_rs else "the depth images have no frame id")
    if is_rs:
        looked.append("no tf/<ref> extrinsics topics for the colour and depth streams")
    raise IngestError(
        f"{path}: camera {name}: depth {ct.depth} ({dK.width}x{dK.height}, fx {dK.fx:.2f}, frame {depth_frame!r}) and "
        f"colour {ct.rgb} ({K.width}x{K.height}, fx {K.fx:.2f}, frame {rgb_frame!r}) differ in {' and '.join(differ)}, "
        f"and no depth-to-colour transform was found ({'; '.join(looked)}); registering depth with a guessed "
        f"extrinsic would misplace it. Give depth_to_color: <topic> for camera {name} in the topic map, a --calib "
        f"file posing frame {depth_frame!r} relative to {frame_id!r}, or assume_aligned: true on camera {name} if "
        f"the depth is already on the colour pixels"
    )


def _depth_without_intrinsics(path: Path, name: str, ct: Any, idx: _Index, registration: DepthRegistration) -> str:
    """The message of depth that needs registering but has no CameraInfo of its own.

    Registering it with the colour intrinsics would put every depth pixel on the wrong ray (a 128x96 realsense-ros
    layout with the depth camera_info left out: 31 mm median error, 17 % of points within 1 cm).
    """
    depth_frame = str(idx.first[ct.depth].header.frame_id).lstrip("/")
    image = ct.depth.removesuffix("/compressedDepth").removesuffix("/compressed")
    sibling = f"{image.rsplit('/', 1)[0]}/camera_info"  # image_transport's camera_info beside the image
    why = ("the topic map names no depth_camera_info" if not ct.depth_camera_info else
           f"its depth_camera_info {ct.depth_camera_info} has no message")
    return (f"{path}: camera {name}: depth {ct.depth} (frame {depth_frame!r}) is not on the colour pixels "
            f"(registered by {registration.source}: {registration.detail}), so it needs its own intrinsics, but {why}; "
            f"expected a sensor_msgs/CameraInfo of the depth images (such as {sibling}). Record it, give "
            f"depth_camera_info: <topic> for camera {name} in the topic map, or assume_aligned: true if the depth is "
            f"already on the colour pixels")


def _transform_msg(msg: Any) -> np.ndarray:
    from dynarend_data.geometry.se3 import make_transform, quat_xyzw_to_matrix

    tr = getattr(msg, "transform", msg)
    t, q = tr.translation, tr.rotation
    return make_transform(quat_xyzw_to_matrix(np.array([q.x, q.y, q.z, q.w])), np.array([t.x, t.y, t.z]))


def _root_frame(tf: Any, frames: list[str]) -> str | None:
    """The root of the tf tree holding the first known frame of ``frames``."""
    for f in frames:
        if f in tf.frames():
            while tf.parent(f) is not None:
                f = tf.parent(f)
            return f
    return None


def _apply_calibration(path: Path, tmap: TopicMap, idx: _Index, files: tuple[Any, ...], notes: list[str]) -> list[Any]:
    """Join the --calib files to the recording's tf tree (``calibration.apply_calibration``); their errors name them.

    Returns the files with their frames resolved against the recording; a replaced tf edge is added to ``notes``.
    """
    from dynarend_data.ingest.calibration import RecordingCamera, apply_calibration

    cameras = [RecordingCamera(name, ct.rgb, (ct.frame_id or str(idx.first[ct.rgb].header.frame_id)).lstrip("/"))
               for name, ct in tmap.cameras.items() if ct.rgb in idx.first]
    out = []
    for calib in files:
        try:
            resolved, said = apply_calibration(calib, idx.tf, cameras)
        except CalibrationError as err:  # about the file, not the recording: the file leads the message
            raise IngestError(f"{err} (recording {path})") from err
        out.append(resolved)
        notes += said
    return out


def _calib_entry(calib: Any, name: str, topic: str, frame_id: str) -> Any:
    """The entry of a calibration file for a camera (by name, image topic or frame), or None."""
    for key in (name, topic, frame_id):
        try:
            return calib.camera(key)
        except CalibrationError:
            continue
    return None


@dataclass
class _JointTrack:
    """One joint of a JointState topic: the stamps, positions and velocities of the messages that carry it."""

    t: np.ndarray  # (n,) int64 ns, increasing, unique
    pos: np.ndarray  # (n,) float64
    vel: np.ndarray  # (n,) float64, NaN where that message had no velocity


def _joint_tracks(path: Path, topic: str, t: np.ndarray, msgs: list[Any]) -> tuple[list[str], dict[str, _JointTrack]]:
    """Every joint named on a JointState topic (first-seen order) and the messages that carry each one.

    A driver may publish only some joints per message (an arm and its gripper separately, or 3 of 9 joints), so
    each joint is tracked from the messages that name it with a finite position; a message that does not name a
    joint says nothing about it. Empty ``position``/``velocity`` arrays mean "not carried" (as the JointState spec
    allows); arrays of another length than ``name`` are an error naming the message.
    """
    names: list[str] = []
    rows: dict[str, list[tuple[int, float, float]]] = {}
    for k, m in enumerate(msgs):
        mn = [str(n) for n in m.name]
        p = np.asarray(m.position, float).reshape(-1)
        v = np.asarray(m.velocity, float).reshape(-1)
        for what, arr in (("positions", p), ("velocities", v)):
            if len(arr) and len(arr) != len(mn):
                raise IngestError(f"{path}: topic {topic} message {k}: expected as many {what} as names "
                                  f"({len(mn)}: {', '.join(mn[:9])}), found {len(arr)}")
        for j, n in enumerate(mn):
            if n not in rows:
                names.append(n)
                rows[n] = []
            if len(p) and np.isfinite(p[j]):
                rows[n].append((int(t[k]), float(p[j]), float(v[j]) if len(v) else math.nan))
    tracks: dict[str, _JointTrack] = {}
    for n, r in rows.items():
        stamps = np.array([x[0] for x in r], dtype=np.int64)
        pv = np.array([x[1:] for x in r], dtype=np.float64).reshape(-1, 2)
        order = np.argsort(stamps, kind="stable")
        ts, first = np.unique(stamps[order], return_index=True)  # a stamp carried twice: its first message
        tracks[n] = _JointTrack(t=ts, pos=pv[order][first, 0], vel=pv[order][first, 1])
    return names, tracks


def _resample_joint(tr: _JointTrack, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity of one joint at ``times`` (ns), linear between the messages that carry it.

    Velocity is the recorded one where every carrying message has it, else finite differences of the positions.
    Before the first and after the last carrying message the values are held (``np.interp``).
    """
    ts = tr.t / NS
    tq = times / NS
    pos = np.interp(tq, ts, tr.pos)
    if np.isfinite(tr.vel).all():
        vel = np.interp(tq, ts, tr.vel)
    elif len(ts) > 1:
        vel = np.interp(tq, ts, np.gradient(tr.pos, ts))
    else:
        vel = np.zeros_like(tq)
    return pos, vel


def _robot_state(
    path: Path, tmap: TopicMap, idx: _Index, times: np.ndarray, reports: dict[str, StreamReport], ref_latency: float,
    base: str | None,
) -> dict[str, Any]:
    """Joint positions and velocities, end-effector pose and gripper state at the frame ``times``.

    The end-effector pose from tf is looked up from ``base``, the frame the cameras are posed in, so that both are in
    one frame. An end-effector frame that the tf tree does not connect to it (the hand-eye publisher was not
    recorded, or a split bag's second file has no /tf_static) is an error naming both parts of the tree: a pose
    relative to another root would be stored as if it were in the base frame.

    Joints come from ``joint_states`` and, where the map names one, ``gripper_joint_states`` (franka_ros and franka_ros2
    publish the fingers on ``/franka_gripper/joint_states``); a joint on both is read from ``joint_states``.
    """
    out: dict[str, Any] = {"joint_names": [], "joint_pos": None, "joint_vel": None, "ee_pose": None,
                           "gripper_open": None}
    r = tmap.robot
    if idx.joint_msgs or idx.gripper_msgs:
        topic = r.joint_states or "joint_states"
        t = np.asarray(idx.joint_t, np.int64)
        names_all, tracks = _joint_tracks(path, topic, t, idx.joint_msgs) if idx.joint_msgs else ([], {})
        if idx.gripper_msgs:  # the gripper's own topic: the joints joint_states does not carry
            _check_joint_stamps(path, r.gripper_joint_states or "", idx.gripper_t, idx.gripper_msgs)
            gt_all = np.asarray(idx.gripper_t, np.int64)
            g_names, g_tracks = _joint_tracks(path, r.gripper_joint_states or "", gt_all, idx.gripper_msgs)
            added = [n for n in g_names if n not in tracks]
            names_all = names_all + added
            tracks = {**tracks, **{n: g_tracks[n] for n in added}}
            if added:
                _report_joint_topic(r.gripper_joint_states or "", idx, gt_all, times, reports, ref_latency)
        gripper = r.gripper_joints or [n for n in names_all if "finger" in n.lower() or "gripper" in n.lower()]
        arm = r.joints or [n for n in names_all if n not in gripper]
        where = " and ".join(f"topic {x}" for x in (r.joint_states, r.gripper_joint_states) if x) or "joint states"
        missing = [n for n in arm + gripper if n not in names_all]
        if missing:
            raise IngestError(f"{path}: {where}: joint {missing[0]!r} of the topic map is not in the names they carry "
                              f"({', '.join(names_all)})")
        never = [n for n in arm + gripper if not len(tracks[n].t)]
        if never:
            raise IngestError(f"{path}: {where}: joint {never[0]!r} has no (finite) position in any of "
                              f"{len(t) + len(idx.gripper_t)} messages (expected positions for every joint named)")
        resampled = [_resample_joint(tracks[n], times) for n in arm]
        out["joint_names"] = arm
        out["joint_pos"] = np.stack([p for p, _ in resampled], 1) if arm else np.zeros((len(times), 0))
        out["joint_vel"] = np.stack([v for _, v in resampled], 1) if arm else np.zeros((len(times), 0))
        if gripper and not r.gripper_bool_topic:
            # the finger width at every stamp that carries a finger joint (each finger interpolated to it)
            gt = np.unique(np.concatenate([tracks[n].t for n in gripper]))
            width = np.sum([np.interp(gt / NS, tracks[n].t / NS, tracks[n].pos) for n in gripper], axis=0)
            state = _gripper_hysteresis(width, r.gripper_hysteresis_m)
            held = np.clip(np.searchsorted(gt, times, side="right") - 1, 0, len(gt) - 1)
            out["gripper_open"] = state[held]
        if len(t):
            _report_joint_topic(r.joint_states or "joint_states", idx, t, times, reports, ref_latency)
    if r.gripper_bool_topic and idx.bools:
        bt = np.asarray(idx.bool_t, np.int64)
        held = np.clip(np.searchsorted(bt, times, side="right") - 1, 0, len(bt) - 1)
        out["gripper_open"] = np.asarray(idx.bools, bool)[held]
    if r.ee_pose_topic and idx.pose7:
        p7 = _interp_pose7(np.asarray(idx.pose_t, np.int64), np.stack(idx.pose7), times)
        frame = idx.pose_frame
        if frame and base and frame != base:  # poses in another frame than the cameras': brought into the base
            if not (frame in idx.tf.frames() and idx.tf.can_transform(base, frame)):
                raise IngestError(
                    f"{path}: topic {r.ee_pose_topic}: the end-effector poses are in frame {frame!r} (header.frame_id),"
                    f" and /tf or /tf_static does not connect it to the base frame {base!r} of the cameras"
                    f"{_tf_static_note(idx)}; pass --calib FILE posing one in the other, or set base_frame: {frame} "
                    f"in the topic map if the cameras are posed in it"
                )
            from dynarend_data.geometry.se3 import matrix_to_pose7, pose7_to_matrix

            p7 = matrix_to_pose7(idx.tf.lookup_many(base, frame, times) @ pose7_to_matrix(p7))
        out["ee_pose"] = p7
    elif r.ee_frame:
        base = base or r.ee_frame
        if base != r.ee_frame and r.ee_frame in idx.tf.frames() and not idx.tf.can_transform(base, r.ee_frame):
            raise IngestError(_unconnected_ee(path, idx, base, r.ee_frame))
        try:
            T = idx.tf.lookup_many(base, r.ee_frame, times)
        except CalibrationError as err:
            raise IngestError(f"{path}: end-effector pose of {r.ee_frame!r}: {err}") from err
        from dynarend_data.geometry.se3 import matrix_to_pose7

        out["ee_pose"] = matrix_to_pose7(T)
    return out


def _tf_static_note(idx: _Index) -> str:
    """Says that the recording has no /tf_static, where a missing transform may be why."""
    if idx.counts.get("/tf_static"):
        return ""
    return "; the recording has no /tf_static messages (the second file of a split bag?)"


def _report_joint_topic(topic: str, idx: _Index, t: np.ndarray, times: np.ndarray,
                        reports: dict[str, StreamReport], ref_latency: float) -> None:
    """The sync report of a JointState topic: how far its nearest stamp is from each frame, its clock offset."""
    logs = np.asarray(idx.logs.get(topic, []), np.int64)
    offset = ref_latency - float(np.median(logs - t)) if len(logs) == len(t) and len(t) else 0.0
    dt = np.abs(t[np.clip(np.searchsorted(t, times), 0, len(t) - 1)] - times) / 1e6
    reports[topic] = StreamReport(
        seen=len(t), kept=len(t), dropped=0, max_offset_ms=float(dt.max()), median_offset_ms=float(np.median(dt)),
        clock_offset_ms=round(offset / 1e6, 3), kind="state",
    )


def _unconnected_ee(path: Path, idx: _Index, base: str, ee_frame: str) -> str:
    """The message of an end-effector frame in another part of the tf tree than the base frame."""
    ee_root = _root_frame(idx.tf, [ee_frame])
    where = ("it has no parent in the tree" if ee_root == ee_frame else f"it hangs from {ee_root!r}")
    how = ("pass --calib FILE with the hand-eye result that links them, or give a topic map (--topics) whose ee_frame "
           "is in the cameras' tree; a topic map without ee_frame ingests no end-effector pose")
    return (f"{path}: end-effector frame {ee_frame!r} is not connected to the base frame {base!r} in /tf or "
            f"/tf_static ({where}; the cameras hang from {base!r}){_tf_static_note(idx)}. Its pose would be relative "
            f"to {ee_root!r} while the camera poses are relative to {base!r}; {how}")


def _gripper_hysteresis(width: np.ndarray, delta: float) -> np.ndarray:
    """Open/closed from finger width: flips when the width moves ``delta`` away from its last extreme."""
    state = np.empty(len(width), bool)
    is_open = True
    extreme = width[0] if len(width) else 0.0
    for i, w in enumerate(width):
        if is_open:
            extreme = max(extreme, w)
            if w < extreme - delta:
                is_open, extreme = False, w
        else:
            extreme = min(extreme, w)
            if w > extreme + delta:
                is_open, extreme = True, w
        state[i] = is_open
    return state


def _interp_pose7(t: np.ndarray, p7: np.ndarray, times: np.ndarray) -> np.ndarray:
    from dynarend_data.geometry.se3 import slerp

    j = np.clip(np.searchsorted(t, times), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(times), int)
    if len(t) == 1:
        return np.repeat(p7[:1], len(times), 0)
    t0, t1 = t[j - 1], t[j]
    a = np.clip((times - t0) / np.maximum(t1 - t0, 1), 0.0, 1.0)
    xyz = p7[j - 1, :3] * (1 - a)[:, None] + p7[j, :3] * a[:, None]
    q = np.stack([slerp(p7[j0, 3:], p7[j1, 3:], float(aa)) for j0, j1, aa in zip(j - 1, j, a)])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, 3:4] < 0, -1.0, 1.0)
    return np.concatenate([xyz, q], 1)


# ------------------------------------------------------------------------------------------------------ streaming
def _decode(path: Path, reader: Any, conn: Any, raw: Any, cam: _Camera, is_depth: bool, index: int) -> np.ndarray:
    from dynarend_data.ingest import decode

    msg = reader.deserialize(raw, conn.msgtype)
    where = f"message {index}"
    if conn.msgtype.endswith("CompressedImage"):
        arr = decode.decode_compressed(msg, topic=conn.topic)
        encoding = str(msg.format).split(";")[0].strip() or ("16UC1" if arr.dtype == np.uint16 else "rgb8")
    else:
        arr = decode.decode_image(msg, topic=conn.topic)
        encoding = str(msg.encoding)
    if is_depth:
        depth = decode.depth_to_metres(arr, encoding=encoding, topic=conn.topic, depth_unit_m=cam.depth_unit_m,
                                       where=where)
        if cam.depth_reg is not None:
            from dynarend_data.ingest.register import register_depth

            dK, cK, T = cam.depth_reg
            if depth.shape != (dK.height, dK.width):
                raise IngestError(f"{path}: topic {conn.topic} {where}: depth image {depth.shape[1]}x{depth.shape[0]}"
                                  f" does not match its camera_info ({dK.width}x{dK.height})")
            depth = register_depth(depth, dK, cK, T)
        K = cam.raw_intrinsics
        if depth.shape != (K.height, K.width):
            raise IngestError(f"{path}: topic {conn.topic} {where}: depth image {depth.shape[1]}x{depth.shape[0]} "
                              f"does not match the colour camera_info ({K.width}x{K.height})")
        if cam.undistort:
            depth, _ = K.undistort_image(depth, interpolation="nearest")
        return np.ascontiguousarray(depth, dtype=np.float32)
    rgb = decode.to_rgb(arr, topic=conn.topic)
    K = cam.raw_intrinsics
    if rgb.shape[:2] != (K.height, K.width):
        raise IngestError(f"{path}: topic {conn.topic} {where}: image {rgb.shape[1]}x{rgb.shape[0]} does not match "
                          f"its camera_info ({K.width}x{K.height})")
    if cam.undistort:
        rgb, _ = K.undistort_image(rgb, interpolation="linear")
    return np.ascontiguousarray(rgb)


def _stream(
    path: Path,
    cams: list[_Camera],
    matches: dict[str, np.ndarray],
    times: np.ndarray,
    state: dict[str, Any],
    poses: dict[str, np.ndarray],
) -> Iterator[SyncedFrame]:
    """Read the images again and yield complete frames in order (a generator: runs when consumed)."""
    needs: dict[str, dict[int, list[int]]] = {}
    for topic, pick in matches.items():
        per: dict[int, list[int]] = {}
        for f, m in enumerate(pick.tolist()):
            per.setdefault(m, []).append(f)
        needs[topic] = per
    by_topic = {c.rgb: (c, False) for c in cams} | {c.depth: (c, True) for c in cams if c.depth}
    required = {t for t in needs}
    pending: dict[int, dict[str, np.ndarray]] = {}
    next_frame = 0
    n = len(times)

    def frame(i: int, images: dict[str, np.ndarray]) -> SyncedFrame:
        rgb = {c.name: images[c.rgb] for c in cams}
        depth = {c.name: images[c.depth] for c in cams if c.depth}
        go = state["gripper_open"]
        return SyncedFrame(
            t_ns=int(times[i]),
            rgb=rgb,
            depth_m=depth,
            T_base_cam={name: T[i] for name, T in poses.items()},
            joint_pos=None if state["joint_pos"] is None else state["joint_pos"][i],
            joint_vel=None if state["joint_vel"] is None else state["joint_vel"][i],
            ee_pose=None if state["ee_pose"] is None else state["ee_pose"][i],
            gripper_open=None if go is None else bool(go[i]),
        )

    if not cams:
        for i in range(n):
            yield frame(i, {})
        return
    counters = {t: 0 for t in required}
    try:
        with _reader(path) as reader:
            conns = [c for c in reader.connections if c.topic in required]
            for conn, _, raw in reader.messages(connections=conns):
                topic = conn.topic
                k = counters[topic]
                counters[topic] = k + 1
                targets = needs[topic].get(k)
                if not targets:
                    continue
                cam, is_depth = by_topic[topic]
                arr = _decode(path, reader, conn, raw, cam, is_depth, k)
                for f in targets:
                    pending.setdefault(f, {})[topic] = arr
                while next_frame < n and len(pending.get(next_frame, {})) == len(required):
                    yield frame(next_frame, pending.pop(next_frame))
                    next_frame += 1
    except DynarendError:
        raise
    except _read_errors() as err:
        raise IngestError(f"{path}: reading images failed ({type(err).__name__}: {err}){_repair_hint(path)}") \
            from err
    if next_frame < n:
        raise IngestError(f"{path}: the recording ended before frame {next_frame} of {n} was complete "
                          f"(truncated recording?)")
