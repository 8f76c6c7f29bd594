"""validate on records: sound records pass; damaged shards, index counts and samples are found and named."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
from validate_helpers import cli, edit_json, rewrite_shard, tree_digest

from dynarend_data.validate.config import ValidateConfig
from dynarend_data.validate.run import validate


def errors_of(report, check=None):
    return [f"{f.path}: {f.message}" for f in report.errors if check is None or f.check == check]


def shards(records):
    return json.loads((records / "index.json").read_text())["shards"]


def npy(arr) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def test_sound_records_pass(sound_records):
    before = tree_digest(sound_records)
    report = validate(sound_records)
    assert report.ok and report.counts["warning"] == 0, report.to_text()
    assert report.kind == "records" and cli(str(sound_records)) == 0
    index = json.loads((sound_records / "index.json").read_text())
    assert len(index["shards"]) >= 3  # the damage tests need several
    assert report.summary["shards"] == len(index["shards"])
    assert report.summary["samples"] == report.summary["samples_decoded"] == index["total_samples"] == 21
    assert 0.5 < report.summary["mask_coverage"]["median"] <= 1.0
    assert report.summary["keyframes_per_episode"]["max"] >= 2
    assert tree_digest(sound_records) == before


def test_flipped_byte_names_the_shard(records):
    name = shards(records)[1]["name"]
    path = records / name
    data = bytearray(path.read_bytes())
    data[len(data) // 3] ^= 0x01
    path.write_bytes(bytes(data))
    report = validate(records)
    assert not report.ok and cli(str(records)) == 1
    errors = errors_of(report, "shards")
    assert any(e.startswith(name) and f"shard {name}: sha256" in e and "modified or corrupted" in e for e in errors)
    assert all(name in e for e in errors_of(report))  # the other shards are fine


def test_truncated_shard_names_the_shard(records):
    entry = shards(records)[0]
    path = records / entry["name"]
    path.write_bytes(path.read_bytes()[: entry["bytes"] // 2 + 100])
    report = validate(records)
    assert not report.ok
    errors = errors_of(report, "shards")
    assert any(f"expected {entry['bytes']} bytes (index.json), found {entry['bytes'] // 2 + 100} (truncated)" in e
               for e in errors), errors
    assert any("sha256" in e for e in errors) and all(entry["name"] in e for e in errors)
    assert any(f"expected {entry['samples']} samples (index.json)" in e for e in errors)


def test_deleted_shard_names_the_shard(records):
    name = shards(records)[2]["name"]
    (records / name).unlink()
    report = validate(records)
    assert not report.ok
    assert errors_of(report) == [f"{name}: shard {name} listed in index.json is missing"]


def test_edited_index_count_names_shard_and_counts(records):
    entry = shards(records)[1]

    def edit(index):
        index["shards"][1]["samples"] += 1
        index["total_samples"] += 1

    edit_json(records / "index.json", edit)
    report = validate(records)
    assert not report.ok and cli(str(records)) == 1
    assert errors_of(report) == [
        f"{entry['name']}: shard {entry['name']}: expected {entry['samples'] + 1} samples (index.json), found "
        f"{entry['samples']}"
    ]


def test_total_samples_disagreeing_with_shards(records):
    edit_json(records / "index.json", lambda d: d.update(total_samples=d["total_samples"] + 5))
    errors = errors_of(validate(records), "shards")
    assert len(errors) == 1 and "total_samples is 26" in errors[0] and "add up to 21" in errors[0]


def test_missing_index_and_unlisted_shard(records):
    edit_json(records / "index.json", lambda d: (d["shards"].pop(), d.update(total_samples=sum(
        s["samples"] for s in d["shards"]))))
    report = validate(records)
    assert report.ok and any("not listed in index.json" in w.message for w in report.warnings)
    (records / "index.json").unlink()
    report = validate(records)
    assert report.kind == "records" and not report.ok
    assert any("index.json" in e and "no such file" in e for e in errors_of(report, "files"))


def _edit_member(suffix, change):
    """An edit of the first sample of a shard: replace member ``suffix`` by ``change(old bytes)``."""

    def edit(members):
        first = members[0][0].split(".", 1)[0]
        return [(n, change(d) if n == f"{first}.{suffix}" else d) for n, d in members]

    return edit


@pytest.mark.parametrize(
    ("suffix", "change", "expected"),
    [
        ("t.mask.npy", lambda d: npy(np.full_like(np.load(io.BytesIO(d)), 7)), "expected a binary mask (0 / 1)"),
        ("t.depth.npy", lambda d: npy(np.full_like(np.load(io.BytesIO(d)), 20000)), "expected depth in 0..10 m"),
        ("points.npy", lambda d: npy(np.full_like(np.load(io.BytesIO(d)), np.nan)), "NaN or infinite values"),
        ("action.quaternion.npy", lambda d: npy(np.load(io.BytesIO(d)) * 2), "expected a unit quaternion"),
        ("t.rgb.npy", lambda d: npy(np.load(io.BytesIO(d))[..., :2].copy()), "t.rgb: expected shape"),
        ("t.rgb.npy", lambda d: b"not an npy", "does not decode with np.load(allow_pickle=False)"),
        ("meta.json", lambda d: b"{not json", "not valid UTF-8 JSON"),
    ],
    ids=["mask", "depth", "nan", "quaternion", "shape", "undecodable", "json"],
)
def test_bad_sample_values_are_named(records, suffix, change, expected):
    _assert_named_in_first_shard(records, suffix, change, expected)


def _assert_named_in_first_shard(records, suffix, change, expected):
    """Edit member ``suffix`` of the first shard's first sample: validate fails, each error names that shard."""
    name = shards(records)[0]["name"]
    rewrite_shard(records, name, _edit_member(suffix, change))
    report = validate(records)
    assert not report.ok
    errors = errors_of(report)
    assert errors and all(e.startswith(name) for e in errors), errors
    assert any(expected in e for e in errors), errors


def test_pickled_object_array_is_refused(records):
    buf = io.BytesIO()
    np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    name = shards(records)[0]["name"]
    rewrite_shard(records, name, _edit_member("colors.npy", lambda d: buf.getvalue()))
    errors = errors_of(validate(records), "samples")
    assert any("colors.npy: does not decode with np.load(allow_pickle=False)" in e for e in errors)


def test_missing_member_and_unsafe_names(records):
    name = shards(records)[0]["name"]

    def edit(members):
        first = members[0][0].split(".", 1)[0]
        kept = [(n, d) for n, d in members if n != f"{first}.k.rgb.npy"]
        return [*kept, ("../escape.npy", npy(np.zeros(3))), ("/abs/path.npy", npy(np.zeros(3)))]

    rewrite_shard(records, name, edit)
    report = validate(records)
    members = errors_of(report, "members")
    assert any("'../escape.npy': unsafe name" in e for e in members)
    assert any("'/abs/path.npy': unsafe name (an absolute path)" in e for e in members)
    assert any("k.rgb: missing" in e for e in errors_of(report, "samples"))


def test_non_contiguous_and_duplicate_samples(records):
    a, b = shards(records)[0]["name"], shards(records)[1]["name"]

    def swap_last(members):  # move the first member to the end: its sample is split in two
        return [*members[1:], members[0]]

    rewrite_shard(records, a, swap_last)
    errors = errors_of(validate(records), "members")
    assert any(e.startswith(a) and "members not contiguous" in e for e in errors)
    # the same sample in two shards
    import tarfile

    with tarfile.open(records / b) as tar:
        first = tar.getmembers()[0].name.split(".", 1)[0]
        dup = [(m.name, tar.extractfile(m).read()) for m in tar.getmembers() if m.name.startswith(first + ".")]
    rewrite_shard(records, a, lambda members: members + dup)
    errors = errors_of(validate(records), "samples")
    assert any(f"sample {first!r} also in" in e for e in errors)


def test_sample_limit_still_checks_every_shard(records):
    name = shards(records)[-1]["name"]
    (records / name).write_bytes(b"\0" * 1024)
    report = validate(records, config=ValidateConfig(max_samples_per_shard=1))
    assert report.summary["samples_decoded"] <= len(shards(records))
    assert any(name in e and "sha256" in e for e in errors_of(report, "shards"))


def _png(arr: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", arr)
    assert ok
    return buf.tobytes()


@pytest.mark.parametrize(
    ("suffix", "change", "expected"),
    [
        ("t.mask.png", lambda d: _png(np.full((64, 32), 7, np.uint8)), "expected a binary mask (0 / 1)"),
        ("t.rgb.png", lambda d: b"not a png", "t.rgb.png"),
        ("t.depth.png16", lambda d: _png(np.full((64, 32), 60000, np.uint16)), "expected depth in 0..10 m"),
    ],
    ids=["mask", "undecodable", "depth"],
)
def test_bad_png_members_are_named(sound_png_records, tmp_path, suffix, change, expected):
    import shutil

    records = Path(shutil.copytree(sound_png_records, tmp_path / "rec"))
    _assert_named_in_first_shard(records, suffix, change, expected)


def test_sound_png_records_pass(sound_png_records):
    assert validate(sound_png_records).ok
