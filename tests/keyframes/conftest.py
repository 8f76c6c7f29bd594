"""Fixtures of the keyframe tests (helpers are in kf_helpers.py, importable by name)."""

from __future__ import annotations

from pathlib import Path

import pytest
from kf_helpers import NOISY, SEEDS, TINY, make_dataset

from dynarend_data.synthetic.config import SynthConfig


@pytest.fixture(scope="session")
def synthetic_datasets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, list[SynthConfig]]]:
    """Ingested synthetic datasets: ROS1 at 30 Hz clean and with realism, RLBench at 20 Hz (3 seeds each)."""
    root = tmp_path_factory.mktemp("kf_synth")
    out = {}
    specs = {
        "ros30": ("ros1", [SynthConfig(seed=s, camera_rate_hz=30.0, **TINY) for s in SEEDS]),
        "ros30_noisy": ("ros1", [SynthConfig(seed=s, camera_rate_hz=30.0, realism=NOISY, **TINY) for s in SEEDS]),
        "rlbench20": ("rlbench", [SynthConfig(seed=s, camera_rate_hz=20.0, **TINY) for s in SEEDS]),
    }
    for name, (fmt, cfgs) in specs.items():
        out[name] = (make_dataset(root / name, fmt, cfgs), cfgs)
    return out
