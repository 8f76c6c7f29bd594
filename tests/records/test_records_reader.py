"""The reader: shuffling, worker/rank splitting, resuming, and refusing unsafe members."""

from __future__ import annotations

import io
import pickle
import tarfile
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch

from dynarend_data.errors import RecordsError
from dynarend_data.formats.records import RecordsIndex
from dynarend_data.records.reader import RecordsDataset, decode_member, scan_shard


def _keys(ds) -> list[str]:
    return [s["__key__"] for s in ds]


@pytest.fixture(scope="module")
def unshuffled(built_records) -> list[str]:
    return _keys(RecordsDataset(built_records[1], decode="numpy", fields=()))


def test_shuffle_changes_the_order_not_the_samples(built_records, unshuffled):
    out = built_records[1]
    a = _keys(RecordsDataset(out, shuffle=True, seed=1, block_size=4, fields=()))
    b = _keys(RecordsDataset(out, shuffle=True, seed=1, block_size=4, fields=()))
    ds = RecordsDataset(out, shuffle=True, seed=1, block_size=4, fields=())
    ds.set_epoch(1)
    c = _keys(ds)
    assert a == b  # a fixed function of (seed, epoch)
    assert a != unshuffled and c != a
    assert Counter(a) == Counter(unshuffled) == Counter(c) and len(set(a)) == 25
    # across shards: the first 4 shuffled samples do not all come from the first shard
    shard_of = {k: s["__shard__"] for k, s in zip(unshuffled, RecordsDataset(out, decode="numpy", fields=()))}
    first = {shard_of[k] for k in a[:8]}
    assert first != {"shard-000000.tar"}


def _dataloader_keys(out: Path, rank: int, world: int, **kw) -> list[str]:
    ds = RecordsDataset(out, rank=rank, world_size=world, fields=(), **kw)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    return [s["__key__"] for s in loader]


@pytest.mark.parametrize("shuffle", [False, True])
def test_workers_and_ranks_partition_the_samples(built_records, unshuffled, shuffle):
    out = built_records[1]
    per_rank = [_dataloader_keys(out, r, 2, shuffle=shuffle, seed=3, block_size=4) for r in range(2)]
    got = per_rank[0] + per_rank[1]
    assert len(got) == len(set(got)) == 25 and set(got) == set(unshuffled)  # no duplicates, no gaps
    assert [len(k) for k in per_rank] == [13, 12]
    assert len(RecordsDataset(out, rank=0, world_size=2)) == 13 and len(RecordsDataset(out, rank=1, world_size=2)) == 12
    order = [k for k in RecordsDataset(out, shuffle=shuffle, seed=3, block_size=4, fields=())]
    order_keys = [s["__key__"] for s in order]
    assert set(per_rank[0]) == set(order_keys[0::2])  # a rank's samples do not depend on its workers


@pytest.mark.parametrize("n", [0, 1, 7, 24, 25])
def test_skip_resumes_after_n_samples(built_records, unshuffled, n):
    out = built_records[1]
    assert _keys(RecordsDataset(out, skip=n, fields=())) == unshuffled[n:]
    shuffled = _keys(RecordsDataset(out, shuffle=True, seed=5, block_size=4, fields=()))
    assert _keys(RecordsDataset(out, shuffle=True, seed=5, block_size=4, skip=n, fields=())) == shuffled[n:]


def test_skip_after_equal_consumption_by_ranks_and_workers_is_exact(built_records):
    out = built_records[1]
    world, workers, batch, steps = 2, 2, 2, 2  # each rank: 2 steps of 2 samples, one batch from each worker
    order = _keys(RecordsDataset(out, shuffle=True, seed=9, block_size=4, fields=()))
    consumed = []
    for r in range(world):
        ds = RecordsDataset(out, shuffle=True, seed=9, block_size=4, rank=r, world_size=world, fields=())
        loader = torch.utils.data.DataLoader(ds, batch_size=batch, num_workers=workers, collate_fn=list)
        for i, b in enumerate(loader):
            if i == steps:
                break
            consumed += [s["__key__"] for s in b]
    n = steps * batch * world
    assert sorted(consumed) == sorted(order[:n])
    rest = []
    for r in range(world):
        rest += _keys(RecordsDataset(out, shuffle=True, seed=9, block_size=4, rank=r, world_size=world, skip=n,
                                     fields=()))
    assert sorted(rest) == sorted(order[n:])


def _npy(arr: np.ndarray, **kw) -> bytes:
    b = io.BytesIO()
    np.save(b, arr, **kw)
    return b.getvalue()


@pytest.mark.parametrize("name", ["../evil.npy", "/abs.npy", "a/../../evil.npy", "ep__000000.x..npy"])
def test_member_names_leaving_the_folder_are_refused(tar_records, tmp_path, name):
    root = tar_records(tmp_path / "r", [(name, _npy(np.zeros(3)))])
    with pytest.raises(RecordsError, match=r"'\.\.' or an absolute path"):
        list(RecordsDataset(root))
    with pytest.raises(RecordsError):
        scan_shard(root / "shard-000000.tar")
    assert not (tmp_path / "evil.npy").exists()


def test_links_are_refused(tar_records, tmp_path):
    root = tar_records(tmp_path / "r", [("ep__000000.x.npy", b"")], kind=tarfile.SYMTYPE)
    with pytest.raises(RecordsError, match="not a regular file"):
        list(RecordsDataset(root))


class _Payload:
    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self):
        return (Path.touch, (self.path,))


@pytest.mark.parametrize("ext", ["pkl", "pyd", "pickle", "pth"])
def test_pickles_are_never_loaded(tar_records, tmp_path, ext):
    marker = tmp_path / "unpickled"
    payload = pickle.dumps(_Payload(marker))
    root = tar_records(tmp_path / "r", [("ep__000000.meta.json", b"{}"), (f"ep__000000.data.{ext}", payload)])
    with pytest.raises(RecordsError, match="pickle"):
        list(RecordsDataset(root))
    with pytest.raises(RecordsError, match="pickle"):
        decode_member(f"data.{ext}", payload)
    assert not marker.exists()


def test_object_npy_is_refused(tar_records, tmp_path):
    marker = tmp_path / "unpickled"
    data = _npy(np.array([_Payload(marker)], dtype=object), allow_pickle=True)
    root = tar_records(tmp_path / "r", [("ep__000000.x.npy", data)])
    with pytest.raises(RecordsError, match=r"not a plain \.npy"):
        list(RecordsDataset(root))
    assert not marker.exists()


def test_count_and_hash_mismatches_are_reported(built_records, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(built_records[1], out)
    index = RecordsIndex.load(out / "index.json")
    bad = index.model_copy(update={"shards": [index.shards[0].model_copy(update={"samples": 99}),
                                              *index.shards[1:]]})
    bad.save(out / "index.json")
    with pytest.raises(RecordsError, match=r"index\.json says 99"):
        list(RecordsDataset(out, fields=()))
    index.save(out / "index.json")
    raw = bytearray((out / "shard-000001.tar").read_bytes())
    raw[5000] ^= 0xFF
    (out / "shard-000001.tar").write_bytes(bytes(raw))
    with pytest.raises(RecordsError, match="sha256"):
        list(RecordsDataset(out, fields=(), verify=True))
    with pytest.raises(RecordsError, match="not a complete records folder"):
        RecordsDataset(tmp_path)


@pytest.mark.parametrize("fmt", [tarfile.PAX_FORMAT, tarfile.GNU_FORMAT, tarfile.USTAR_FORMAT])
def test_the_header_parser_agrees_with_tarfile(tmp_path, fmt):
    from dynarend_data.records.members import tar_members

    long = "d" * 90 + "/" + "e" * 120 if fmt != tarfile.USTAR_FORMAT else "d" * 90 + "/short"
    names = ["a__000000.meta.json", "a__000000.x.npy", f"{long}__000001.x.npy", "ünï__000002.x.npy"]
    if fmt == tarfile.USTAR_FORMAT:
        names = names[:3]
    path = tmp_path / "t.tar"
    with tarfile.open(path, "w", format=fmt) as tf:
        for i, n in enumerate(names):
            data = bytes(range(256)) * (i + 1) * 7
            info = tarfile.TarInfo(n)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    with tarfile.open(path) as tf:
        want = [(m.name, m.offset_data, m.size) for m in tf.getmembers()]
    with open(path, "rb") as fh:
        got = [(n, off, size) for n, _, off, size in tar_members(fh)]
    assert got == want and [g[0] for g in got] == names
    refs = scan_shard(path)
    assert [r.prefix for r in refs] == ["a__000000", f"{long}__000001", *(["ünï__000002"] if len(names) == 4 else [])]


def test_truncated_and_corrupt_headers_are_errors(built_records, tmp_path):
    src = (built_records[1] / "shard-000000.tar").read_bytes()
    (tmp_path / "trunc.tar").write_bytes(src[: len(src) // 2])
    with pytest.raises(RecordsError, match="run past the end"):
        scan_shard(tmp_path / "trunc.tar")
    bad = bytearray(src)
    bad[3] ^= 0x20  # a byte of the first member's name
    (tmp_path / "bad.tar").write_bytes(bytes(bad))
    with pytest.raises(RecordsError, match="checksum"):
        scan_shard(tmp_path / "bad.tar")


@pytest.mark.parametrize(("decode", "shuffle"), [("numpy", False), ("torch", False), ("numpy", True)])
def test_recycled_buffers_never_overwrite_held_samples(built_records, decode, shuffle):
    """The reader recycles a sample's read buffer once nothing references it; samples a caller keeps (whole, or
    one array of them, or a torch tensor) must keep their values while the reader goes on."""
    out = built_records[1]
    reference = {s["__key__"]: {k: np.array(v, copy=True) for k, v in s.items() if isinstance(v, np.ndarray)}
                 for s in RecordsDataset(out, decode="numpy", block_size=1)}
    kept_whole, kept_one = [], []
    for n, s in enumerate(RecordsDataset(out, decode=decode, shuffle=shuffle, seed=3, block_size=4)):
        if n % 3 == 0:
            kept_whole.append(s)
        elif n % 3 == 1:
            kept_one.append((s["__key__"], s["t.rgb"]))  # only one array: its buffer must stay untouched
        # every third sample is dropped at once: its buffer may be reused
    assert kept_whole and kept_one
    for s in kept_whole:
        ref = reference[s["__key__"]]
        for k, v in ref.items():
            got = s[k].numpy() if decode == "torch" else s[k]
            assert np.array_equal(got, v), (s["__key__"], k)
    for key, rgb in kept_one:
        got = rgb.numpy() if decode == "torch" else rgb
        assert np.array_equal(got, reference[key]["t.rgb"]), key


def test_sample_offsets_skip_the_header_scan_and_equal_it(built_records, tmp_path, monkeypatch):
    """The writer records each sample's byte range; the reader then reads a sample without scanning the shard's
    tar headers, with the same result as the scan; wrong offsets are an error naming the shard, not garbage."""
    import shutil

    import dynarend_data.records.reader as reader_mod

    out = built_records[1]
    index = RecordsIndex.load(out / "index.json")
    assert all(s.sample_offsets is not None and len(s.sample_offsets) == s.samples + 1 for s in index.shards)
    # the offsets are where tarfile finds each sample's first member header
    with tarfile.open(out / index.shards[0].name) as tf:
        firsts, seen = [], set()
        for m in tf.getmembers():
            key = m.name.split(".", 1)[0]
            if key not in seen:
                seen.add(key)
                firsts.append(m.offset)
    assert firsts == index.shards[0].sample_offsets[:-1]

    scanned = tmp_path / "scanned"
    shutil.copytree(out, scanned)
    index.model_copy(update={"shards": [s.model_copy(update={"sample_offsets": None}) for s in index.shards]}).save(
        scanned / "index.json")
    by_scan = {s["__key__"]: s for s in RecordsDataset(scanned, decode="numpy", shuffle=True, seed=2)}

    def no_scan(path):
        raise AssertionError(f"scanned {path}")

    monkeypatch.setattr(reader_mod, "scan_shard", no_scan)
    for fields in (None, ("t.rgb",)):
        for s in RecordsDataset(out, decode="numpy", shuffle=True, seed=2, fields=fields, verify=True):
            ref = by_scan[s["__key__"]]
            assert set(s) == set(ref) if fields is None else set(s) <= set(ref)
            for k, v in s.items():
                if isinstance(v, np.ndarray):
                    assert np.array_equal(v, ref[k]), k
    monkeypatch.undo()

    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    offs = list(index.shards[0].sample_offsets)
    offs[1] += 512  # the second sample now starts one header late
    index.model_copy(update={"shards": [index.shards[0].model_copy(update={"sample_offsets": offs}),
                                        *index.shards[1:]]}).save(bad / "index.json")
    with pytest.raises(RecordsError, match=r"shard-000000\.tar: sample [01] at bytes"):
        list(RecordsDataset(bad, decode="numpy"))
