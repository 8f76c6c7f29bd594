"""Shard cutting, deterministic tar headers, and the shard writer on its own."""

from __future__ import annotations

import hashlib
import tarfile

import numpy as np
import pytest

from dynarend_data.formats.records import RecordsIndex
from dynarend_data.records.build import build_records
from dynarend_data.records.config import RecordsConfig
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.records.shards import ShardWriter, encode_sample


def test_shards_are_cut_under_the_size(built_records):
    cfg, out, _ = built_records
    index = RecordsIndex.load(out / "index.json")
    sizes = [s.bytes for s in index.shards]
    assert len(sizes) >= 3 and all(b <= cfg.shard_size for b in sizes)
    assert all(s.samples >= 2 for s in index.shards[:-1])  # several samples per shard, cut before overflowing
    assert sum(s.samples for s in index.shards) == 25


def test_a_sample_larger_than_the_limit_gets_a_shard_of_its_own(records_dataset, base_config, tmp_path):
    cfg = RecordsConfig(**{**base_config, "shard_size": 50_000})
    index = build_records(cfg, records_dataset, tmp_path / "rec").index
    assert len(index.shards) == 25 and all(s.samples == 1 and s.bytes > 50_000 for s in index.shards)
    keys = [s["__key__"] for s in RecordsDataset(tmp_path / "rec", decode="numpy", fields=())]
    assert keys == sorted(keys) and len(keys) == 25


def test_tar_headers_carry_nothing_of_the_machine(built_records):
    _, out, _ = built_records
    with tarfile.open(out / "shard-000000.tar") as tf:
        members = tf.getmembers()
    assert members and all(m.mtime == 0 and m.uid == 0 and m.gid == 0 and m.uname == "" and m.gname == ""
                           and m.mode == 0o644 and m.isreg() for m in members)
    assert all(m.name == m.name.lower() or "__" in m.name.split(".")[0] for m in members)
    assert all(m.name.split(".", 1)[1] == m.name.split(".", 1)[1].lower() for m in members)


def test_shard_writer_sizes_and_hashes(tmp_path):
    rng = np.random.default_rng(0)
    written = []
    with ShardWriter(tmp_path, 30_000, on_shard=lambda e, end: written.append((e, end))) as w:
        for i in range(10):
            arr = rng.integers(0, 255, (rng.integers(1, 9000),), dtype=np.uint8)
            w.add(encode_sample(f"s__{i:06d}", {"meta": {"i": i}, "x": arr}), i)
    assert [e.name for e, _ in written] == [f"shard-{i:06d}.tar" for i in range(len(written))]
    assert sum(e.samples for e, _ in written) == 10 and written[-1][1] == 10
    for e, _ in written:
        data = (tmp_path / e.name).read_bytes()
        assert len(data) == e.bytes <= 30_000 and len(data) % 10240 == 0
        assert hashlib.sha256(data).hexdigest() == e.sha256
        with tarfile.open(tmp_path / e.name) as tf:  # the standard library reads it
            assert len(tf.getmembers()) == 2 * e.samples
    assert not list(tmp_path.glob(".*.tmp"))


def test_shard_writer_context_aborts_on_an_exception(tmp_path):
    """Leaving the block by an exception keeps the finished shards and removes the half-written one."""
    written = []
    with pytest.raises(KeyError), ShardWriter(tmp_path, 25_000, on_shard=lambda e, end: written.append(e)) as w:
        for i in range(5):
            w.add(encode_sample(f"s__{i:06d}", {"x": np.zeros(5000, np.uint8)}), i)
        assert len(list(tmp_path.glob(".*.tmp"))) == 1
        raise KeyError("boom")
    # 5.6 kB per sample: 3 fit a 25 kB shard (20480 bytes closed); samples 3 and 4 were in the aborted one
    assert [(e.name, e.samples, e.bytes) for e in written] == [("shard-000000.tar", 3, 20480)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shard-000000.tar"]


def test_object_arrays_are_never_written(tmp_path):
    from dynarend_data.errors import RecordsError

    with pytest.raises(RecordsError, match="numeric array"):
        encode_sample("s__000000", {"x": np.array([{"a": 1}], dtype=object)})
