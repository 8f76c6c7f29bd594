"""Camera-only ROS recordings (no robot, no /tf): the base frame is the reference camera, said once (issue 16).

The bags are the synthetic ROS writer's (:func:`dynarend_data.synthetic.writers.ros.build_messages`, dynarend
layout, ROS1) with the robot's topics (/joint_states, /tf) left out and /tf_static rewritten per test; the truth
is the episode's camera mounts.
"""

from __future__ import annotations

import numpy as np
from dynarend_cli.main import main

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.geometry.se3 import invert
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.writers.ros import _transform, build_messages, write_ros1

CFG = dict(seed=5, duration_s=2.0, width=64, height=48, camera_rate_hz=5.0, robot_rate_hz=20.0)
ROBOT_TOPICS = ("/joint_states", "/tf")
CAMERA_ONLY = "camera-only recording"


def _camera_only_bag(ep, out, *, tf_static: str):
    """The episode's camera topics only; ``tf_static``: ``none``, ``cameras`` (reference -> others) or ``base``."""
    poses = {c.name: np.asarray(c.T_base_cam, float) for c in ep.cameras}
    ref = ep.cameras[0]
    messages = []
    for m in build_messages(ep, ros2=False):
        if m.topic in ROBOT_TOPICS:
            continue
        if m.topic == "/tf_static":
            if tf_static == "none":
                continue
            if tf_static == "cameras":  # a rig calibrated relative to its first camera (no world, no robot)
                stamp = m.fields["transforms"][0]["header"]["stamp"]
                edges = [{"header": {"stamp": stamp, "frame_id": ref.optical_frame}, "child_frame_id": c.optical_frame,
                          "transform": _transform(invert(poses[ref.name]) @ poses[c.name])}
                         for c in ep.cameras[1:]]
                m = type(m)(m.topic, m.log_ns, m.msgtype, {"transforms": edges}, m.latched)
        messages.append(m)
    assert not any(m.topic in ROBOT_TOPICS for m in messages)
    return write_ros1(ep, out, messages=messages)


def _reader(ds):
    return EpisodeReader(next((ds / "episodes").iterdir()))


def test_one_camera_no_tf_is_based_at_the_camera(tmp_path):
    ep = generate_episode(SynthConfig(**CFG, num_cameras=1))
    bag = _camera_only_bag(ep, tmp_path / "one.bag", tf_static="none")
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert reader.frame_count == 11 and reader.cameras == ["front"]
    assert reader.manifest.robot.base_frame == "front_color_optical_frame"
    np.testing.assert_array_equal(reader.T_base_cam("front", 0), np.eye(4))
    said = [w for w in report.warnings if CAMERA_ONLY in w]
    assert len(said) == 1 and "no tf to the cameras" in said[0] and "base_frame" in said[0]
    st = reader.state()
    assert np.isnan(st["ee_pose"]).all()


def test_cameras_placed_relative_to_the_reference_camera(tmp_path):
    ep = generate_episode(SynthConfig(**CFG, num_cameras=3))
    bag = _camera_only_bag(ep, tmp_path / "rig.bag", tf_static="cameras")
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert reader.cameras == ["front", "left_shoulder", "right_shoulder"]
    assert reader.manifest.robot.base_frame == "front_color_optical_frame"
    T_base_front = np.asarray(ep.cameras[0].T_base_cam, float)
    np.testing.assert_array_equal(reader.T_base_cam("front", 0), np.eye(4))
    for cam in ep.cameras[1:]:
        truth = invert(T_base_front) @ np.asarray(cam.T_base_cam, float)  # the camera in the front camera's frame
        assert np.abs(reader.T_base_cam(cam.name, 0) - truth).max() < 1e-6
    said = [w for w in report.warnings if CAMERA_ONLY in w]
    assert len(said) == 1 and "left_shoulder, right_shoulder are placed relative to it by tf" in said[0]


def test_a_camera_frame_named_as_base_frame(tmp_path):
    ep = generate_episode(SynthConfig(**CFG, num_cameras=2))
    bag = _camera_only_bag(ep, tmp_path / "rig.bag", tf_static="cameras")
    proposed = run_ingest(IngestConfig(), [bag], tmp_path / "ds0").topic_maps
    tmap = next(iter(proposed.values())).model_copy(update={"base_frame": "left_shoulder_color_optical_frame"})
    report = run_ingest(IngestConfig(topic_map=tmap), [bag], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert reader.manifest.robot.base_frame == "left_shoulder_color_optical_frame"
    np.testing.assert_array_equal(reader.T_base_cam("left_shoulder", 0), np.eye(4))
    T_base = {c.name: np.asarray(c.T_base_cam, float) for c in ep.cameras}
    truth = invert(T_base["left_shoulder"]) @ T_base["front"]
    assert np.abs(reader.T_base_cam("front", 0) - truth).max() < 1e-6
    assert not [w for w in report.warnings if CAMERA_ONLY in w]  # the user chose the base frame: nothing to say


def test_a_tf_tree_with_its_own_root_keeps_it(tmp_path):
    """No robot, but /tf_static roots the cameras at a world frame: that root stays the base, nothing said."""
    ep = generate_episode(SynthConfig(**CFG, num_cameras=2))
    bag = _camera_only_bag(ep, tmp_path / "world.bag", tf_static="base")
    report = run_ingest(IngestConfig(), [bag], tmp_path / "ds")
    reader = _reader(tmp_path / "ds")
    assert reader.manifest.robot.base_frame == ep.meta.base_frame
    for cam in ep.cameras:
        assert np.abs(reader.T_base_cam(cam.name, 0) - np.asarray(cam.T_base_cam, float)).max() < 1e-6
    assert not [w for w in report.warnings if CAMERA_ONLY in w]


def test_cli_says_it_once(tmp_path, capsys):
    ep = generate_episode(SynthConfig(**CFG, num_cameras=2))
    bag = _camera_only_bag(ep, tmp_path / "rig.bag", tf_static="cameras")
    assert main(["ingest", str(bag), "--out", str(tmp_path / "ds")]) == 0
    out, err = capsys.readouterr()
    assert (out + err).count(CAMERA_ONLY) == 1
    assert err.count(CAMERA_ONLY) == 1  # on stderr
    assert "1 warning(s), see above" in out
