"""Ingest speed: `dynarend ingest` of a 2-camera 640x480 30 Hz ROS1 bag beside the floor, in one run.

The floor is a bare rosbags ``AnyReader`` loop that deserialises every message of the same bag and writes the
decoded RGB and depth arrays, with the store's compression (zstd level 3 + crc32c per frame chunk; one frame per
chunk, several frames per write, no sharding), to a Zarr store: what any converter must at least do. Ours adds the
index pass, synchronisation, robot state interpolation, tf lookups, validation and the manifests. Prints medians,
frames/s and the ratio.
Run: .venv/bin/python benchmarks/bench_ingest.py [--seconds 5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def floor(bag: Path, out: Path, batch: int = 8) -> int:
    import zarr
    from rosbags.highlevel import AnyReader
    from zarr.codecs import Crc32cCodec, ZstdCodec

    codec = [ZstdCodec(level=3), Crc32cCodec()]  # the episode store's image codec (ingest/store_writer._image_codec)
    root = zarr.open_group(out, mode="w")
    arrays: dict[str, object] = {}
    buffers: dict[str, list[np.ndarray]] = {}
    counts: dict[str, int] = {}
    frames = 0

    def flush(topic: str) -> None:
        buf = buffers[topic]
        if not buf:
            return
        arr = arrays[topic]
        i = counts[topic]
        arr[i : i + len(buf)] = np.stack(buf)  # type: ignore[index]
        counts[topic] = i + len(buf)
        buf.clear()

    with AnyReader([bag]) as reader:
        n_by_topic = {c.topic: c.msgcount for c in reader.connections}
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.msgtype != "sensor_msgs/msg/Image":
                continue
            h, w = msg.height, msg.width
            if msg.encoding == "rgb8":
                img = np.frombuffer(msg.data, np.uint8).reshape(h, w, 3)
            else:
                img = np.frombuffer(msg.data, np.uint16).reshape(h, w)
            t = conn.topic
            if t not in arrays:
                shape = (n_by_topic[t], *img.shape)
                arrays[t] = root.create_array(t.strip("/").replace("/", "_"), shape=shape, dtype=img.dtype,
                                              chunks=(1, *img.shape), compressors=codec,
                                              config={"write_empty_chunks": True})
                buffers[t], counts[t] = [], 0
            buffers[t].append(img)
            if len(buffers[t]) >= batch:
                flush(t)
            frames += 1
    for t in buffers:
        flush(t)
    return frames


def ours(bag: Path, out: Path) -> int:
    from dynarend_data.ingest.run import IngestConfig, run_ingest

    report = run_ingest(IngestConfig(), [bag], out)
    return report.episodes[0].frame_count


def main() -> None:
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        cfg = SynthConfig(seed=0, duration_s=args.seconds, width=640, height=480, num_cameras=2, camera_rate_hz=30.0)
        bag = synthesize([cfg], tmp / "rec", "ros1").episodes[0].recording
        size = bag.stat().st_size
        t_ours, t_floor = [], []
        n_frames = n_images = 0
        for r in range(args.repeats):
            t0 = time.perf_counter()
            n_images = floor(bag, tmp / f"floor{r}.zarr")
            t_floor.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            n_frames = ours(bag, tmp / f"ds{r}")
            t_ours.append(time.perf_counter() - t0)
        o, f = statistics.median(t_ours), statistics.median(t_floor)
        print(f"machine: {platform.machine()} python {platform.python_version()}, {args.repeats} runs, medians")
        print(f"bag: {size / 1e6:.0f} MB, {args.seconds:g} s, 2 cameras 640x480 @ 30 Hz, rgb8 + 16UC1 depth, "
              f"{n_images} images")
        print(f"floor (AnyReader deserialise + zarr write):  {f:.2f} s  ({n_images / 4 / f:.0f} frames/s of 2 cameras "
              f"x rgb+depth)")
        print(f"ours  (dynarend ingest, synced episode):     {o:.2f} s  ({n_frames / o:.0f} frames/s, "
              f"{n_frames / o / 30:.1f}x real time)")
        print(f"ratio ours/floor: {o / f:.2f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
