"""The records bytes are pinned: the same dataset and config give these exact shards (sha256 per shard).

The hashes below were recorded before ``records/writer.py`` was split into ``samples``, ``shards``, ``build`` and
``merge`` (issue 18) and pin the bytes across that refactor and the build-speed work after it (issue 19): a change
here means the records of the same inputs changed, which needs a reason in the commit (and a layout version bump
when readers see a difference).

Recorded 2026-12-19 at commit bb20cf0; the bytes were found deterministic then: two separate processes (each
building the synthetic dataset anew) and ``workers`` 1 and 2 gave the same hashes. PNG and JPEG members are
encoded by OpenCV, so their bytes also pin the OpenCV build (its zlib / libpng / libjpeg): an OpenCV upgrade may
change the ``png`` and ``jpeg`` rows without any change of ours (the ``npy`` rows do not depend on it).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from dynarend_data.formats.records import RecordsIndex
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig

#: config name -> (extra config, sha256 of shard-000000.tar, shard-000001.tar, ...)
PINNED: dict[str, tuple[dict, list[str]]] = {
    "png": ({}, [
        "1f202055b86c192b7f775cabb0d5d082a6d25e3c8a42a4db9fdbd7f5eea9c4a4",
        "da04e4b6a67b5976d02d798b8ded904e3d2a358fc7d87ac2834303ab7c45e35a",
        "3d4a0336cabd1eb75e252327c931581ce4fc826b811d3336645daf981c8c6861",
        "56d9c2319857ef5d0ec03f31d39729c257eb659f437c7b97ee22a89ac15a6211",
        "285bdc65598edd8c46b13d814f34315750481661e11f0a8b48c5614a22c0119f",
    ]),
    "npy": ({"rgb_codec": "npy", "depth_codec": "npy"}, [
        "1ba66522afe7a591bd757baf9cfe7961ca00bd606d0e7d9a81671f93ab27643e",
        "9f41cae917c82a4d80118bea8628a42b6ce0ef48818ada65f77d7e6263435ffa",
        "6898a1669e1506dc8decc0f5beb9c7e90863691bd148d22e09be661f6e467647",
        "64d9922f0064e46dd14ae9d9b89e708390542f8406ea799dcd3e1b72118ffd90",
        "605bccc82f44b58d9709ea6df24a328424a7e7ffad370d0488421702fca3b0fe",
        "d3285d10be1fe574b38074130654de73231d292c3151f756e8d38345f2d413ff",
        "6d0693eacce61b473c4c578186ff23fd9f3ee3be1f9f41959300e068d967a485",
        "8d2a83bc7988a6de75a4b90abe027559ff5d3a82b74eef31be5cdd50d3e1c564",
    ]),
    "jpeg": ({"rgb_codec": "jpeg", "quality": 90}, [
        "44ff2041129931add0d672c8ac99e04bd5032783f0f1b7440a6d6cff6708f74a",
        "85916de9380a6434f8d39fba04fde57b5f4a4937d80a09ae582c8cc5065f386b",
        "81ee44bf693a98253797f0ae778e6b07941a45d763839bc86b082548ce8cdaec",
        "f433caee100a68665b6841de4f81b660db9fa940701544a5e66d1a03dc24b597",
    ]),
    "float16_every": ({"rgb_codec": "npy", "depth_encoding": "float16", "frames": "every:6",
                       "points_dtype": "float32", "max_points": 500}, [
        "f95d505ccb8187420d25515dd4236caa634b387098333dd76a2b2c15a1e7fc18",
        "492bcab4d7d0f8af1058546967c667cb9c857821c1c70211c6376e12aef78ddf",
    ]),
}


@pytest.mark.parametrize("name", sorted(PINNED))
def test_records_bytes_stable(name: str, records_dataset: Path, base_config: dict, tmp_path: Path) -> None:
    """Every shard's sha256 equals the pinned one (and the shard count, and workers 1 == workers 2)."""
    extra, pinned = PINNED[name]
    cfg = RecordsConfig(**{**base_config, **extra})
    hashes = {}
    for workers in (1, 2):
        out = tmp_path / f"rec{workers}"
        build_records(cfg, records_dataset, out, workers=workers)
        hashes[workers] = [e.sha256 for e in RecordsIndex.load(out / RecordsIndex.FILENAME).shards]
    assert hashes[1] == hashes[2]
    assert hashes[1] == pinned
