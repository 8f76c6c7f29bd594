"""Keyframes of synthetic episodes match the generator's true stop / gripper / end events within one frame."""

from __future__ import annotations

import numpy as np
import pytest
from kf_helpers import TINY, episode_readers, precision_recall, true_event_frames

from dynarend_data.keyframes.heuristics import KeyframeConfig, detect_keyframes
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import generate_episode


@pytest.mark.parametrize("name", ["ros30", "ros30_noisy", "rlbench20"])
@pytest.mark.parametrize("cfg", [KeyframeConfig(), KeyframeConfig(criterion="ee")], ids=["joint", "ee"])
def test_defaults_find_every_true_event_and_nothing_else(synthetic_datasets, name, cfg):
    ds, configs = synthetic_datasets[name]
    readers = episode_readers(ds)
    assert [r.id for r in readers] == sorted(r.id for r in readers) and len(readers) == len(configs)
    # RLBench ids are <task>_var0_ep<i> in the order written; ROS ids are synth_<seed>
    pairs = zip(readers, configs if name == "rlbench20" else sorted(configs, key=lambda c: c.name))
    for reader, synth in pairs:
        state = reader.state()
        res = detect_keyframes(state, cfg, episode=reader.id)
        truth = true_event_frames(synth, state["t_ns"])
        precision, recall = precision_recall(res.keyframes.tolist(), truth)
        assert (precision, recall) == (1.0, 1.0), (reader.id, res.keyframes.tolist(), res.reasons, truth)
        assert len(res.keyframes) == 7 and res.count("stop") == 4 and res.count("gripper") == 2
        assert res.reasons[-1] == "last" and res.warnings == []


def robot_state(cfg: SynthConfig) -> dict[str, np.ndarray]:
    """The recorded robot state at the robot rate, without rendering (camera rate = robot rate)."""
    rb = generate_episode(cfg).robot
    return {"t_ns": rb.t_ns, "joint_vel": rb.joint_vel, "joint_pos": rb.joint_pos, "ee_pose": rb.ee_pose,
            "gripper_open": rb.gripper_open.astype(np.uint8)}


def test_heavy_velocity_noise_needs_the_filter():
    # joint_noise_std 0.05 rad/s: max over 7 joints of |noise| crosses 0.1 rad/s in ~30 % of resting frames
    scores, counts, filtered = [], [], []
    for seed in range(6):
        synth = SynthConfig(seed=seed, camera_rate_hz=30.0, robot_rate_hz=30.0,
                            realism=RealismConfig(joint_noise_std=0.05), **TINY)
        state = robot_state(synth)
        truth = true_event_frames(synth, state["t_ns"])
        raw = detect_keyframes(state, KeyframeConfig())
        counts.append(len(raw.keyframes))
        scores.append(precision_recall(raw.keyframes.tolist(), truth)[0])
        res = detect_keyframes(state, KeyframeConfig(filter_window=5))
        filtered.append(precision_recall(res.keyframes.tolist(), truth))
    assert min(counts) > 12 and max(scores) < 0.7  # the dwells fragment without a filter
    assert filtered == [(1.0, 1.0)] * 6  # a 5-frame (0.17 s) moving average restores them


def test_min_dwell_ignores_a_slow_pass_through_zero():
    # a joint that reverses direction passes through zero velocity for a few frames without the robot stopping
    t = np.arange(120, dtype=np.int64) * 33_333_333
    v = np.full((120, 1), 0.5)
    v[40:44, 0] = [0.08, 0.02, -0.03, -0.09]  # 0.1 s below threshold: a slow pass
    v[80:110, 0] = 0.0  # a 1 s dwell
    state = {"t_ns": t, "joint_vel": v, "gripper_open": np.ones(120, np.uint8)}
    assert detect_keyframes(state).keyframes.tolist() == [40, 80, 119]
    assert detect_keyframes(state, KeyframeConfig(min_dwell_s=0.2)).keyframes.tolist() == [80, 119]
