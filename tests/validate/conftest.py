"""Fixtures of the validate tests: one small sound dataset (with keyframes) and records built from it, once."""

from __future__ import annotations

from pathlib import Path

import pytest
from fixtures.datasets import copy_dataset, keyframed_dataset

# 64x48, 2 fixed cameras (front, left_shoulder) + wrist, 2 s at 10 Hz: 21 frames
SMALL = dict(seed=5, duration_s=2.0, width=64, height=48, camera_rate_hz=10.0, robot_rate_hz=50.0, wrist_camera=True)
#: .npy members throughout: the checks of each member's values are tested on raw arrays; PNG members (the default)
#: are decoded by the same parser first (records/layout.py decode_member), tested in test_validate_records.py.
RECORDS = dict(resolution=32, max_points=2000, generated_views=0, shard_size=300_000, rgb_codec="npy",
               depth_codec="npy")


@pytest.fixture(scope="session")
def sound_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The sound dataset (read-only: tests copy it before changing it)."""
    return keyframed_dataset(tmp_path_factory.mktemp("validate_ds"), **SMALL)


@pytest.fixture(scope="session")
def sound_records(sound_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Records built from :func:`sound_dataset` (read-only), several shards."""
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    out = tmp_path_factory.mktemp("validate_rec") / "rec"
    build_records(RecordsConfig(**RECORDS), sound_dataset, out)
    return out


@pytest.fixture(scope="session")
def sound_png_records(sound_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Records with the default PNG image members, built from :func:`sound_dataset` (read-only)."""
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    out = tmp_path_factory.mktemp("validate_png_rec") / "rec"
    build_records(RecordsConfig(**{**RECORDS, "rgb_codec": "png", "depth_codec": "png"}), sound_dataset, out)
    return out


@pytest.fixture
def dataset(sound_dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the sound dataset to break."""
    return copy_dataset(sound_dataset, tmp_path / "ds")


@pytest.fixture
def records(sound_records: Path, tmp_path: Path) -> Path:
    """A private copy of the sound records to break."""
    return copy_dataset(sound_records, tmp_path / "rec")
