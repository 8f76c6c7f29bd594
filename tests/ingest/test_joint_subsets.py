"""A JointState topic whose messages carry only some of the joints (issue 17): interpolated per joint, never NaN.

Some drivers publish the arm and the gripper as separate JointState messages on one topic, or a few joints per
message. Real ROS1 bags are written by the synthetic writer with its ``/joint_states`` messages split or filtered,
ingested through ``run_ingest``, and the stored joints compared with the synthetic truth (the writer's own joint
values) interpolated at the stored frame times from the messages that carry each joint.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dynarend_data.errors import IngestError

NS = 1_000_000_000
ARM = slice(0, 7)


@pytest.fixture(scope="module")
def episode() -> Any:
    """One tiny synthetic episode (32x24, 2 s, cameras at 5 Hz, robot at 20 Hz): 7 arm + 2 finger joints."""
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    return generate_episode(SynthConfig(seed=5, duration_s=2.0, width=32, height=24, camera_rate_hz=5.0,
                                        robot_rate_hz=20.0, num_cameras=1))


Split = Callable[[int, dict[str, Any]], list[Any]]  # each part: the fields, or (topic, fields)


def _subset(fields: dict[str, Any], idx: list[int]) -> dict[str, Any]:
    """The JointState ``fields`` reduced to the joints at ``idx`` (name, position and velocity alike)."""
    return {**fields, "name": [fields["name"][i] for i in idx],
            "position": np.asarray(fields["position"])[idx], "velocity": np.asarray(fields["velocity"])[idx]}


def _ingest(episode: Any, tmp: Path, split: Split) -> dict[str, np.ndarray]:
    """Write the episode as a ROS1 bag with each /joint_states message replaced by ``split(i, fields)``, ingest it."""
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.synthetic.writers.ros import build_messages, write_ros1

    def messages() -> Iterator[Any]:
        k = 0
        for msg in build_messages(episode, ros2=False):
            if msg.topic != "/joint_states":
                yield msg
                continue
            for part in split(k, msg.fields):
                topic, fields = part if isinstance(part, tuple) else (msg.topic, part)
                yield dataclasses.replace(msg, topic=topic, fields=fields)
            k += 1

    bag = write_ros1(episode, tmp / "rec.bag", messages=messages())
    run_ingest(IngestConfig(), [bag], tmp / "ds")
    (ep,) = (tmp / "ds" / "episodes").iterdir()
    reader = EpisodeReader(ep)
    assert reader.manifest.robot.joint_names == list(episode.robot.joint_names)
    return reader.state()


def _truth(episode: Any, t_ns: np.ndarray, carried: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The writer's joint positions and velocities, interpolated at ``t_ns`` from the samples that carry each joint.

    ``carried[j]`` are the robot-sample indices whose messages carry arm joint ``j``.
    """
    rt = np.asarray(episode.robot.t_ns, np.int64)
    jp = np.asarray(episode.robot.joint_pos, np.float64)
    jv = np.asarray(episode.robot.joint_vel, np.float64)
    pos = np.stack([np.interp(t_ns / NS, rt[k] / NS, jp[k, j]) for j, k in sorted(carried.items())], 1)
    vel = np.stack([np.interp(t_ns / NS, rt[k] / NS, jv[k, j]) for j, k in sorted(carried.items())], 1)
    return pos, vel


def test_arm_and_gripper_in_separate_messages_store_what_one_message_stores(episode: Any, tmp_path: Path) -> None:
    whole = _ingest(episode, tmp_path / "whole", lambda k, f: [f])
    split = _ingest(episode, tmp_path / "split", lambda k, f: [_subset(f, list(range(7))), _subset(f, [7, 8])])
    n = len(episode.robot.t_ns)
    pos, vel = _truth(episode, split["t_ns"], {j: np.arange(n) for j in range(7)})
    for st in (whole, split):
        assert st["joint_pos"].shape == (len(st["t_ns"]), 7)
        assert np.isfinite(st["joint_pos"]).all() and np.isfinite(st["joint_vel"]).all()
        np.testing.assert_allclose(st["joint_pos"], pos, rtol=0, atol=1e-9)
        np.testing.assert_allclose(st["joint_vel"], vel, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(split["gripper_open"], whole["gripper_open"])
    assert set(np.unique(split["gripper_open"]).tolist()) == {0, 1}  # the gripper closes and opens again


GRIPPER_TOPIC = "/franka_gripper/joint_states"


@pytest.mark.parametrize("arm_topic, fingers_on_arm_topic", [
    ("/franka_state_controller/joint_states", False),  # franka_ros recorded without joint_state_publisher
    ("/joint_states", False),  # the arm alone on /joint_states, the fingers on the gripper node's topic
    ("/joint_states", True),  # franka_ros merged /joint_states beside the gripper's own topic
])
def test_gripper_on_its_own_topic_stores_what_one_topic_stores(
        episode: Any, tmp_path: Path, arm_topic: str, fingers_on_arm_topic: bool) -> None:
    """Before, ingest read one JointState topic: the first by name (the gripper's), so the arm was dropped
    (``joint_names: []``), or ``/joint_states`` alone, so the gripper state was unknown; both with exit 0."""
    whole = _ingest(episode, tmp_path / "whole", lambda k, f: [f])

    def split(k: int, f: dict[str, Any]) -> list[Any]:
        arm = f if fingers_on_arm_topic else _subset(f, list(range(7)))
        gripper = _subset(f, [7, 8])
        if fingers_on_arm_topic:  # another copy, always open: the arm topic's values must be the ones kept
            gripper = {**gripper, "position": np.full(2, 0.04)}
        return [(arm_topic, arm)] + ([(GRIPPER_TOPIC, gripper)] if k % 3 == 0 or fingers_on_arm_topic else [])

    st = _ingest(episode, tmp_path / "split", split)
    np.testing.assert_array_equal(st["joint_pos"], whole["joint_pos"])
    if fingers_on_arm_topic:
        np.testing.assert_array_equal(st["gripper_open"], whole["gripper_open"])
    else:  # the fingers at a third of the rate: the same open/closed state, a sample later at most
        assert set(np.unique(st["gripper_open"]).tolist()) == {0, 1}
        assert np.mean(st["gripper_open"] == whole["gripper_open"]) > 0.9


def test_three_of_nine_joints_per_message_are_interpolated_per_joint(episode: Any, tmp_path: Path) -> None:
    """Joints 0-2 in every 3rd sample only, joints 3-6 in every sample, fingers in every 2nd: no NaN anywhere."""
    groups = ([0, 1, 2], [3, 4, 5, 6], [7, 8])

    def split(k: int, f: dict[str, Any]) -> list[dict[str, Any]]:
        keep = [g for g, every in zip(groups, (3, 1, 2)) if k % every == 0]
        return [_subset(f, g) for g in keep]

    st = _ingest(episode, tmp_path, split)
    n = len(episode.robot.t_ns)
    carried = {j: np.arange(0, n, 3) if j < 3 else np.arange(n) for j in range(7)}
    pos, vel = _truth(episode, st["t_ns"], carried)
    assert np.isfinite(st["joint_pos"]).all() and np.isfinite(st["joint_vel"]).all()
    np.testing.assert_allclose(st["joint_pos"], pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(st["joint_vel"], vel, rtol=0, atol=1e-9)
    full_rate = _truth(episode, st["t_ns"], {j: np.arange(n) for j in range(7)})[0]
    # the third-rate joints differ from a full-rate interpolation: each joint used its own samples
    assert np.abs(st["joint_pos"][:, :3] - full_rate[:, :3]).max() > 1e-3
    assert set(np.unique(st["gripper_open"]).tolist()) <= {0, 1}


def test_a_joint_that_is_never_carried_is_an_error_naming_topic_and_joint(episode: Any, tmp_path: Path) -> None:
    def nan_joint(k: int, f: dict[str, Any]) -> list[dict[str, Any]]:
        p = np.asarray(f["position"], np.float64).copy()
        p[4] = np.nan  # named in every message, its position never known
        return [{**f, "position": p}]

    with pytest.raises(IngestError, match=r"topic /joint_states: joint 'panda_joint5' has no \(finite\) position"):
        _ingest(episode, tmp_path, nan_joint)


def test_positions_of_another_length_than_names_are_an_error_naming_the_message(episode: Any, tmp_path: Path) -> None:
    def short(k: int, f: dict[str, Any]) -> list[dict[str, Any]]:
        return [{**f, "position": np.asarray(f["position"])[:3]} if k == 4 else f]

    with pytest.raises(IngestError, match=r"topic /joint_states message 4: expected as many positions as names "
                                          r"\(9: .*\), found 3"):
        _ingest(episode, tmp_path, short)
