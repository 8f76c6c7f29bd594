"""The augment stage end to end: views/s at 256x256 with generator none, beside open3d's projection of the same clouds.

Input: one synthetic episode (seed 3, 320x240, 3 s, 2 fixed cameras + wrist at 10 Hz) through synth, ingest and
keyframe, built once. Ours: ``run_augment`` (``--trajectories`` x ``--frames`` views of 256x256 per keyframe,
generator none) with each ``splat_method``, rerun with ``overwrite`` (fusion, radii, rendering and PNG writing
on the writer thread: the whole stage). Peer: open3d's ``project_to_rgbd_image`` of each keyframe's written
``cloud.ply`` into the same poses (read from ``poses.json``), tensors built outside the timing: the bare z-buffer
projection, with no fusion, no hole filling and no writing. Rounds are interleaved; medians and the median of the
per-round ratios are printed.
Run: .venv/bin/python benchmarks/bench_augment.py [--repeats N] [--trajectories T] [--frames F] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def build_dataset(root: Path) -> Path:
    """Synthesise, ingest and keyframe one small episode; return the dataset folder."""
    from dynarend_data.ingest.run import IngestConfig, run_ingest
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.run import synthesize

    cfg = SynthConfig(seed=3, duration_s=3.0, width=320, height=240, camera_rate_hz=10.0, robot_rate_hz=50.0)
    rec = synthesize([cfg], root / "rec", "mcap").episodes[0].recording
    run_ingest(IngestConfig(), [rec], root / "ds")
    run_keyframes(KeyframeConfig(), root / "ds")
    return root / "ds"


def open3d_jobs(ds: Path) -> list[tuple[Any, Any, int, int, list[Any]]]:
    """Per trajectory: (open3d cloud, intrinsics tensor, width, height, extrinsics), from the stage's own outputs."""
    import open3d as o3d

    from dynarend_data.geometry.se3 import invert

    jobs = []
    for poses_json in sorted((ds / "augment").glob("*/*/*/poses.json")):
        meta = json.loads(poses_json.read_text())
        pcd = o3d.io.read_point_cloud(str(poses_json.parent.parent / "cloud.ply"))
        pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.asarray(pcd.points, np.float32)))
        pc.point.colors = o3d.core.Tensor(np.asarray(pcd.colors, np.float32))
        cal = meta["calibration"]
        K = o3d.core.Tensor(np.asarray(cal["K"], np.float64))
        ext = [o3d.core.Tensor(invert(np.asarray(T, np.float64))) for T in meta["poses"]]
        jobs.append((pc, K, cal["width"], cal["height"], ext))
    return jobs


def main() -> None:
    import torch

    from dynarend_data.augment.stage import AugmentConfig, run_augment

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--trajectories", type=int, default=4)
    parser.add_argument("--frames", type=int, default=25)
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        ds = build_dataset(Path(tmp))
        cfgs = {
            m: AugmentConfig(trajectories=args.trajectories, frames=args.frames, seed=1, splat_method=m)
            for m in ("footprint", "pullpush")
        }
        reports = {m: run_augment(c, ds, overwrite=True) for m, c in cfgs.items()}  # warm-up
        views = reports["footprint"].written * args.frames
        jobs = open3d_jobs(ds)

        def peer() -> None:
            for pc, K, w, h, exts in jobs:
                for e in exts:
                    pc.project_to_rgbd_image(w, h, K, e, depth_scale=1.0, depth_max=100.0)

        runs = {"peer": peer} | {m: (lambda c=c: run_augment(c, ds, overwrite=True)) for m, c in cfgs.items()}
        times: dict[str, list[float]] = {n: [] for n in runs}
        for _ in range(args.repeats):
            for name, fn in runs.items():
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        cover = {m: float(np.median(r.mask_coverage)) for m, r in reports.items()}
    med = {n: statistics.median(t) for n, t in times.items()}
    print(
        f"machine: {platform.machine()}, torch threads {torch.get_num_threads()}, python {platform.python_version()}; "
        f"median of {args.repeats} interleaved rounds"
    )
    print(f"input: {reports['footprint'].keyframes} keyframes x {args.trajectories} x {args.frames} = {views} views")
    peer_rate = views / med["peer"]
    print(f"open3d project_to_rgbd_image, same clouds and poses: {med['peer']:7.2f} s  ({peer_rate:6.1f} views/s)")
    for m in ("footprint", "pullpush"):
        ratio = statistics.median(o / p for o, p in zip(times[m], times["peer"]))
        print(
            f"augment, splat_method={m:9s}:                 {med[m]:7.2f} s  ({views / med[m]:6.1f} views/s)  "
            f"{ratio:.2f}x open3d's time; median mask coverage {cover[m]:.3f}"
        )


if __name__ == "__main__":
    main()
