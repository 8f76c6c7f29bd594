"""Damaged stores and shards are errors naming what is damaged, never zeros or silently wrong samples.

Real damage on real outputs: the shard file of an episode's rgb array deleted, one frame's chunk inside it overwritten
or left out of its index, one byte of a records shard flipped; every command that reads them runs as a CLI
subprocess.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

DYNAREND = [sys.executable, "-m", "dynarend_cli"]
TINY_TRAIN = """\
format: dynarend.train
format_version: 1
preset: tiny
model: {coarse_samples: 16, fine_depth_samples: 8, fine_uniform_samples: 8}
train: {steps: 1, batch_size: 2, lr: 0.001, warmup_steps: 1, log_every: 1, eval_samples: 1, checkpoint_every: 1,
        rays_per_view: 16, device: cpu}
"""


def _run(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DYNAREND, *map(str, args)], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "CI": "1"})


def _one_error_line(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, r.stderr
    return errors[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """A keyframed dataset (one 64x48 camera, 11 frames) and one of its keyframes other than frame 0 (read-only)."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    tmp = tmp_path_factory.mktemp("verified")
    cfg = SynthConfig(seed=4, duration_s=2.0, width=64, height=48, camera_rate_hz=5.0, robot_rate_hz=20.0,
                      num_cameras=1)
    rec = synthesize([cfg], tmp / "rec", "ros1").episodes[0].recording
    run_ingest(IngestConfig(), [rec], tmp / "ds")
    run_keyframes(KeyframeConfig(), tmp / "ds")
    (ep,) = (tmp / "ds" / "episodes").iterdir()
    keyframes = json.loads((ep / "keyframes.json").read_text())["keyframes"]
    assert len(keyframes) >= 2 and keyframes[-1] > 0
    return tmp / "ds", int(keyframes[-1])


SHARD_KEY = "c/0/0/0/0"  # every frame of the episode's rgb array is in this one shard


def _shard(ds: Path) -> tuple[Path, int]:
    """The rgb shard file of the dataset's episode and its number of frames (one chunk each)."""
    (ep,) = (ds / "episodes").iterdir()
    return ep / "episode.zarr" / "rgb" / "front" / SHARD_KEY, json.loads((ep / "episode.json").read_text())[
        "frame_count"]


def _index(raw: bytes, n: int) -> np.ndarray:
    """The (n, 2) (offset, nbytes) index at the end of a shard (Zarr's sharding layout: then 4 bytes of crc32c)."""
    return np.frombuffer(raw[-(16 * n + 4):-4], dtype="<u8").reshape(n, 2).copy()


def _damaged_copy(dataset: tuple[Path, int], tmp: Path, how: str) -> Path:
    import google_crc32c

    src, k = dataset
    ds = tmp / "ds"
    shutil.copytree(src, ds)
    shard, n = _shard(ds)
    assert shard.is_file()
    raw = bytearray(shard.read_bytes())
    off, nbytes = (int(v) for v in _index(bytes(raw), n)[k])
    if how == "missing":  # the shard file is gone
        shard.unlink()
    elif how == "garbage":  # frame k's chunk overwritten inside the shard: bytes that are not a zstd frame
        raw[off:off + nbytes] = (bytes(range(256)) * (nbytes // 256 + 1))[:nbytes]
        shard.write_bytes(bytes(raw))
    elif how == "resigned":  # written wrong: not a zstd frame, but with its own right crc32c (the checksum passes)
        payload = (bytes(range(256)) * (nbytes // 256 + 1))[:nbytes - 4]
        raw[off:off + nbytes] = payload + np.uint32(google_crc32c.value(payload)).tobytes()
        shard.write_bytes(bytes(raw))
    else:  # "absent": the shard's index (re-signed, so whole) lists no chunk for frame k
        index = _index(bytes(raw), n)
        index[k] = 2**64 - 1
        packed = index.tobytes()
        raw[-(16 * n + 4):] = packed + np.uint32(google_crc32c.value(packed)).tobytes()
        shard.write_bytes(bytes(raw))
    return ds


COMMANDS = {
    "keyframe": lambda ds, tmp: ("keyframe", ds, "--overwrite"),
    "augment": lambda ds, tmp: ("augment", ds, "--trajectories", "1", "--frames", "3", "--resolution", "24"),
    "records": lambda ds, tmp: ("records", ds, "--out", tmp / "records", "--resolution", "24"),
    "export-colmap": lambda ds, tmp: ("export", ds, "--to", "colmap", "--out", tmp / "colmap"),
    "export-ply": lambda ds, tmp: ("export", ds, "--to", "ply", "--out", tmp / "ply"),
}


CASES = [(c, "missing") for c in sorted(COMMANDS)] + [("records", "garbage"), ("export-colmap", "garbage"),
                                                      ("augment", "absent"), ("records", "resigned")]


@pytest.mark.parametrize(("command", "how"), CASES)
def test_a_missing_or_undecodable_rgb_chunk_is_an_error_naming_the_array_and_the_frame(
    tmp_path: Path, dataset: tuple[Path, int], command: str, how: str
) -> None:
    k = dataset[1]
    ds = _damaged_copy(dataset, tmp_path, how)
    line = _one_error_line(_run(*COMMANDS[command](ds, tmp_path)))
    n = _shard(dataset[0])[1]
    damage = {"missing": f"frames 0-{n - 1}: shard {SHARD_KEY} is missing",
              "garbage": f"frame {k}: cannot be decoded: its chunk in shard {SHARD_KEY} fails its crc32c",
              "absent": f"frame {k}: its chunk in shard {SHARD_KEY} is missing",
              "resigned": f"frame {k}: cannot be decoded: zstd: "}[how]
    assert f"array 'rgb/front', {damage}" in line, line
    assert not (tmp_path / "records" / "index.json").exists()  # nothing that looks complete was written


def test_zarr_alone_reads_a_missing_chunk_as_a_black_frame_the_reader_refuses_it(
    tmp_path: Path, dataset: tuple[Path, int]
) -> None:
    import zarr

    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.errors import FormatError

    k = dataset[1]
    for how, damage in (("absent", rf"frame {k}: its chunk in shard {SHARD_KEY} is missing"),
                        ("missing", rf"frames 0-\d+: shard {SHARD_KEY} is missing")):
        ds = _damaged_copy(dataset, tmp_path / how, how)
        (ep,) = (ds / "episodes").iterdir()
        raw = zarr.open_group(str(ep / "episode.zarr"), mode="r")["rgb/front"]
        intact = EpisodeReader(dataset[0] / "episodes" / ep.name).rgb("front", k)
        assert intact.mean() > 10 and np.count_nonzero(np.asarray(raw[k])) == 0  # the hazard: a black frame
        reader = EpisodeReader(ep)
        if how == "absent":
            assert reader.rgb("front", k - 1).shape == (48, 64, 3)  # the frames that are there still read
        with pytest.raises(FormatError, match=rf"array 'rgb/front', {damage}"):
            reader.rgb("front", slice(0, k + 1))
        with pytest.raises(FormatError, match=rf"array 'rgb/front', {damage}"):
            reader.verify_chunks()


@pytest.fixture(scope="module")
def records(dataset: tuple[Path, int], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Records of the intact dataset (24x24 target views; read-only)."""
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    out = tmp_path_factory.mktemp("verified_records") / "records"
    build_records(RecordsConfig(resolution=24), dataset[0], out)
    return out


def test_train_refuses_a_shard_with_a_flipped_byte_and_trains_with_no_verify(tmp_path: Path, records: Path) -> None:
    from dynarend_data.records.reader import scan_shard

    bad = tmp_path / "records"
    shutil.copytree(records, bad)
    shard = bad / "shard-000000.tar"
    # a raw .npy member (images are PNG, whose own CRC would catch the flip): still a readable sample, not the one
    # built
    member = next(m for ref in scan_shard(shard) for m in ref.members if m.suffix.endswith("points.npy"))
    raw = bytearray(shard.read_bytes())
    raw[member.offset + member.size - 3] ^= 0x01  # the low bits of one coordinate
    shard.write_bytes(bytes(raw))
    (tmp_path / "tiny.yaml").write_text(TINY_TRAIN)
    refused = _run("train", bad, "--config", tmp_path / "tiny.yaml", "--out", tmp_path / "run")
    line = _one_error_line(refused)
    assert str(shard) in line and "sha256" in line and "damaged" in line, line
    assert not any((tmp_path / "run").glob("checkpoints/step_*"))  # refused before any step
    trained = _run("train", bad, "--config", tmp_path / "tiny.yaml", "--out", tmp_path / "run2", "--no-verify")
    assert trained.returncode == 0, trained.stderr
    assert "shard checksums not verified (--no-verify)" in trained.stdout + trained.stderr
    assert any((tmp_path / "run2").glob("checkpoints/step_*/state.json"))
