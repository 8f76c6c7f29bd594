"""Round trips of the ROS1 / ROS2 / MCAP writers, read back with rosbags and the mcap library themselves."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dynarend_data.errors import SynthError
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import SyntheticEpisode, generate_episode
from dynarend_data.synthetic.types import CameraFrame
from dynarend_data.synthetic.writers import FORMATS, write_episode
from dynarend_data.synthetic.writers.ros import (
    IMAGE_LATENCY_NS,
    R_LINK_OPTICAL,
    ROBOT_LATENCY_NS,
    camera_topics,
    static_transforms,
)

NAMES = {"ros1": "rec.bag", "ros2-sqlite": "rec_sqlite", "ros2-mcap": "rec_mcap", "mcap": "rec.mcap"}


@pytest.fixture(scope="module")
def realistic() -> tuple[SyntheticEpisode, list[CameraFrame]]:
    """A fixed and a wrist camera, with distortion, jitter, a clock offset, drops and depth holes."""
    cfg = SynthConfig(
        duration_s=2.0, width=64, height=48, seed=3, camera_rate_hz=10.0, robot_rate_hz=100.0,
        num_cameras=1, wrist_camera=True, realism=RealismConfig.realistic().model_copy(update={"drop_rate": 0.2}),
    )
    ep = generate_episode(cfg)
    return ep, list(ep.camera_frames())


@pytest.fixture(scope="module")
def ideal() -> tuple[SyntheticEpisode, list[CameraFrame]]:
    """Two fixed cameras, no imperfections (distortion model none)."""
    cfg = SynthConfig(duration_s=2.0, width=64, height=48, seed=5, camera_rate_hz=10.0, robot_rate_hz=100.0)
    ep = generate_episode(cfg)
    return ep, list(ep.camera_frames())


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def tf_matrix(tr: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w)
    T[:3, 3] = [tr.translation.x, tr.translation.y, tr.translation.z]
    return T


def stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def read_anyreader(path: Path) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, Any]]:
    from rosbags.highlevel import AnyReader

    msgs: dict[str, list[tuple[int, Any]]] = defaultdict(list)
    with AnyReader([path]) as reader:
        conns = {c.topic: c for c in reader.connections}
        for conn, t, raw in reader.messages():
            msgs[conn.topic].append((t, reader.deserialize(raw, conn.msgtype)))
    return msgs, conns


def image_array(msg: Any) -> np.ndarray:
    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    dtype = {"rgb8": "u1", "16UC1": "u2", "32FC1": "f4"}[msg.encoding]
    channels = 3 if msg.encoding == "rgb8" else 1
    assert msg.step == msg.width * channels * np.dtype(dtype).itemsize
    endian = ">" if msg.is_bigendian else "<"
    arr = np.frombuffer(data, dtype=endian + dtype).reshape(msg.height, msg.width, channels)
    return arr[..., 0] if channels == 1 else arr


def check_bag(path: Path, fmt: str, ep: SyntheticEpisode, frames: list[CameraFrame], depth_encoding: str) -> None:
    msgs, conns = read_anyreader(path)
    ros1 = fmt == "ros1"
    robot = ep.robot
    n_robot = len(robot.t_ns)

    expected_topics = {"/tf_static", "/instruction", "/joint_states", "/tf"}
    for cam in ep.cameras:
        expected_topics |= set(camera_topics(cam.name).values())
    assert set(msgs) == expected_topics

    # counts per topic
    for cam in ep.cameras:
        n = sum(1 for f in frames if f.camera == cam.name)
        assert n == ep.frame_count(cam.name)
        for topic in camera_topics(cam.name).values():
            assert len(msgs[topic]) == n, topic
    assert len(msgs["/joint_states"]) == n_robot
    assert len(msgs["/tf"]) == n_robot
    assert len(msgs["/tf_static"]) == 1
    assert len(msgs["/instruction"]) == 1
    assert msgs["/instruction"][0][1].data == ep.meta.instruction

    # camera frames: pixels, stamps, log times, camera_info
    specs = {c.name: c for c in ep.cameras}
    seen: dict[str, int] = defaultdict(int)
    for frame in frames:
        k = seen[frame.camera]
        seen[frame.camera] += 1
        topics = camera_topics(frame.camera)
        spec = specs[frame.camera]
        rgb = msgs[topics["rgb"]][k][1]
        depth = msgs[topics["depth"]][k][1]
        for log, msg in (msgs[topics[t]][k] for t in topics):
            assert stamp_ns(msg.header) == frame.t_ns
            assert msg.header.frame_id == f"{frame.camera}_color_optical_frame"
            assert log == frame.t_true_ns + IMAGE_LATENCY_NS  # the recorder clock: true time, not the stamp
        assert rgb.encoding == "rgb8"
        np.testing.assert_array_equal(image_array(rgb), frame.rgb)
        assert depth.encoding == depth_encoding
        dec = image_array(depth)
        valid = frame.depth_m > 0
        if depth_encoding == "16UC1":
            assert dec.dtype == np.dtype("<u2")
            np.testing.assert_array_equal(dec[~valid], 0)
            assert np.all(np.abs(dec[valid] / 1000.0 - frame.depth_m[valid]) <= 0.5e-3 + 1e-7)
        else:
            assert np.all(np.isnan(dec[~valid]))
            np.testing.assert_array_equal(dec[valid], frame.depth_m[valid])
        for key in ("rgb_info", "depth_info"):
            info = msgs[topics[key]][k][1]
            K = info.K if ros1 else info.k
            D = info.D if ros1 else info.d
            R = info.R if ros1 else info.r
            P = info.P if ros1 else info.p
            intr = spec.intrinsics
            np.testing.assert_array_equal(np.asarray(K).reshape(3, 3), intr.K)
            np.testing.assert_array_equal(np.asarray(R).reshape(3, 3), np.eye(3))
            np.testing.assert_array_equal(np.asarray(P).reshape(3, 4), np.hstack([intr.K, np.zeros((3, 1))]))
            assert (info.width, info.height) == (intr.width, intr.height)
            if intr.distortion_model == "none":
                assert info.distortion_model == "plumb_bob"
                np.testing.assert_array_equal(D, np.zeros(5))
            else:
                assert info.distortion_model == intr.distortion_model
                np.testing.assert_array_equal(D, np.asarray(intr.D))

    # robot
    names = [*robot.joint_names, *robot.finger_names]
    finger_vel = np.gradient(robot.finger_pos, robot.t_ns * 1e-9, axis=0)
    for i, (log, js) in enumerate(msgs["/joint_states"]):
        assert stamp_ns(js.header) == robot.t_ns[i]
        assert log == robot.t_ns[i] + ROBOT_LATENCY_NS
        assert js.header.frame_id == ""
        assert list(js.name) == names
        np.testing.assert_array_equal(js.position, np.concatenate([robot.joint_pos[i], robot.finger_pos[i]]))
        np.testing.assert_array_equal(js.velocity[:7], robot.joint_vel[i])
        np.testing.assert_allclose(js.velocity[7:], finger_vel[i], atol=1e-12)
        assert len(js.effort) == 0
    for i, (log, tf) in enumerate(msgs["/tf"]):
        (tr,) = tf.transforms
        assert (tr.header.frame_id, tr.child_frame_id) == (ep.meta.base_frame, ep.meta.ee_frame)
        assert stamp_ns(tr.header) == robot.t_ns[i]
        assert log == robot.t_ns[i] + ROBOT_LATENCY_NS
        t = tr.transform
        got = [t.translation.x, t.translation.y, t.translation.z, t.rotation.x, t.rotation.y, t.rotation.z,
               t.rotation.w]
        np.testing.assert_array_equal(got, robot.ee_pose[i])

    # tf_static: the chain reproduces the mount poses exactly
    log_static, static = msgs["/tf_static"][0]
    first = min(int(robot.t_ns[0]), frames[0].t_ns)
    assert log_static == first
    assert msgs["/instruction"][0][0] == first
    edges = {tr.child_frame_id: (tr.header.frame_id, tf_matrix(tr.transform)) for tr in static.transforms}
    for tr in static.transforms:
        assert stamp_ns(tr.header) == first
    assert len(edges) == 2 * len(ep.cameras)
    for cam in ep.cameras:
        link_parent, T_parent_link = edges[f"{cam.name}_link"]
        opt_parent, T_link_opt = edges[cam.optical_frame]
        assert opt_parent == f"{cam.name}_link"
        np.testing.assert_allclose(T_link_opt[:3, :3], R_LINK_OPTICAL, atol=1e-12)
        if cam.is_wrist:
            assert link_parent == ep.meta.ee_frame
            np.testing.assert_allclose(T_parent_link @ T_link_opt, cam.T_ee_cam, atol=1e-9)
        else:
            assert link_parent == ep.meta.base_frame
            np.testing.assert_allclose(T_parent_link @ T_link_opt, cam.T_base_cam, atol=1e-9)

    # latched in ROS1, transient_local in ROS2 bags
    if ros1:
        assert conns["/tf_static"].ext.latching == 1
        assert conns["/instruction"].ext.latching == 1
        assert not conns["/tf"].ext.latching
    elif fmt in ("ros2-sqlite", "ros2-mcap"):
        from rosbags.interfaces import QosDurability

        assert conns["/tf_static"].ext.offered_qos_profiles[0].durability == QosDurability.TRANSIENT_LOCAL
        assert conns["/tf"].ext.offered_qos_profiles[0].durability == QosDurability.VOLATILE


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite", "ros2-mcap", "mcap"])
def test_roundtrip_16uc1_realistic(fmt: str, realistic: Any, tmp_path: Path) -> None:
    ep, frames = realistic
    out = write_episode(ep, tmp_path / NAMES[fmt], fmt)
    assert out == tmp_path / NAMES[fmt]
    assert sorted(p.name for p in tmp_path.iterdir()) == [NAMES[fmt]]  # no temporary left behind
    check_bag(out, fmt, ep, frames, "16UC1")


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap", "mcap"])
def test_roundtrip_32fc1_ideal(fmt: str, ideal: Any, tmp_path: Path) -> None:
    ep, frames = ideal
    out = write_episode(ep, tmp_path / NAMES[fmt], fmt, depth_encoding="32FC1")
    check_bag(out, fmt, ep, frames, "32FC1")


@pytest.mark.parametrize("fmt", ["mcap", "ros2-mcap"])
def test_mcap_library_reads_back(fmt: str, realistic: Any, tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    ep, frames = realistic
    out = write_episode(ep, tmp_path / NAMES[fmt], fmt)
    file = out if fmt == "mcap" else next(out.glob("*.mcap"))
    counts: dict[str, int] = defaultdict(int)
    rgb: dict[str, list[Any]] = defaultdict(list)
    with file.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        channels = {c.topic: c for c in reader.get_summary().channels.values()}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            assert channel.message_encoding == "cdr"
            assert schema.encoding == "ros2msg"
            if channel.topic.endswith("/color/image_raw"):
                rgb[channel.topic].append((message.log_time, decoded))
    if fmt == "ros2-mcap":
        assert "transient_local" in channels["/tf_static"].metadata["offered_qos_profiles"]
    assert counts["/joint_states"] == len(ep.robot.t_ns)
    assert counts["/tf_static"] == counts["/instruction"] == 1
    for cam in ep.cameras:
        cam_frames = [f for f in frames if f.camera == cam.name]
        for topic in camera_topics(cam.name).values():
            assert counts[topic] == len(cam_frames)
        for frame, (log, msg) in zip(cam_frames, rgb[camera_topics(cam.name)["rgb"]], strict=True):
            assert stamp_ns(msg.header) == frame.t_ns and log == frame.t_true_ns + IMAGE_LATENCY_NS
            got = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width, 3)
            np.testing.assert_array_equal(got, frame.rgb)


def test_link_to_optical_rotation_axes() -> None:
    x_link, y_link, z_link = np.eye(3)
    # columns: the optical axes in link coordinates
    np.testing.assert_array_equal(R_LINK_OPTICAL[:, 2], x_link)  # optical z = link x (forward)
    np.testing.assert_array_equal(R_LINK_OPTICAL[:, 0], -y_link)  # optical x = -link y (right)
    np.testing.assert_array_equal(R_LINK_OPTICAL[:, 1], -z_link)  # optical y = -link z (down)
    assert np.isclose(np.linalg.det(R_LINK_OPTICAL), 1.0)


def test_static_transforms_compose(realistic: Any) -> None:
    ep, _ = realistic
    edges = {child: (parent, T) for parent, child, T in static_transforms(ep)}
    for cam in ep.cameras:
        _, T_link = edges[f"{cam.name}_link"]
        _, T_opt = edges[cam.optical_frame]
        target = cam.T_ee_cam if cam.is_wrist else cam.T_base_cam
        np.testing.assert_allclose(T_link @ T_opt, target, atol=1e-12)
        # the link frame is a REP 103 body frame: its x axis is the camera's viewing direction
        np.testing.assert_allclose(T_link[:3, 0], target[:3, 2], atol=1e-12)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite", "mcap"])
def test_existing_output_refused_then_overwritten(fmt: str, ideal: Any, tmp_path: Path) -> None:
    ep = ideal[0]
    out = tmp_path / NAMES[fmt]
    if fmt == "ros2-sqlite":
        out.mkdir()
        (out / "stale.txt").write_text("old")
    else:
        out.write_bytes(b"old")
    with pytest.raises(SynthError, match=str(out)):
        write_episode(ep, out, fmt)
    write_episode(ep, out, fmt, overwrite=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]
    assert not (out / "stale.txt").exists()
    msgs, _ = read_anyreader(out)
    assert len(msgs["/joint_states"]) == len(ep.robot.t_ns)


def test_unknown_format_lists_formats(ideal: Any, tmp_path: Path) -> None:
    with pytest.raises(SynthError) as err:
        write_episode(ideal[0], tmp_path / "x", "ros3")
    assert "ros3" in str(err.value)
    for fmt in FORMATS:
        assert fmt in str(err.value)


def test_bad_suffix_and_depth_encoding(ideal: Any, tmp_path: Path) -> None:
    with pytest.raises(SynthError, match=r"\.bag"):
        write_episode(ideal[0], tmp_path / "rec.db3", "ros1")
    with pytest.raises(SynthError, match=r"\.mcap"):
        write_episode(ideal[0], tmp_path / "rec", "mcap")
    with pytest.raises(SynthError, match="16UC1"):
        write_episode(ideal[0], tmp_path / "rec.bag", "ros1", depth_encoding="mono8")
    assert list(tmp_path.iterdir()) == []


class _Failing:
    """An episode whose frame stream breaks part-way through."""

    def __init__(self, ep: SyntheticEpisode) -> None:
        self.meta, self.cameras, self.robot = ep.meta, ep.cameras, ep.robot
        self._ep = ep

    def camera_frames(self) -> Any:
        for i, frame in enumerate(self._ep.camera_frames()):
            if i == 5:
                raise OSError("disk on fire")
            yield frame

    def frames_at(self, t: int) -> Any:
        return self._ep.frames_at(t)

    def robot_state_at(self, t: int) -> Any:
        return self._ep.robot_state_at(t)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap", "mcap"])
def test_failed_write_leaves_nothing(fmt: str, ideal: Any, tmp_path: Path) -> None:
    with pytest.raises(SynthError, match="disk on fire"):
        write_episode(_Failing(ideal[0]), tmp_path / NAMES[fmt], fmt)
    assert list(tmp_path.iterdir()) == []
