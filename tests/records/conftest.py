"""Fixtures of the records tests: a small synthetic dataset with keyframes and a fake augment folder."""

from __future__ import annotations

import hashlib
import io
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from fixtures.datasets import copy_dataset

from dynarend_data.formats.augment import AugmentTrajectory, GeneratedOutput
from dynarend_data.formats.common import CameraCalibration
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.formats.records import RecordsIndex, ShardEntry

AUG_SIZE = (40, 30)  # width, height of the fake augment views (not square: exercises resize + crop)
AUG_POSES = 5  # poses per fake trajectory (pose 0 = the base camera's)


def make_augment(dataset: Path, episode: str, keyframe: int, *, trajectories: int = 2, seed: int = 0) -> None:
    """A fake augment folder (docs/augment_layout.md) for one keyframe: trajectory 0 with a generator and a depth
    estimator, the others warp only."""
    rng = np.random.default_rng(seed + keyframe)
    w, h = AUG_SIZE
    K = [[30.0, 0.0, (w - 1) / 2], [0.0, 30.0, (h - 1) / 2], [0.0, 0.0, 1.0]]
    for tr in range(trajectories):
        folder = dataset / "augment" / episode / f"{keyframe:06d}" / f"{tr:02d}"
        outputs = []
        dirs = {"warp/rgb": 3, "warp/depth": 0, "warp/mask": 1}
        if tr == 0:
            dirs |= {"generated/fakegen/rgb": 3, "depth/fakedepth": 0}
            outputs = [GeneratedOutput(plugin="fakegen", config_hash="0" * 64, folder="generated/fakegen"),
                       GeneratedOutput(plugin="fakedepth", config_hash="1" * 64, folder="depth/fakedepth")]
        for d, kind in dirs.items():
            (folder / d).mkdir(parents=True, exist_ok=True)
            for i in range(AUG_POSES):
                if kind == 3:
                    img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
                elif kind == 0:
                    img = rng.integers(500, 1500, (h, w), dtype=np.uint16)
                    img[rng.random((h, w)) < 0.2] = 0
                else:
                    img = np.where(rng.random((h, w)) < 0.7, 255, 0).astype(np.uint8)
                cv2.imwrite(str(folder / d / f"{i:02d}.png"), img)
        poses = []
        for i in range(AUG_POSES):
            T = np.eye(4)
            a = 0.1 * i
            T[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
            T[:3, 3] = [0.1 * i, 0.2, 1.5 + tr]
            poses.append(T.tolist())
        AugmentTrajectory(
            episode=episode, keyframe=keyframe, trajectory=tr, seed=seed, base_camera="front",
            orbit_center=(0.2, 0.0, 0.8), radius_m=1.0, offset_azimuth_deg=10.0, offset_elevation_deg=5.0,
            calibration=CameraCalibration(width=w, height=h, K=K), poses=poses, outputs=outputs,
        ).save(folder / AugmentTrajectory.FILENAME)


@pytest.fixture(scope="session")
def records_dataset(small_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The session's small dataset (25 frames; front, left_shoulder, wrist; keyframes) with a fake augment folder
    for every keyframe but the last. Read-only: copy it before changing it."""
    dataset = copy_dataset(small_dataset, tmp_path_factory.mktemp("records_ds") / "ds")
    ep_dir = next((dataset / "episodes").iterdir())
    kf = KeyframesManifest.load(ep_dir / KeyframesManifest.FILENAME)
    for k in kf.keyframes[:-1]:
        make_augment(dataset, ep_dir.name, k)
    return dataset


#: The records config most tests read: downscaled and cropped views (64x48 -> 40x40), a point cap below the fused
#: count, 3 generated views, shards of ~3 samples.
BASE_CONFIG = dict(resolution=40, max_points=2000, generated_views=3, shard_size=400_000)


@pytest.fixture(scope="session")
def base_config() -> dict:
    """Keyword arguments of the shared records config."""
    return dict(BASE_CONFIG)


@pytest.fixture(scope="session")
def built_records(records_dataset: Path, tmp_path_factory: pytest.TempPathFactory):
    """Records built once from :func:`records_dataset` with :data:`BASE_CONFIG`: ``(cfg, out, report)``."""
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    cfg = RecordsConfig(**BASE_CONFIG)
    out = tmp_path_factory.mktemp("records") / "rec"
    report = build_records(cfg, records_dataset, out)
    return cfg, out, report


def _tar_records(root: Path, members: list[tuple[str, bytes]], *, kind: bytes = tarfile.REGTYPE) -> Path:
    """A records folder of one shard holding ``members`` in order, named as given, and an ``index.json`` for it."""
    root.mkdir()
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.PAX_FORMAT) as tf:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.type = kind
            if kind == tarfile.SYMTYPE:
                info.linkname = "/etc/passwd"
            else:
                info.size = len(data)
            tf.addfile(info, io.BytesIO(data) if kind == tarfile.REGTYPE else None)
    data = buf.getvalue()
    (root / "shard-000000.tar").write_bytes(data)
    RecordsIndex(dataset_hash="x", config_hash="y", total_samples=1, bytes_per_sample=len(data),
                 shards=[ShardEntry(name="shard-000000.tar", samples=1, bytes=len(data),
                                    sha256=hashlib.sha256(data).hexdigest())]).save(root / "index.json")
    return root


@pytest.fixture
def tar_records():
    """Factory ``(root, [(name, bytes), ...], kind=tarfile.REGTYPE) -> root``: one hand-made shard, any names."""
    return _tar_records
