"""The real KUKA LWR bag (41 s at 100 Hz, 7 joints, no gripper, no ee pose): a plausible count and a timeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dynarend_data.dataset.episodes import EpisodeReader
from dynarend_data.ingest.run import IngestConfig, run_ingest
from dynarend_data.keyframes.heuristics import KeyframeConfig, detect_keyframes
from dynarend_data.keyframes.plot import plot_timeline


@pytest.fixture(scope="module")
def kuka(real_fixtures: Path, tmp_path_factory: pytest.TempPathFactory) -> EpisodeReader:
    out = tmp_path_factory.mktemp("kuka") / "ds"
    report = run_ingest(IngestConfig(), [real_fixtures / "kuka_lwr_joint_states.bag"], out)
    return EpisodeReader(out / "episodes" / report.episodes[0].id)


def test_defaults_give_a_plausible_count_in_low_speed_intervals(kuka, tmp_path):
    state = kuka.state()
    assert kuka.frame_count == 4101 and state["joint_vel"].shape == (4101, 7)
    res = detect_keyframes(state, KeyframeConfig(), episode=kuka.id, all_signals=True)
    # The arm rests 7.4 s, moves for 24 s with seven slow-downs below 0.1 rad/s (0.05-0.27 s each; the deepest to
    # 0.016 rad/s at 27.9 s), then rests 9.5 s. One keyframe per slow-down, the final rest and the last frame: 9.
    # PAPER_NOTES: real demos give 4-15 keyframes; the start rest gives none.
    assert 5 <= len(res.keyframes) <= 12, res.keyframes.tolist()
    assert res.keyframes[-1] == 4100 and res.count("stop") == len(res.keyframes) - 1
    speed = np.abs(state["joint_vel"]).max(axis=1)
    for k in res.keyframes:
        assert speed[k] <= 0.1 and res.stationary[k]  # inside a low-speed interval
        first = next(a for a, b in res.intervals if a <= k <= b)
        assert k == first or k == 4100  # the interval's first frame: one keyframe per interval
    assert all(np.median(speed[max(a - 50, 0) : a]) > 0.1 for a, _ in res.intervals[1:])  # each follows motion
    assert res.keyframes[0] > 720  # not in the initial rest (frames 0-741)
    assert any("gripper state unknown" in w for w in res.warnings)
    # PerAct's rule re-triggers every 5 frames in the rests: hundreds of keyframes
    assert len(detect_keyframes(state, KeyframeConfig(rule="peract")).keyframes) > 300
    # a minimum dwell of 0.1 s drops the shortest slow passes
    assert len(detect_keyframes(state, KeyframeConfig(min_dwell_s=0.1)).keyframes) < len(res.keyframes)
    png = plot_timeline(res, tmp_path / "kuka.png")
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
