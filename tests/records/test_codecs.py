"""Image members (layout v3): PNG exact, JPEG q95 >= 40 dB, 16-bit depth exact, webdataset reads them, .npy read."""

from __future__ import annotations

import tarfile

import numpy as np
import pytest

from dynarend_data.errors import RecordsError
from dynarend_data.records.build import build_records
from dynarend_data.records.codecs import decode_image, encode_views, webdataset_handler
from dynarend_data.records.config import RecordsConfig
from dynarend_data.records.layout import LAYOUT_VERSION, decode_member
from dynarend_data.records.reader import RecordsDataset

VIEWS = ("t.rgb", "k.rgb", "t.depth", "k.depth", "t.mask", "k.mask")


def _build(dataset, out, base_config, **kw):
    cfg = RecordsConfig(**{**base_config, "frames": "every:5", **kw})
    report = build_records(cfg, dataset, out, workers=1)
    return report, list(RecordsDataset(out, decode="numpy"))


def _members(out) -> set[str]:
    names: set[str] = set()
    for shard in sorted(out.glob("shard-*.tar")):
        with tarfile.open(shard) as tf:
            names |= {n.split(".", 1)[1] for n in tf.getnames()}
    return names


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0**2 / mse)


@pytest.fixture(scope="module")
def npy_build(records_dataset, base_config, tmp_path_factory):
    """The same samples with every member .npy (the layout version 2 form)."""
    out = tmp_path_factory.mktemp("codecs") / "npy"
    return out, *_build(records_dataset, out, base_config, rgb_codec="npy", depth_codec="npy")


def test_png_members_equal_the_npy_arrays_and_are_smaller(records_dataset, base_config, npy_build, tmp_path):
    _, npy_report, raw = npy_build
    report, png = _build(records_dataset, tmp_path / "png", base_config)  # the defaults: PNG
    assert LAYOUT_VERSION == 3
    assert {"t.rgb.png", "k.rgb.png", "t.depth.png16", "k.depth.png16", "t.mask.png", "k.mask.png"} <= \
        _members(tmp_path / "png")
    assert not any(m.startswith(VIEWS) and m.endswith(".npy") for m in _members(tmp_path / "png"))
    assert len(png) == len(raw) == 5
    for a, b in zip(png, raw):
        assert sorted(a) == sorted(b)
        for f in a:
            if isinstance(b[f], np.ndarray):
                assert a[f].dtype == b[f].dtype and a[f].shape == b[f].shape and np.array_equal(a[f], b[f]), f
        assert a["t.depth"].dtype == np.uint16 and a["t.depth"].max() > 255  # real 16-bit values survive
        assert set(np.unique(a["k.mask"])) <= {0, 1}
    # 40x40 views (measured 71,680 vs 118,784 bytes per sample: at this size the 512-byte tar headers and the
    # float points weigh; at 256x256 it is 476 kB vs 3.31 MB, BENCHMARKS.md)
    assert report.bytes_per_sample < 0.65 * npy_report.bytes_per_sample


def test_jpeg_q95_is_within_40_db_at_256():
    xx = np.mgrid[0:256, 0:256][1]
    views = np.stack([np.stack([127 + 120 * np.sin(xx / (20 + 7 * c) + v) for c in range(3)], -1)
                      for v in range(4)]).astype(np.uint8)  # the views of benchmarks/bench_records.py's augment
    ext, buf = encode_views("k.rgb", views, "jpeg", "png", 95)
    back = decode_member(f"k.rgb.{ext}", buf.tobytes())
    assert ext == "jpg" and back.shape == views.shape
    assert _psnr(back, views) >= 40.0
    assert buf.nbytes < views.nbytes / 4


def test_jpeg_build(records_dataset, base_config, npy_build, tmp_path):
    _, npy_report, raw = npy_build
    report, jpg = _build(records_dataset, tmp_path / "jpg", base_config, rgb_codec="jpeg", quality=95)
    assert {"t.rgb.jpg", "k.rgb.jpg", "t.depth.png16"} <= _members(tmp_path / "jpg")
    for a, b in zip(jpg, raw):
        for f in ("t.rgb", "k.rgb"):
            assert a[f].shape == b[f].shape and a[f].dtype == np.uint8
            # 40x40 crops of aliased 64x48 synthetic frames: measured 37.2-38.8 dB at q95 (43.8-46.5 dB at 256x256)
            assert _psnr(a[f], b[f]) >= 36.5, f
        assert np.array_equal(a["k.depth"], b["k.depth"])  # depth stays lossless
    assert report.bytes_per_sample < npy_report.bytes_per_sample


def test_16_bit_depth_png_is_exact_over_the_whole_range():
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 65536, size=(3, 32, 32), dtype=np.uint16)
    depth[0, 0, :4] = [0, 1, 255, 65535]
    ext, buf = encode_views("k.depth", depth, "png", "png")
    assert ext == "png16"
    back = decode_member(f"k.depth.{ext}", buf.tobytes())
    assert back.dtype == np.uint16 and back.shape == (3, 32, 32) and np.array_equal(back, depth)
    # float16 depth has no PNG form: stays .npy; masks are 8-bit PNG 0 / 1
    assert encode_views("k.depth", (depth / 1000).astype(np.float16), "png", "png") is None
    mask = (depth > 30000).astype(np.uint8)
    ext, buf = encode_views("t.mask", mask, "png", "png")
    assert ext == "png" and np.array_equal(decode_member("t.mask.png", buf.tobytes()), mask)


def test_webdataset_default_image_decoder_reads_our_members(built_records, npy_build):
    import webdataset as wds

    _, out, _ = built_records
    ours = {s["meta"]["key"]: s for s in RecordsDataset(out, decode="numpy")}
    urls = [str(p) for p in sorted(out.glob("shard-*.tar"))]
    for w in wds.WebDataset(urls, shardshuffle=False).decode("rgb8"):  # webdataset's own PIL image handler
        s = ours[w["meta.json"]["key"]]
        R = s["meta"]["resolution"]
        for f in ("t.rgb", "k.rgb"):
            assert w[f"{f}.png"].dtype == np.uint8
            assert np.array_equal(w[f"{f}.png"], s[f].reshape(-1, R, 3))  # the views stacked down the rows
        assert isinstance(w["t.depth.png16"], bytes)  # left alone (PIL would clip it to 8 bits), not corrupted
        assert np.array_equal(webdataset_handler(".t.depth.png16", w["t.depth.png16"]), s["t.depth"])
    for w in wds.WebDataset(urls, shardshuffle=False).decode("l8"):
        s = ours[w["meta.json"]["key"]]
        assert np.array_equal(w["k.mask.png"], s["k.mask"].reshape(-1, s["meta"]["resolution"]))


def test_npy_records_still_read(npy_build):
    out, _, raw = npy_build
    assert all(m.endswith((".npy", ".json")) for m in _members(out))
    assert raw[0]["t.rgb"].shape[1:] == (40, 40, 3) and raw[0]["t.depth"].dtype == np.uint16


def test_bad_image_members_fail_with_one_line():
    with pytest.raises(RecordsError, match=r"x: t\.rgb\.png: expected a PNG"):
        decode_image("t.rgb.png", b"not a png at all, just bytes", where="x: ")
    ihdr = b"\x89PNG\r\n\x1a\n" + (13).to_bytes(4, "big") + b"IHDR" + (100000).to_bytes(4, "big") * 2
    with pytest.raises(RecordsError, match=r"a 100000x100000 image: expected at most"):
        decode_image("k.rgb.png", ihdr + bytes(20))  # refused from the header: nothing allocated
    _, buf = encode_views("t.mask", np.zeros((1, 8, 8), np.uint8), "png", "png")
    with pytest.raises(RecordsError, match=r"t\.depth\.png16: expected a 16-bit image, found 8-bit"):
        decode_image("t.depth.png16", buf.tobytes())
    with pytest.raises(RecordsError, match=r"not a decodable PNG"):
        decode_image("t.mask.png", buf.tobytes()[:40])
    with pytest.raises(ValueError, match="float16 depth has no PNG form"):
        RecordsConfig(depth_encoding="float16", depth_codec="png")
    assert RecordsConfig(depth_encoding="float16").depth_codec_used == "npy"
