"""Merging per-recording records into one index: deterministic, idempotent, refuses mixed configs."""

from __future__ import annotations

import json
import os

import pytest
from pipeline_util import tree_bytes

from dynarend_data.errors import RecordsError
from dynarend_data.formats import RecordsIndex
from dynarend_data.records.merge import merge_records


def test_merge_records_renumbers_links_and_is_idempotent(job_dir, reference, tmp_path):
    work = job_dir / "out" / "work"
    parts = sorted(p / "records" for p in work.iterdir() if (p / "records" / "index.json").is_file())
    assert len(parts) == 4
    out = tmp_path / "merged"
    rep = merge_records(parts, out, dataset_hash="d" * 64)
    assert [s.name for s in rep.index.shards] == [f"shard-{i:06d}.tar" for i in range(rep.shards)]
    first = RecordsIndex.load(parts[0] / "index.json").shards[0]
    assert os.path.samefile(out / "shard-000000.tar", parts[0] / first.name) or \
        (out / "shard-000000.tar").read_bytes() == (parts[0] / first.name).read_bytes()
    cfg = json.loads((out / "records_config.json").read_text())
    assert cfg["dataset_hash"] == "d" * 64 and cfg["config_hash"] == rep.index.config_hash
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    again = merge_records(parts, out, dataset_hash="d" * 64)
    assert again.resumed_shards == rep.shards and {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    with pytest.raises(RecordsError, match="complete records of another merge exist"):
        merge_records(parts[:2], out, dataset_hash="d" * 64)
    fewer = merge_records(parts[:2], out, dataset_hash="d" * 64, overwrite=True)
    assert sorted(p.name for p in out.glob("shard-*.tar")) == [s.name for s in fewer.index.shards]
    # a merge of the same parts equals the job's merged records except for the dataset hash it is given
    job_hash = RecordsIndex.load(job_dir / "out" / "records" / "index.json").dataset_hash
    merge_records(parts, out, dataset_hash=job_hash, overwrite=True)
    assert tree_bytes(out) == tree_bytes(job_dir / "out" / "records")


def test_merge_refuses_parts_of_different_configs_and_incomplete_parts(job_dir, reference, tmp_path):
    work = job_dir / "out" / "work"
    parts = sorted(p / "records" for p in work.iterdir() if (p / "records" / "index.json").is_file())[:2]
    odd = tmp_path / "odd"
    odd.mkdir()
    idx = RecordsIndex.load(parts[1] / "index.json")
    for s in idx.shards:
        (odd / s.name).write_bytes((parts[1] / s.name).read_bytes())
    idx.model_copy(update={"config_hash": "0" * 64}).save(odd / "index.json")
    with pytest.raises(RecordsError, match="different configs"):
        merge_records([parts[0], odd], tmp_path / "m", dataset_hash="x")
    with pytest.raises(RecordsError, match="not complete records"):
        merge_records([parts[0], tmp_path / "nothing"], tmp_path / "m", dataset_hash="x")
    (odd / idx.shards[0].name).write_bytes(b"short")
    idx.save(odd / "index.json")
    with pytest.raises(RecordsError, match="missing or not"):
        merge_records([parts[0], odd], tmp_path / "m2", dataset_hash="x")
