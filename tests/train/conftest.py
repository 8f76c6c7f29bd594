"""Records built by the pipeline on one small synthetic episode (synth -> ingest -> keyframe -> augment -> records)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def train_records(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """~49 samples of a 6 s, 2 fixed + wrist camera episode at 128x96 (8 Hz), 32x32 target views, 2 warped views
    of each next keyframe, 8192 points per sample (64x48 cameras give only ~4100 points in the workspace; 2000
    points capped the per-voxel colour oracle at 25 dB, 8192 at 128x96 give 26.8 dB: docs/trainer.md). Read-only."""
    from dynarend_data.augment.stage import AugmentConfig, run_augment
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("train_records")
    cfg = SynthConfig(seed=3, duration_s=6.0, width=128, height=96, camera_rate_hz=8.0, robot_rate_hz=40.0,
                      num_cameras=2, wrist_camera=True)
    rec = synthesize([cfg], tmp / "rec", "mcap").episodes[0]
    run_ingest(IngestConfig(), [rec.recording], tmp / "ds")
    run_keyframes(KeyframeConfig(), tmp / "ds")
    run_augment(AugmentConfig(trajectories=1, frames=3, resolution=32), tmp / "ds")
    build_records(RecordsConfig(resolution=32, max_points=8192, generated_views=2), tmp / "ds", tmp / "records")
    shutil.rmtree(tmp / "rec")
    return tmp / "records"


def _tiny_job(**train: object) -> object:
    """A tiny-preset job with few samples per ray (fast tests); ``train`` overrides TrainConfig fields."""
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.config import TrainConfig

    base = dict(steps=4, batch_size=2, lr=1e-3, warmup_steps=2, log_every=1, eval_samples=2, checkpoint_every=2,
                rays_per_view=16, device="cpu")
    return TrainJob(preset="tiny", model=dict(coarse_samples=16, fine_depth_samples=8, fine_uniform_samples=8),
                    train=TrainConfig(**{**base, **train}))


@pytest.fixture(scope="session")
def tiny_job():
    """Factory of tiny-preset jobs (see :func:`_tiny_job`)."""
    return _tiny_job
