"""Records throughput: our shard writer and reader beside `dd` writing and reading the same bytes, in one run.

Builds a 2-camera 640x480 synthetic dataset with keyframes and a fake augment folder (2 trajectories x 13 poses of
512x512 views per keyframe), then:

1. `build_records` end to end (RecordsConfig defaults: 256x256 views, 4 generated views, 16384 float16 points,
   PNG image members), with 1 and with 2 sample-building threads:
   samples/s, MB/s and bytes per sample. This includes reading the Zarr episodes, undistorting/resizing, fusing
   point clouds and reading the augment PNGs, so it is not the writer's speed.
   1b. The codec floor: `encode_sample` (PNG encoding of the image members) over the same arrays, one thread.
2. The writer on its own: the encoded samples of (1), repeated to --gigabytes, written by `ShardWriter`
   (tar members, sha256, 256 MB shards, fsync, rename) beside `dd if=/dev/zero of=FILE bs=1M count=N conv=fsync`
   for the same byte count on the same disk.
3. The reader: `RecordsDataset` over those shards (decoding every member to numpy) beside
   `dd if=SHARD of=/dev/null bs=1M` for every shard, both with a cold page cache (`sync; echo 3 >
   /proc/sys/vm/drop_caches`, when permitted) and warm.

Prints medians of --repeats runs and the ratios (target: write >= 50 %, read >= 70 % of dd).
Run: .venv/bin/python benchmarks/bench_records.py [--gigabytes 1.0] [--repeats 3] [--tmp DIR]
"""

from __future__ import annotations

import argparse
import platform
import shutil
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np


def drop_caches() -> bool:
    try:
        subprocess.run(["sync"], check=True)
        Path("/proc/sys/vm/drop_caches").write_text("3\n")
        return True
    except OSError:
        return False


def dd(args: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(["dd", *args, "status=none"], check=True)
    return time.perf_counter() - t0


def make_dataset(tmp: Path, seconds: float) -> Path:
    import cv2

    from dynarend_data.formats.augment import AugmentTrajectory, GeneratedOutput
    from dynarend_data.formats.common import CameraCalibration
    from dynarend_data.formats.keyframes import KeyframesManifest
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    cfg = SynthConfig(seed=0, duration_s=seconds, width=640, height=480, num_cameras=2, camera_rate_hz=15.0,
                      robot_rate_hz=60.0)
    rec = synthesize([cfg], tmp / "rec", "mcap").episodes[0].recording
    ds = tmp / "ds"
    run_ingest(IngestConfig(), [rec], ds)
    run_keyframes(KeyframeConfig(), ds)
    ep = next((ds / "episodes").iterdir())
    kf = KeyframesManifest.load(ep / "keyframes.json")
    rng = np.random.default_rng(0)
    size = 512
    yy, xx = np.mgrid[0:size, 0:size]
    K = [[400.0, 0.0, 255.5], [0.0, 400.0, 255.5], [0.0, 0.0, 1.0]]
    for k in kf.keyframes:
        for tr in range(2):
            folder = ds / "augment" / ep.name / f"{k:06d}" / f"{tr:02d}"
            for d in ("warp/rgb", "warp/depth", "warp/mask", "generated/bench/rgb", "depth/bench"):
                (folder / d).mkdir(parents=True, exist_ok=True)
            poses = []
            for i in range(13):
                phase = rng.uniform(0, 6.28)
                rgb = np.stack([(127 + 120 * np.sin(xx / (20 + 7 * c) + phase)) for c in range(3)], -1).astype(np.uint8)
                depth = (800 + 200 * np.cos(yy / 40 + phase)).astype(np.uint16)
                mask = np.where((xx + yy + i * 9) % 97 < 80, 255, 0).astype(np.uint8)
                cv2.imwrite(str(folder / "warp/rgb" / f"{i:02d}.png"), rgb)
                cv2.imwrite(str(folder / "generated/bench/rgb" / f"{i:02d}.png"), rgb[:, ::-1])
                cv2.imwrite(str(folder / "warp/depth" / f"{i:02d}.png"), depth)
                cv2.imwrite(str(folder / "depth/bench" / f"{i:02d}.png"), depth[::-1])
                cv2.imwrite(str(folder / "warp/mask" / f"{i:02d}.png"), mask)
                T = np.eye(4)
                T[:3, 3] = [0.05 * i, 0.0, 1.8]
                poses.append(T.tolist())
            AugmentTrajectory(
                episode=ep.name, keyframe=k, trajectory=tr, seed=0, base_camera="front", orbit_center=(0.2, 0, 0.8),
                radius_m=1.0, offset_azimuth_deg=10.0, offset_elevation_deg=0.0,
                calibration=CameraCalibration(width=size, height=size, K=K), poses=poses,
                outputs=[GeneratedOutput(plugin="bench", config_hash="0" * 64, folder="generated/bench"),
                         GeneratedOutput(plugin="bench", config_hash="0" * 64, folder="depth/bench")],
            ).save(folder / "poses.json")
    shutil.rmtree(tmp / "rec")
    return ds


def main() -> None:
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig
    from dynarend_data.records.layout import member_prefix
    from dynarend_data.records.reader import RecordsDataset
    from dynarend_data.records.shards import ShardWriter, encode_sample

    parser = argparse.ArgumentParser()
    parser.add_argument("--seconds", type=float, default=4.0, help="episode length (15 Hz)")
    parser.add_argument("--gigabytes", type=float, default=1.0, help="bytes written by the writer benchmark")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--tmp", type=Path, default=None, help="folder on the disk to measure (default: TMPDIR)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(dir=args.tmp))
    try:
        t0 = time.perf_counter()
        ds = make_dataset(tmp, args.seconds)
        print(f"machine: {platform.machine()} python {platform.python_version()}, disk of {tmp}")
        print(f"dataset: 2 cameras 640x480, {args.seconds:g} s at 15 Hz, fake augment 2 x 13 views 512x512 per "
              f"keyframe ({time.perf_counter() - t0:.0f} s to make)")

        # 1. end to end, with 1 and 2 sample-building threads (the default is 2; the bytes do not depend on it)
        cfg = RecordsConfig()
        print("\n1. build_records end to end (256x256, 2 cameras + 4 generated views, 16384 float16 points):")
        for workers in (1, 2):
            out = tmp / ("rec" if workers == 2 else f"rec{workers}")
            report = build_records(cfg, ds, out, workers=workers)
            mb = report.total_bytes / 1e6
            sec = report.seconds
            print(f"   workers {workers}: {report.samples} samples, {report.shards} shard(s), "
                  f"{report.bytes_per_sample:,.0f} bytes per sample; {sec:.2f} s = {report.samples / sec:.1f} "
                  f"samples/s, {mb / sec:.0f} MB/s")
            if workers == 1:
                sec1 = sec
        print(f"   workers 2 / workers 1: {sec1 / sec:.2f}x")

        # 2. the writer alone vs dd
        samples = [{k: v for k, v in s.items() if not k.startswith("__")}
                   for s in RecordsDataset(tmp / "rec", decode="numpy")]
        # 1b. the codec floor: encoding the same arrays (image members: PNG), one thread, nothing else
        t1 = time.perf_counter()
        for i, smp in enumerate(samples):
            encode_sample(member_prefix("floor", i), smp, rgb_codec=cfg.rgb_codec, depth_codec=cfg.depth_codec_used,
                          quality=cfg.quality)
        floor = len(samples) / (time.perf_counter() - t1)
        print(f"\n1b. encode_sample alone over the {len(samples)} samples' arrays (1 thread, {cfg.rgb_codec} RGB, "
              f"{cfg.depth_codec_used} depth/masks): {floor:.1f} samples/s, {1e3 / floor:.1f} ms per sample; "
              f"build_records (workers 2) at {report.samples / sec / floor:.0%} of it")
        n = max(1, int(args.gigabytes * 1e9 / report.bytes_per_sample))
        # the same arrays under distinct keys (episode "rep<j>"): encoding only references the arrays
        stream = [encode_sample(member_prefix(f"rep{i // len(samples)}", i % len(samples)), samples[i % len(samples)],
                                rgb_codec=cfg.rgb_codec, depth_codec=cfg.depth_codec_used, quality=cfg.quality)
                  for i in range(n)]
        t_ours, t_dd = [], []
        total = 0
        for r in range(args.repeats):
            out = tmp / f"w{r}"
            out.mkdir()
            t1 = time.perf_counter()
            with ShardWriter(out, cfg.shard_size) as w:
                for i, e in enumerate(stream):
                    w.add(e, i)
            t_ours.append(time.perf_counter() - t1)
            total = sum(e.bytes for e in w.entries)
            mib = -(-total // 2**20)
            t_dd.append(dd(["if=/dev/zero", f"of={tmp / 'dd.bin'}", "bs=1M", f"count={mib}", "conv=fsync"])
                        * total / (mib * 2**20))
            (tmp / "dd.bin").unlink()
            if r < args.repeats - 1:
                shutil.rmtree(out)
        wo, wd = statistics.median(t_ours), statistics.median(t_dd)
        print(f"\n2. writer alone: {n} samples, {total / 1e9:.2f} GB in {len(w.entries)} shards of <= 256 MB, "
              f"with sha256 and fsync")
        print(f"   ours (ShardWriter):            {wo:.2f} s  {total / 1e6 / wo:7.0f} MB/s  {n / wo:6.0f} samples/s")
        print(f"   dd  (/dev/zero, conv=fsync):    {wd:.2f} s  {total / 1e6 / wd:7.0f} MB/s")
        print(f"   write ratio ours/dd: {wd / wo:.0%} (target >= 50%)")
        print(f"   build_records / ShardWriter samples/s: {report.samples / sec:.1f} / {n / wo:.0f} = "
              f"{report.samples / sec / (n / wo):.0%} (target >= 50%)")

        # 3. the reader vs dd, cold and warm
        rec = tmp / f"w{args.repeats - 1}"
        shards = sorted(rec.glob("shard-*.tar"))
        from dynarend_data.formats.records import RecordsIndex

        RecordsIndex(dataset_hash="bench", config_hash="bench", shards=w.entries, total_samples=n,
                     bytes_per_sample=total / n).save(rec / "index.json")
        cold = drop_caches()

        decoded = 0  # MB of decoded arrays per epoch: what a reader delivers (the shards hold PNG members)
        for s in RecordsDataset(rec, decode="numpy"):
            decoded += sum(v.nbytes for v in s.values() if isinstance(v, np.ndarray))

        def read_ours() -> float:
            t = time.perf_counter()
            count = 0
            for s in RecordsDataset(rec, decode="numpy"):
                count += len(s)
            assert count
            return time.perf_counter() - t

        later = RecordsDataset(rec, decode="numpy")
        for _ in later:  # the first epoch parses the tar headers; a training run's later epochs reuse them
            pass

        def read_ours_later_epoch() -> float:
            t = time.perf_counter()
            count = 0
            for s in later:
                count += len(s)
            assert count
            return time.perf_counter() - t

        def read_dd() -> float:
            return sum(dd([f"if={p}", "of=/dev/null", "bs=1M"]) for p in shards)

        rows = []
        for label, fresh in (("cold page cache", True), ("warm page cache", False)):
            if fresh and not cold:
                continue
            to, td = [], []
            for _ in range(args.repeats):
                if fresh:
                    drop_caches()
                to.append(read_ours())
                if fresh:
                    drop_caches()
                td.append(read_dd())
            rows.append((label, statistics.median(to), statistics.median(td)))
            if not fresh:
                tl, tdl = [], []
                for _ in range(args.repeats):
                    tl.append(read_ours_later_epoch())
                    tdl.append(read_dd())
                rows.append(("warm, later epoch (headers parsed)", statistics.median(tl), statistics.median(tdl)))
        print(f"\n3. reader: {n} samples, {total / 1e9:.2f} GB, every member decoded to numpy"
              + ("" if cold else " (drop_caches not permitted: page cache warm only)"))
        for label, ro, rd in rows:
            print(f"   {label}: ours (RecordsDataset) {ro:.2f} s {total / 1e6 / ro:6.0f} MB/s {n / ro:5.0f} samples/s;"
                  f" dd {rd:.2f} s {total / 1e6 / rd:6.0f} MB/s; read ratio ours/dd: {rd / ro:.0%};"
                  f" decoded arrays {decoded / 1e6 / ro:6.0f} MB/s = {decoded / ro / (total / rd):.0%} of dd's MB/s"
                  f" (target >= 70%)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
