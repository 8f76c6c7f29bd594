"""Recordings as real drivers publish them: compressed transports, and depth not registered to colour."""

from __future__ import annotations

import dataclasses
import struct

import cv2
import numpy as np

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.se3 import look_at
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.writers.ros import RosMessage, _transform, build_messages, write_ros1, write_ros2

CFG = SynthConfig(seed=8, duration_s=2.0, width=96, height=72, camera_rate_hz=10.0, robot_rate_hz=50.0)


def _compress(m: RosMessage) -> RosMessage:
    f = m.fields
    h, w = f["height"], f["width"]
    if f["encoding"] == "rgb8":
        rgb = np.asarray(f["data"]).reshape(h, w, 3)
        _, buf = cv2.imencode(".png", rgb[..., ::-1])
        fields = {"header": f["header"], "format": "rgb8; png compressed bgr8", "data": np.frombuffer(buf, np.uint8)}
        return RosMessage(m.topic + "/compressed", m.log_ns, "sensor_msgs/msg/CompressedImage", fields)
    depth = np.asarray(f["data"]).view("<u2").reshape(h, w)
    _, buf = cv2.imencode(".png", depth)
    payload = struct.pack("<iff", 0, 0.0, 0.0) + buf.tobytes()  # compressed_depth_image_transport ConfigHeader
    fields = {"header": f["header"], "format": "16UC1; compressedDepth png", "data": np.frombuffer(payload, np.uint8)}
    return RosMessage(m.topic + "/compressedDepth", m.log_ns, "sensor_msgs/msg/CompressedImage", fields)


def test_compressed_and_compressed_depth_transports(tmp_path):
    ep = generate_episode(CFG)
    msgs = [_compress(m) if m.msgtype == "sensor_msgs/msg/Image" else m for m in build_messages(ep)]
    bag = write_ros1(ep, tmp_path / "compressed.bag", messages=msgs)
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    assert reader.frame_count == 21 and reader.cameras == ["front", "left_shoulder"]
    for i in (0, 10, 20):
        t = int(reader.state()["t_ns"][i])
        truth = ep.frames_at(t)
        for cam in reader.cameras:
            assert np.array_equal(reader.rgb(cam, i), truth[cam].rgb)  # PNG: lossless
            mm = np.floor(truth[cam].depth_m.astype(np.float64) * 1000 + 0.5).astype(np.uint16)
            assert np.array_equal(reader.depth_units(cam, i), mm)


def _unregistered_bag(tmp_path, name, T_color_depth, T_published):
    """A bag whose front depth comes from its own sensor (pose ``T_color_depth``, own intrinsics), with the
    depth-to-colour transform published in /tf_static as ``T_published``."""
    ep = generate_episode(CFG)
    front = ep.cameras[0]
    K_color: CameraIntrinsics = front.intrinsics
    K_depth = CameraIntrinsics(80, 60, 62.0, 62.0, 40.0, 30.0)
    T_base_depth = front.T_base_cam @ T_color_depth
    info_depth = {"height": 60, "width": 80, "distortion_model": "plumb_bob", "d": np.zeros(5),
                  "k": K_depth.K.reshape(-1), "r": np.eye(3).reshape(-1),
                  "p": np.hstack([K_depth.K, np.zeros((3, 1))]).reshape(-1)}
    msgs = []
    for m in build_messages(ep):
        if m.topic == "/tf_static":
            extra = {"header": {"stamp": m.fields["transforms"][0]["header"]["stamp"],
                                "frame_id": "front_color_optical_frame"},
                     "child_frame_id": "front_depth_optical_frame", "transform": _transform(T_published)}
            m = dataclasses.replace(m, fields={"transforms": [*m.fields["transforms"], extra]})
        elif m.topic == "/front/aligned_depth_to_color/image_raw":
            t = m.fields["header"]["stamp"]
            d = ep.render(K_depth, T_base_depth, t).depth_m
            header = {**m.fields["header"], "frame_id": "front_depth_optical_frame"}
            data = np.clip(np.rint(d.astype(np.float64) * 1000), 0, 65535).astype("<u2").view(np.uint8).reshape(-1)
            m = RosMessage("/front/depth/image_raw", m.log_ns, m.msgtype,
                           {**m.fields, "header": header, "height": 60, "width": 80, "step": 160, "data": data})
        elif m.topic == "/front/aligned_depth_to_color/camera_info":
            header = {**m.fields["header"], "frame_id": "front_depth_optical_frame"}
            m = RosMessage("/front/depth/camera_info", m.log_ns, m.msgtype, {**info_depth, "header": header})
        msgs.append(m)
    bag = write_ros2(ep, tmp_path / name, messages=msgs)
    report = run_ingest(IngestConfig(), [bag], tmp_path / f"ds_{name}")
    return ep, K_color, front, EpisodeReader(tmp_path / f"ds_{name}" / "episodes" / report.episodes[0].id)


def _registration_error(ep, K_color, front, reader):
    errors, coverage = [], []
    for i in (0, 10, 20):
        t = int(reader.state()["t_ns"][i])
        truth = ep.render(K_color, front.T_base_cam, t).depth_m
        got = reader.depth_m("front", i)
        assert got.shape == (72, 96)
        both = (got > 0) & (truth > 0)
        coverage.append(both.sum() / (truth > 0).sum())
        errors.append(np.abs(got[both] - truth[both]))
    return np.concatenate(errors), min(coverage)


def test_depth_camera_not_registered_to_colour(tmp_path):
    """A depth sensor 2.5 cm beside the colour sensor with its own intrinsics: ingest registers it by reprojection."""
    # depth optical frame: 2.5 cm to the colour camera's left, slightly toed in, its own (wider) intrinsics
    T_color_depth = look_at(np.array([-0.025, 0.01, 0.0]), np.array([0.0, 0.0, 1.2]), np.array([0.0, -1.0, 0.0]))
    good = _unregistered_bag(tmp_path, "ok", T_color_depth, T_color_depth)
    err, coverage = _registration_error(*good)
    # a resampling: within one pixel's depth change plus quantisation almost everywhere (measured 99.8 %)
    assert _within_resampling_bound(*good) > 0.99
    # measured 0.28 mm, 0.93 with the mesh registration (the footprint splat: 4.3 mm, 0.99); the pixels left empty
    # are the rims of objects, where the depth camera cannot tell which surface the colour camera sees
    assert np.median(err) < 0.002 and coverage > 0.9, (np.median(err), coverage)
    # control: publishing the inverse transform (a classic frame mix-up) is measurably wrong (measured 61 %, 14 mm)
    bad = _unregistered_bag(tmp_path, "bad", T_color_depth, np.linalg.inv(T_color_depth))
    assert _within_resampling_bound(*bad) < 0.8
    assert np.median(_registration_error(*bad)[0]) > 2 * np.median(err)


def _within_resampling_bound(ep, K_color, front, reader):
    """Fraction of registered pixels whose error is within what nearest-pixel resampling allows.

    At these resolutions the table seen at a grazing angle changes depth by centimetres per pixel, so the bound is
    the local depth gradient (max neighbour difference) times one pixel, plus 2 mm quantisation.
    """
    ok, n = 0, 0
    for i in (0, 10, 20):
        t = int(reader.state()["t_ns"][i])
        truth = ep.render(K_color, front.T_base_cam, t).depth_m.astype(np.float64)
        got = reader.depth_m("front", i).astype(np.float64)
        pad = np.pad(truth, 1, mode="edge")
        grad = np.max([np.abs(pad[1 + dy : 1 + dy + truth.shape[0], 1 + dx : 1 + dx + truth.shape[1]] - truth)
                       for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0)
        both = (got > 0) & (truth > 0)
        ok += int((np.abs(got - truth) <= grad + 0.002)[both].sum())
        n += int(both.sum())
    return ok / n


def test_pose_topic_and_bool_gripper_topic(tmp_path):
    from dynarend_data.ingest.topics import CameraTopics, RobotTopics, TopicMap

    ep = generate_episode(CFG)
    msgs = [m for m in build_messages(ep) if m.topic != "/tf"]  # no end-effector tf: the pose comes from a topic
    r = ep.robot
    extra = []
    for k, t in enumerate(r.t_ns.tolist()):
        p = r.ee_pose[k]
        pose = {"header": {"stamp": t, "frame_id": "panda_link0"},
                "pose": {"position": dict(zip("xyz", map(float, p[:3]))),
                         "orientation": dict(zip("xyzw", map(float, p[3:])))}}
        extra.append(RosMessage("/ee_pose", t + 1_000_000, "geometry_msgs/msg/PoseStamped", pose))
        extra.append(RosMessage("/gripper_open", t + 1_000_000, "std_msgs/msg/Bool", {"data": bool(r.gripper_open[k])}))
    msgs = sorted(msgs + extra, key=lambda m: m.log_ns)
    bag = write_ros1(ep, tmp_path / "pose.bag", messages=msgs)
    tmap = TopicMap(
        cameras={"front": CameraTopics(rgb="/front/color/image_raw", camera_info="/front/color/camera_info")},
        robot=RobotTopics(joint_states="/joint_states", ee_pose_topic="/ee_pose", gripper_bool_topic="/gripper_open"),
    )
    report = run_ingest(IngestConfig(topic_map=tmap), [bag], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    st = reader.state()
    for i in range(reader.frame_count):
        t = int(st["t_ns"][i])
        truth = ep.robot_state_at(t)
        assert np.allclose(st["ee_pose"][i][:3], truth["ee_pose"][:3], atol=1e-9)
        q, qt = st["ee_pose"][i][3:], truth["ee_pose"][3:]
        assert min(np.abs(q - qt).max(), np.abs(q + qt).max()) < 1e-9
        assert bool(st["gripper_open"][i]) == bool(truth["gripper_open"])
    assert reader.manifest.cameras["front"].depth_key is None  # a camera without depth is fine


def test_pose_topic_in_another_frame_is_brought_into_the_base_frame(tmp_path):
    """PoseStamped in a mount frame below the base: composed with the tf to it, not stored as if in the base.

    Before, the header's frame was ignored: poses relative to the mount (here 0.1 m and 30 deg off the base) were
    stored as base-frame poses with exit 0. A frame the tf tree does not connect to the base is an error.
    """
    import pytest

    from dynarend_data.errors import IngestError
    from dynarend_data.geometry.se3 import euler_xyz_to_matrix, invert, make_transform, matrix_to_pose7, pose7_to_matrix
    from dynarend_data.ingest.topics import CameraTopics, RobotTopics, TopicMap

    ep = generate_episode(CFG)
    base, r = ep.meta.base_frame, ep.robot
    T_base_mount = make_transform(euler_xyz_to_matrix([0.0, 0.0, np.pi / 6]), [0.1, 0.0, 0.0])

    def write(frame: str, name: str):
        msgs = [m for m in build_messages(ep) if m.topic != "/tf"]
        mount = {"header": {"stamp": 0, "frame_id": base}, "child_frame_id": "mount",
                 "transform": _transform(T_base_mount)}
        msgs.append(RosMessage("/tf_static", 0, "tf2_msgs/msg/TFMessage", {"transforms": [mount]}, latched=True))
        for k, t in enumerate(r.t_ns.tolist()):
            p = matrix_to_pose7(invert(T_base_mount) @ pose7_to_matrix(r.ee_pose[k]))
            pose = {"header": {"stamp": t, "frame_id": frame},
                    "pose": {"position": dict(zip("xyz", map(float, p[:3]))),
                             "orientation": dict(zip("xyzw", map(float, p[3:])))}}
            msgs.append(RosMessage("/ee_pose", t + 1_000_000, "geometry_msgs/msg/PoseStamped", pose))
        return write_ros1(ep, tmp_path / name, messages=sorted(msgs, key=lambda m: m.log_ns))

    front = CameraTopics(rgb="/front/color/image_raw", camera_info="/front/color/camera_info")
    tmap = TopicMap(cameras={"front": front}, robot=RobotTopics(joint_states="/joint_states", ee_pose_topic="/ee_pose"))
    report = run_ingest(IngestConfig(topic_map=tmap), [write("mount", "mount.bag")], tmp_path / "ds")
    st = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id).state()
    for i, t in enumerate(st["t_ns"].tolist()):
        truth = ep.robot_state_at(int(t))["ee_pose"]
        assert np.abs(st["ee_pose"][i][:3] - truth[:3]).max() < 1e-9
        q = st["ee_pose"][i][3:]
        assert min(np.abs(q - truth[3:]).max(), np.abs(q + truth[3:]).max()) < 1e-9
    with pytest.raises(IngestError, match=r"topic /ee_pose: the end-effector poses are in frame 'world' "
                                          r"\(header.frame_id\), and /tf or /tf_static does not connect it"):
        run_ingest(IngestConfig(topic_map=tmap), [write("world", "world.bag")], tmp_path / "ds2")
    assert not (tmp_path / "ds2").exists()


def test_joint_velocities_by_finite_differences_when_absent(tmp_path):
    ep = generate_episode(CFG)
    msgs = [dataclasses.replace(m, fields={**m.fields, "velocity": np.zeros(0)}) if m.topic == "/joint_states" else m
            for m in build_messages(ep)]
    bag = write_ros1(ep, tmp_path / "novel.bag", messages=msgs)
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = EpisodeReader(tmp_path / "ds" / "episodes" / report.episodes[0].id)
    st = reader.state()
    err = [np.abs(st["joint_vel"][i] - ep.robot_state_at(int(st["t_ns"][i]))["joint_vel"]).max()
           for i in range(reader.frame_count)]
    # central differences of 50 Hz positions: exact on constant-speed stretches, off only at the 80 ms speed ramps
    assert np.median(err) < 1e-6 and max(err) < 0.5, (np.median(err), max(err))
