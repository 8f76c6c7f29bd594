"""One tar member parser for the reader and validate: the same names accepted and refused by both, as WebDataset
splits them (``webdataset.tariterators.base_plus_ext``)."""

from __future__ import annotations

from pathlib import Path

import pytest
from webdataset.tariterators import base_plus_ext as wds_base_plus_ext

from dynarend_data.errors import RecordsError
from dynarend_data.records.members import base_plus_ext, member_problem
from dynarend_data.records.reader import scan_shard
from dynarend_data.validate.run import validate

NAMES = ["ep__000000.meta.json", "ep__000000.t.rgb.png", "a.b/ep__000000.x.npy", "a.b/c.d/ep__000001.meta.json",
         "ep__000000", "a.b/c", "a/.x.npy", ".x.npy", "ep__000000.", "dir/ep__000000.X.NPY"]


def _both(root: Path) -> tuple[str | None, list[str]]:
    """The reader's refusal (None: it parses the shard) and validate's errors about members."""
    try:
        scan_shard(root / "shard-000000.tar")
        refused = None
    except RecordsError as err:
        refused = str(err)
    report = validate(root)
    return refused, [i.message for i in report.findings if i.severity == "error" and i.check == "members"]


@pytest.mark.parametrize("name", NAMES)
def test_split_is_webdatasets(name):
    wds = wds_base_plus_ext(name)
    assert base_plus_ext(name) == (None if wds == (None, None) else wds)


def test_split_examples():
    assert base_plus_ext("a.b/ep__000000.x.npy") == ("a.b/ep__000000", "x.npy")  # dots in a folder stay in the key
    assert base_plus_ext("ep__000000.t.rgb.png") == ("ep__000000", "t.rgb.png")  # first dot of the basename
    assert base_plus_ext("ep__000000") is None and base_plus_ext("a.b/c") is None  # no extension
    assert base_plus_ext("a/.x.npy") == ("a/", "x.npy")  # WebDataset's key for it: refused (empty basename)
    assert member_problem("a/.x.npy", b"0")[0] == "name"
    assert member_problem("a.b/ep__000000.x.npy", b"0") is None
    assert member_problem("ep__000000.x.npy", b"5")[0] == "type"  # a folder entry
    assert member_problem("ep__000000.x.pkl", b"0")[0] == "pickle"
    assert member_problem("x/../ep__000000.x.npy", b"0")[0] == "unsafe"
    assert member_problem("C:ep__000000.x.npy", b"0")[0] == "unsafe"


CASES = {
    "dots in the folder": ([("a.b/ep__000000.x.npy", b"1"), ("a.b/ep__000000.meta.json", b"{}")], None),
    "no extension": ([("ep__000000.meta.json", b"{}"), ("ep__000000", b"1")], "no key or no extension"),
    "dot only in the folder": ([("a.b/c", b"1")], "no key or no extension"),
    "empty basename": ([("a/.x.npy", b"1")], "no key or no extension"),
    "duplicate key": ([("ep__000000.x.npy", b"1"), ("ep__000000.x.npy", b"2")], "appears twice"),
    "duplicate key, other case": ([("ep__000000.x.npy", b"1"), ("ep__000000.X.NPY", b"2")], "appears twice"),
    "split sample": ([("ep__000000.x.npy", b"1"), ("ep__000001.x.npy", b"1"), ("ep__000000.y.npy", b"1")],
                     "members not contiguous"),
    "pickle": ([("ep__000000.x.pkl", b"1")], "pickle-type member"),
    "unsafe": ([("../ep__000000.x.npy", b"1")], "unsafe name"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_reader_and_validate_agree(case, tar_records, tmp_path):
    """Validate reports a members error exactly when the reader refuses the shard, with the same message."""
    members, expected = CASES[case]
    refused, errors = _both(tar_records(tmp_path / "r", members))
    if expected is None:
        assert refused is None and errors == []
    else:
        assert refused is not None and expected in refused
        assert len(errors) == 1 and expected in errors[0]
        assert errors[0] in refused  # one message: "<shard>: <what validate says>"


def test_a_bad_header_checksum_fails_both(tar_records, tmp_path):
    """One tar header parser: a header whose checksum is off stops the reader and validate alike."""
    root = tar_records(tmp_path / "r", [("ep__000000.x.npy", b"1"), ("ep__000001.x.npy", b"2")])
    shard = root / "shard-000000.tar"
    data = bytearray(shard.read_bytes())
    second = data.index(b"ep__000001.x.npy", 1024)  # the second member's (PAX-less ustar) header
    second -= second % 512
    data[second + 10] ^= 0x01  # one name byte: the checksum no longer matches
    shard.write_bytes(bytes(data))
    with pytest.raises(RecordsError, match="bad tar header checksum at byte 1024"):
        scan_shard(shard)
    report = validate(root)  # the sample before the bad header is not counted complete (its end is unknown)
    errors = [i.message for i in report.findings if i.severity == "error" and i.check == "shards"]
    assert any("cannot read the tar after 0 complete sample(s)" in e and "bad tar header checksum at byte 1024" in e
               for e in errors)
