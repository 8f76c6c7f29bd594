"""Keyframe detection speed: ours (vectorised numpy) beside a straight Python re-statement of PerAct's loop.

Two workloads: the real KUKA LWR episode (4101 frames at 100 Hz, 7 joints, after ingest) and many synthetic
episodes (robot state of 10 s pick-and-place episodes at 30 Hz, no rendering). The peer is PerAct's
``keypoint_discovery`` / ``_is_stopped`` loop (helpers/demo_loading_utils.py) as PAPER_NOTES.md paraphrases it, with
the i = 0, 1 wrap-around clamped, run on a list of per-frame observations as PerAct's Demo holds them. Ours is
``detect_keyframes(state, KeyframeConfig(rule="peract"))`` on the state arrays (same result, checked), and the
default dwell rule for reference. Prints the median of --repeats runs of each and the ratio.
Run: .venv/bin/python benchmarks/bench_keyframes.py [--repeats N] [--episodes N]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

KUKA = Path(__file__).resolve().parents[1].parent / "shared" / "fixtures" / "real" / "kuka_lwr_joint_states.bag"


@dataclass
class Obs:
    joint_velocities: np.ndarray
    gripper_open: float


def peract_keypoints(demo: list[Obs], stopping_delta: float = 0.1) -> list[int]:
    """PerAct's keypoint_discovery loop (clamped at i = 0, 1)."""

    def is_stopped(i: int, obs: Obs, stopped_buffer: int) -> bool:
        next_is_not_final = i == (len(demo) - 2)
        gripper_state_no_change = i < (len(demo) - 2) and (
            obs.gripper_open == demo[i + 1].gripper_open
            and obs.gripper_open == demo[max(i - 1, 0)].gripper_open
            and demo[max(i - 2, 0)].gripper_open == demo[max(i - 1, 0)].gripper_open
        )
        small_delta = np.allclose(obs.joint_velocities, 0, atol=stopping_delta)
        return stopped_buffer <= 0 and small_delta and (not next_is_not_final) and gripper_state_no_change

    keypoints: list[int] = []
    prev_gripper_open = demo[0].gripper_open
    stopped_buffer = 0
    for i, obs in enumerate(demo):
        stopped = is_stopped(i, obs, stopped_buffer)
        stopped_buffer = 4 if stopped else stopped_buffer - 1
        last = i == (len(demo) - 1)
        if i != 0 and (obs.gripper_open != prev_gripper_open or last or stopped):
            keypoints.append(i)
        prev_gripper_open = obs.gripper_open
    if len(keypoints) > 1 and (keypoints[-1] - 1) == keypoints[-2]:
        keypoints.pop(-2)
    return keypoints


def median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def as_demo(state: dict[str, np.ndarray]) -> list[Obs]:
    g = state["gripper_open"].astype(np.float64)
    g[state["gripper_open"] == 255] = 1.0  # unknown: constant, as our gripper-rules-off fallback
    return [Obs(v, float(x)) for v, x in zip(state["joint_vel"], g)]


def kuka_state() -> dict[str, np.ndarray]:
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.ingest.run import IngestConfig, run_ingest

    with tempfile.TemporaryDirectory() as tmp:
        report = run_ingest(IngestConfig(), [KUKA], Path(tmp) / "ds")
        return EpisodeReader(Path(tmp) / "ds" / "episodes" / report.episodes[0].id).state()


def synthetic_states(n: int) -> list[dict[str, np.ndarray]]:
    from dynarend_data.synthetic.config import RealismConfig, SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    out = []
    for seed in range(n):
        cfg = SynthConfig(seed=seed, duration_s=10.0, width=32, height=24, num_cameras=1, camera_rate_hz=30.0,
                          robot_rate_hz=30.0, realism=RealismConfig(joint_noise_std=0.01))
        rb = generate_episode(cfg).robot
        out.append({"t_ns": rb.t_ns, "joint_vel": rb.joint_vel, "joint_pos": rb.joint_pos, "ee_pose": rb.ee_pose,
                    "gripper_open": rb.gripper_open.astype(np.uint8)})
    return out


def main() -> None:
    from dynarend_data.keyframes.heuristics import KeyframeConfig, detect_keyframes

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=200)
    args = parser.parse_args()
    peract, dwell = KeyframeConfig(rule="peract"), KeyframeConfig()
    print(f"python {platform.python_version()}, numpy {np.__version__}, {platform.machine()}")
    workloads = [("KUKA LWR bag, 1 episode x 4101 frames", [kuka_state()]),
                 (f"synthetic, {args.episodes} episodes x 301 frames", synthetic_states(args.episodes))]
    for name, states in workloads:
        demos = [as_demo(s) for s in states]
        for s, d in zip(states, demos):  # same keyframes, frame for frame
            assert detect_keyframes(s, peract).keyframes.tolist() == peract_keypoints(d)
        t_peer = median_time(lambda: [peract_keypoints(d) for d in demos], args.repeats)  # noqa: B023
        t_ours = median_time(lambda: [detect_keyframes(s, peract) for s in states], args.repeats)  # noqa: B023
        t_dwell = median_time(lambda: [detect_keyframes(s, dwell) for s in states], args.repeats)  # noqa: B023
        frames = sum(len(s["t_ns"]) for s in states)
        print(f"{name} ({frames} frames), median of {args.repeats}:")
        print(f"  PerAct loop (Python)        {t_peer * 1e3:9.2f} ms  ({frames / t_peer / 1e6:6.2f} M frames/s)")
        print(f"  ours, rule=peract (numpy)   {t_ours * 1e3:9.2f} ms  ({frames / t_ours / 1e6:6.2f} M frames/s)"
              f"  -> {t_peer / t_ours:5.1f}x faster")
        print(f"  ours, rule=dwell (default)  {t_dwell * 1e3:9.2f} ms  -> {t_peer / t_dwell:5.1f}x faster")


if __name__ == "__main__":
    main()
