"""Bad recordings: each gives a clear error (exit 1, file and field named, no traceback) and writes nothing."""

from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
from dynarend_cli.main import main

from dynarend_data.synthetic.config import SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.writers.rlbench import write_rlbench
from dynarend_data.synthetic.writers.ros import build_messages, write_ros1, write_ros2

CFG = SynthConfig(seed=2, duration_s=2.0, width=48, height=36, camera_rate_hz=10.0, robot_rate_hz=50.0)


def run_ingest_cli(capsys, *args):
    code = main(["ingest", *map(str, args)])
    err = capsys.readouterr().err
    return code, err


def assert_clean_failure(code, err, out: Path, *names):
    assert code == 1, err
    assert err.startswith("error: ") and "Traceback" not in err
    for n in names:
        assert str(n) in err, f"{n!r} not in {err!r}"
    assert not out.exists()
    leftovers = [p.name for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")]
    assert not leftovers, leftovers


def messages(**kw):
    return list(build_messages(generate_episode(CFG), **kw))


def replace(msg, **fields):
    return dataclasses.replace(msg, fields={**msg.fields, **fields})


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite", "mcap"])
def test_truncated_recording(tmp_path, capsys, fmt):
    from dynarend_data.synthetic.run import synthesize

    rec = synthesize([CFG], tmp_path / "rec", fmt).episodes[0].recording
    target = rec if rec.is_file() else next(rec.glob("*.db3"))
    data = target.read_bytes()
    target.write_bytes(data[: int(len(data) * 0.6)])
    code, err = run_ingest_cli(capsys, rec, "--out", tmp_path / "ds")
    repair = {"ros1": "rosbag reindex", "ros2-sqlite": "ros2 bag reindex", "mcap": "mcap recover -o"}[fmt]
    assert_clean_failure(code, err, tmp_path / "ds", rec, "if the recording was cut short", repair)


def test_unclosed_ros1_recording_is_named(tmp_path, capsys):
    active = tmp_path / "rec.bag.active"  # what rosbag record leaves when it is killed
    active.write_bytes(write_ros1(generate_episode(CFG), tmp_path / "a.bag").read_bytes()[:5000])
    code, err = run_ingest_cli(capsys, active, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", active, "`rosbag reindex` it and rename it to .bag")


def test_corrupt_bytes(tmp_path, capsys):
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag")
    data = bytearray(bag.read_bytes())
    data[len(data) // 3 : len(data) // 3 + 4096] = os.urandom(4096)
    bag.write_bytes(bytes(data))
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", bag)


def test_empty_bag(tmp_path, capsys):
    bag = write_ros1(generate_episode(CFG), tmp_path / "empty.bag", messages=[])
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "no topics")


def test_missing_topic(tmp_path, capsys):
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag")
    tmap = tmp_path / "map.yaml"
    tmap.write_text("cameras:\n  front:\n    rgb: /front/color/image_raw\n    camera_info: /nope/camera_info\n")
    code, err = run_ingest_cli(capsys, bag, "--topics", tmap, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "/nope/camera_info", "not in the recording")


def test_image_size_not_matching_camera_info(tmp_path, capsys):
    msgs = [replace(m, width=96, height=72) if m.topic == "/front/color/camera_info" else m for m in messages()]
    bag = write_ros2(generate_episode(CFG), tmp_path / "bag", messages=msgs)
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "/front/color/image_raw", "48x36", "96x72")


def test_all_nan_depth(tmp_path, capsys):
    msgs, seen = [], 0
    for m in messages(depth_encoding="32FC1"):
        if m.topic == "/front/aligned_depth_to_color/image_raw":
            seen += 1
            if seen == 5:
                m = replace(m, data=np.full(48 * 36, np.nan, "<f4").view(np.uint8))
        msgs.append(m)
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag", messages=msgs)
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "/front/aligned_depth_to_color/image_raw", "message 4")


def test_non_monotonic_stamps(tmp_path, capsys):
    msgs = messages()
    rgb = [i for i, m in enumerate(msgs) if m.topic == "/front/color/image_raw"]
    a, b = rgb[3], rgb[4]
    sa, sb = msgs[a].fields["header"]["stamp"], msgs[b].fields["header"]["stamp"]
    msgs[a] = replace(msgs[a], header={**msgs[a].fields["header"], "stamp": sb})
    msgs[b] = replace(msgs[b], header={**msgs[b].fields["header"], "stamp": sa})
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag", messages=msgs)
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "/front/color/image_raw", "must increase", "message 4")


def test_unset_image_stamps(tmp_path, capsys):
    """A publisher that leaves header.stamp at 0: said so, not "stamped 0.000000 s after ... 0.000000 s"."""
    msgs = [replace(m, header={**m.fields["header"], "stamp": 0}) if m.topic == "/front/color/image_raw" else m
            for m in messages()]
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag", messages=msgs)
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    n = sum(m.topic == "/front/color/image_raw" for m in msgs)
    assert_clean_failure(code, err, tmp_path / "ds", bag, f"topic /front/color/image_raw: {n} of its {n} messages "
                         "have header stamp 0 (unset by the publisher)")


def test_calibration_file_whose_rotation_is_not_a_rotation(tmp_path, capsys):
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag")
    calib = tmp_path / "front.yaml"
    calib.write_text("T_panda_link0_ext_front:\n  - [1, 0, 0, 0.5]\n  - [0, -1, 0, 0]\n  - [0, 0, 1, 1]\n"
                     "  - [0, 0, 0, 1]\n")
    code, err = run_ingest_cli(capsys, bag, "--calib", calib, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", calib, "rotation")


class _Evil:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


def test_malicious_pickle_in_rlbench_folder(tmp_path, capsys):
    ep_dir = write_rlbench(generate_episode(CFG.model_copy(update={"camera_rate_hz": 20.0})), tmp_path / "rlb")
    sentinel = tmp_path / "pwned"
    (ep_dir / "low_dim_obs.pkl").write_bytes(pickle.dumps(_Evil(sentinel)))
    code, err = run_ingest_cli(capsys, ep_dir, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", "low_dim_obs.pkl", "system")
    assert not sentinel.exists()


def test_not_a_recording(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("hello")
    code, err = run_ingest_cli(capsys, f, "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", f, "not a recognised recording")
    code, err = run_ingest_cli(capsys, tmp_path / "absent", "--out", tmp_path / "ds")
    assert_clean_failure(code, err, tmp_path / "ds", "no such file")


def test_end_effector_in_another_tf_tree_than_the_cameras(tmp_path, capsys):
    """No hand-eye edge (base -> camera link) on /tf_static: the cameras' tree and the robot's are apart.

    Before, ingest posed the cameras in the camera link's tree and the end effector in the robot's, both stored as
    the base frame (the fused points 142 mm off in the robot frame), with exit 0.
    """
    ep = generate_episode(CFG)
    base, ee = ep.meta.base_frame, ep.meta.ee_frame

    def no_hand_eye(m):
        if m.topic != "/tf_static":
            return m
        kept = [t for t in m.fields["transforms"] if t["header"]["frame_id"] != base]
        return replace(m, transforms=kept)

    msgs = [no_hand_eye(m) for m in build_messages(ep)]
    bag = write_ros1(ep, tmp_path / "a.bag", messages=msgs)
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds")
    cam_link = f"{ep.cameras[0].name}_link"
    assert_clean_failure(code, err, tmp_path / "ds", bag, f"end-effector frame {ee!r} is not connected to the base "
                         f"frame {cam_link!r}", f"hangs from {base!r}", "--calib")


def test_mapped_topic_of_another_message_type(tmp_path, capsys):
    """A map's gripper_bool_topic pointing at a JointState topic: named with both types, no internal error."""
    from dynarend_data.ingest.rosbag import propose_for_recording

    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag")
    tmap = propose_for_recording(bag)
    robot = tmap.robot.model_copy(update={"gripper_bool_topic": "/joint_states"})
    (tmp_path / "map.yaml").write_text(tmap.model_copy(update={"robot": robot}).to_yaml())
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds", "--topics", tmp_path / "map.yaml")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "topic /joint_states (the topic map's gripper_bool_topic) "
                         "carries sensor_msgs/msg/JointState; expected std_msgs/msg/Bool")


def test_rate_faster_than_a_camera(tmp_path, capsys):
    """``--rate 60`` on 10 Hz cameras: before, 10 Hz frames were stored as 60 Hz (an export played them 6x fast)."""
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag")
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds", "--rate", "60")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "rate 60 Hz (--rate or rate_hz) is faster than topic",
                         "(10.0 Hz)", "at most 10.0 Hz")
    assert run_ingest_cli(capsys, bag, "--out", tmp_path / "ds", "--rate", "5")[0] == 0


def test_rlbench_only_camera_option_on_a_ros_bag(tmp_path, capsys):
    """``--cameras`` on a ROS bag was ignored (every camera kept, exit 0)."""
    bag = write_ros1(generate_episode(CFG), tmp_path / "a.bag")
    code, err = run_ingest_cli(capsys, bag, "--out", tmp_path / "ds", "--cameras", "nope")
    assert_clean_failure(code, err, tmp_path / "ds", bag, "--cameras selects the cameras of RLBench episodes",
                         "ros1 recording", "--topics MAP.yaml")
