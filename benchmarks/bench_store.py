"""Episode store size and speed: ours beside PNG per frame and plain blosc-zstd Zarr arrays of the same frames, one run.

Input: the demo's episode (``dynarend demo``: seed 0, 10 s, 320x240 @ 30 Hz, 2 fixed cameras + 1 wrist camera,
301 frames), rendered once by the synthetic generator and cached (--cache) as uint8 RGB and uint16 depth units, so
every layout stores exactly the same arrays. Layouts, each written into its own folder:

* ours: ``write_episode`` (zstd 3 + crc32c per frame chunk, Zarr v3 shards; validation, depth quantisation, state
  and manifest included);
* v1: the store before (``format_version`` 1): one file per frame chunk, blosc lz4 + bitshuffle + crc32c;
* blosc-zstd: plain Zarr v3 arrays, one file per frame chunk, blosc zstd clevel 5 with the shuffle that is
  smallest per dtype here (none for uint8, byte shuffle for uint16): the lossless floor the issue names; and
  "bz default", the same with ``BloscCodec()``'s defaults (bitshuffle for uint8: twice the size on RGB);
* PNG: one 8-bit RGB and one 16-bit depth PNG per frame and camera (cv2 defaults).

Prints, per layout: bytes (all cameras, and the front camera's RGB + depth alone), files, write seconds and the
median milliseconds to read one frame (RGB + depth of the front camera, 31 frames spread over the episode), and
ratios to blosc-zstd (target: size <= 1.2x, <= 10 files per camera).
Run: .venv/bin/python benchmarks/bench_store.py [--cache PATH] [--tmp DIR]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SCALE = 0.001


def render(cache: Path) -> dict[str, Any]:
    """The demo episode's frames (rgb, depth units, wrist poses, t_ns), rendered once and cached."""
    if cache.is_file():
        with np.load(cache) as z:
            return dict(z)
    from dynarend_data.dataset.depth import to_units as depth_to_units
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    cfg = SynthConfig(seed=0, duration_s=10.0, width=320, height=240, num_cameras=2, wrist_camera=True)
    ep = generate_episode(cfg)
    n = round(cfg.duration_s * cfg.camera_rate_hz) + 1
    out: dict[str, list[np.ndarray]] = {}
    for k in range(n):
        t = round(k * 1e9 / cfg.camera_rate_hz)
        out.setdefault("t_ns", []).append(np.int64(t))
        for name, v in ep.frames_at(t).items():
            out.setdefault(f"rgb/{name}", []).append(v.rgb)
            out.setdefault(f"depth/{name}", []).append(depth_to_units(v.depth_m, SCALE)[0])
            out.setdefault(f"pose/{name}", []).append(np.asarray(v.T_base_cam, dtype=np.float64))
    arrays = {k: np.stack(v) for k, v in out.items()}
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, **arrays)
    return arrays


def tree(path: Path, under: tuple[str, ...] = ("",)) -> tuple[int, int]:
    """(bytes, files) of the files below ``path``/each of ``under``."""
    files = [p for u in under for p in (path / u).rglob("*") if p.is_file()]
    return sum(p.stat().st_size for p in files), len(files)


def write_ours(data: dict[str, Any], out: Path) -> Path:
    from dynarend_data.ingest.store_writer import write_episode
    from dynarend_data.ingest.types import CameraInfo, SourceEpisode, SyncedFrame
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    ep = generate_episode(SynthConfig(seed=0, duration_s=10.0, width=320, height=240, num_cameras=2,
                                      wrist_camera=True))
    cams = [CameraInfo(c.name, c.intrinsics, c.T_base_cam) for c in ep.cameras]
    moving = [c.name for c in cams if c.moving]
    n = len(data["t_ns"])

    def frames() -> Any:
        for i in range(n):
            yield SyncedFrame(t_ns=int(data["t_ns"][i]),
                              rgb={c.name: data[f"rgb/{c.name}"][i] for c in cams},
                              depth_m={c.name: data[f"depth/{c.name}"][i] * SCALE for c in cams},
                              T_base_cam={m: data[f"pose/{m}"][i] for m in moving})

    src = SourceEpisode("demo", "demo.mcap", "synthetic", cams, [], n, 30.0, frames())
    write_episode(src, out, depth_scale=SCALE)
    return out / "demo"


def write_zarr(data: dict[str, Any], out: Path, codecs: Any, batch: int = 8) -> Path:
    """Plain Zarr v3 arrays, one file per frame chunk; ``codecs(dtype)`` gives each array's compressors."""
    import zarr

    root = zarr.open_group(str(out), mode="w")
    for key in (k for k in data if k.startswith(("rgb/", "depth/"))):
        a = data[key]
        group, name = key.split("/")
        arr = root.require_group(group).create_array(name, shape=a.shape, chunks=(1, *a.shape[1:]), dtype=a.dtype,
                                                     compressors=codecs(a.dtype), fill_value=0,
                                                     config={"write_empty_chunks": True})
        for s in range(0, len(a), batch):
            arr[s:s + batch] = a[s:s + batch]
    return out


def write_png(data: dict[str, Any], out: Path) -> Path:
    import cv2

    for key in (k for k in data if k.startswith(("rgb/", "depth/"))):
        d = out / key
        d.mkdir(parents=True)
        for i, img in enumerate(data[key]):
            if not cv2.imwrite(str(d / f"{i:06d}.png"), img[..., ::-1] if img.ndim == 3 else img):
                raise OSError(f"cannot write {d / f'{i:06d}.png'}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "dynarend_bench_store_demo.npz")
    ap.add_argument("--tmp", type=Path, default=None, help="where to write the layouts (default: a temp folder)")
    args = ap.parse_args()

    import cv2
    import zarr
    from zarr.codecs import BloscCodec, Crc32cCodec

    from dynarend_data.dataset.episodes import EpisodeReader

    t0 = time.perf_counter()
    data = render(args.cache)
    n = len(data["t_ns"])
    cams = sorted(k.split("/")[1] for k in data if k.startswith("rgb/"))
    print(f"# {platform.node()} {platform.python_version()} zarr {zarr.__version__}; demo episode: {n} frames, "
          f"cameras {cams}, {data['rgb/front'].shape[1:]} (frames ready in {time.perf_counter() - t0:.1f} s)")
    raw = sum(v.nbytes for k, v in data.items() if k.startswith(("rgb/", "depth/")))
    front = data["rgb/front"].nbytes + data["depth/front"].nbytes
    print(f"raw image arrays: {raw / 1e6:.1f} MB (front camera {front / 1e6:.1f} MB)")
    probe = np.linspace(0, n - 1, 31).astype(int)
    rows: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        base = Path(tmp)
        layouts = {
            "ours": lambda: write_ours(data, base / "ours") / "episode.zarr",
            "v1 (lz4)": lambda: write_zarr(data, base / "v1.zarr", lambda dt: [
                BloscCodec(cname="lz4", clevel=5, shuffle="bitshuffle"), Crc32cCodec()]),
            # the smallest blosc-zstd measured here: clevel 5, no shuffle for uint8 (byte shuffle is a no-op there,
            # bitshuffle doubles the size), byte shuffle for uint16
            "blosc-zstd": lambda: write_zarr(data, base / "bz.zarr", lambda dt: [
                BloscCodec(cname="zstd", clevel=5, shuffle="noshuffle" if dt.itemsize == 1 else "shuffle")]),
            # zarr's BloscCodec() defaults: zstd 5, bitshuffle for 1-byte types, byte shuffle otherwise
            "bz default": lambda: write_zarr(data, base / "bzd.zarr", lambda dt: [BloscCodec()]),
            "PNG": lambda: write_png(data, base / "png"),
        }
        for name, write in layouts.items():
            t = time.perf_counter()
            path = write()
            wall = time.perf_counter() - t
            size, files = tree(path)
            fsize, ffiles = tree(path, ("rgb/front", "depth/front"))
            times = []
            if name == "PNG":
                for i in probe:
                    t = time.perf_counter()
                    cv2.imread(str(path / f"rgb/front/{i:06d}.png"), cv2.IMREAD_UNCHANGED)
                    cv2.imread(str(path / f"depth/front/{i:06d}.png"), cv2.IMREAD_UNCHANGED)
                    times.append(time.perf_counter() - t)
            elif name == "ours":
                reader = EpisodeReader(path.parent)
                for i in probe:  # the verified read: shard index and presence checked, then zarr decodes
                    t = time.perf_counter()
                    reader.rgb("front", int(i))
                    reader.depth_units("front", int(i))
                    times.append(time.perf_counter() - t)
                g0: Any = zarr.open_group(str(path), mode="r")
                raw_times = []
                for i in probe:  # zarr alone on the same shards (no verification)
                    t = time.perf_counter()
                    np.asarray(g0["rgb/front"][int(i)])
                    np.asarray(g0["depth/front"][int(i)])
                    raw_times.append(time.perf_counter() - t)
                print(f"ours, one frame read by zarr alone (no verification): "
                      f"{1e3 * statistics.median(raw_times):.2f} ms")
                for i in probe:
                    assert np.array_equal(reader.rgb("front", int(i)), data["rgb/front"][i])
                    assert np.array_equal(reader.depth_units("front", int(i)), data["depth/front"][i])
            else:
                g: Any = zarr.open_group(str(path), mode="r")
                rgb, depth = g["rgb/front"], g["depth/front"]
                for i in probe:
                    t = time.perf_counter()
                    np.asarray(rgb[int(i)])
                    np.asarray(depth[int(i)])
                    times.append(time.perf_counter() - t)
            rows[name] = {"size": size, "files": files, "fsize": fsize, "ffiles": ffiles, "write": wall,
                          "read_ms": 1e3 * statistics.median(times)}
    ref = rows["blosc-zstd"]
    print(f"{'layout':<11} {'MB':>7} {'x bz':>6} {'files':>6} {'front MB':>9} {'x bz':>6} {'files/cam':>9} "
          f"{'write s':>8} {'x bz':>6} {'read ms':>8} {'x bz':>6}")
    for name, r in rows.items():
        print(f"{name:<11} {r['size'] / 1e6:7.2f} {r['size'] / ref['size']:6.2f} {r['files']:6d} "
              f"{r['fsize'] / 1e6:9.2f} {r['fsize'] / ref['fsize']:6.2f} {r['ffiles']:9d} {r['write']:8.2f} "
              f"{r['write'] / ref['write']:6.2f} {r['read_ms']:8.2f} {r['read_ms'] / ref['read_ms']:6.2f}")
    ours = rows["ours"]
    print(f"ours / blosc-zstd size: {ours['size'] / ref['size']:.2f}x (target <= 1.2x); files per camera "
          f"{ours['ffiles']} (target <= 10); ours / v1 size {ours['size'] / rows['v1 (lz4)']['size']:.2f}x; "
          f"ours / PNG size {ours['size'] / rows['PNG']['size']:.2f}x")


if __name__ == "__main__":
    main()
