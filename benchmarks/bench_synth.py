"""Synthetic recording speed: `dynarend synth` of a 10 s, 2-camera, 320x240 @ 30 Hz episode, beside its floor.

The floor is the bare ray cast (open3d RaycastingScene.cast_rays of the same scene meshes, same rays, no shading,
no serialisation, no writing) for the same number of frames. Prints both medians and the ratio.
Run: .venv/bin/python benchmarks/bench_synth.py [--repeats N] [--format ros2-mcap]
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np


def bare_raycast(cfg, n_frames: int) -> float:
    import open3d as o3d

    from dynarend_data.synthetic.episode import generate_episode

    ep = generate_episode(cfg)
    objects = ep.objects_at(0)
    meshes = [ep._raycaster._mesh(o.prim) for o in objects]
    rays_cam = ep.cameras[0].intrinsics.pixel_rays().reshape(-1, 3)
    T = ep.cameras[0].T_base_cam
    rays = np.empty((len(rays_cam), 6), np.float32)
    rays[:, :3] = T[:3, 3]
    rays[:, 3:] = rays_cam @ T[:3, :3].T
    rays_t = o3d.core.Tensor.from_numpy(rays)
    t0 = time.perf_counter()
    for _ in range(n_frames):
        scene = o3d.t.geometry.RaycastingScene()
        for obj, (v, f) in zip(objects, meshes):
            vb = (v.astype(np.float64) @ obj.T_base_obj[:3, :3].T + obj.T_base_obj[:3, 3]).astype(np.float32)
            scene.add_triangles(o3d.core.Tensor.from_numpy(vb), o3d.core.Tensor.from_numpy(f))
        scene.cast_rays(rays_t)
    return time.perf_counter() - t0


def ours(cfg, fmt: str) -> tuple[float, int]:
    from dynarend_data.synthetic.run import synthesize

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        report = synthesize([cfg], Path(tmp) / "out", fmt)
        return time.perf_counter() - t0, report.episodes[0].frames


def main() -> None:
    from dynarend_data.synthetic.config import SynthConfig

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--format", default="ros2-mcap")
    args = parser.parse_args()
    cfg = SynthConfig(seed=0, duration_s=10.0, width=320, height=240, num_cameras=2, camera_rate_hz=30.0)
    ours_s, floor_s = [], []
    frames = 0
    for _ in range(args.repeats):
        s, frames = ours(cfg, args.format)
        ours_s.append(s)
        floor_s.append(bare_raycast(cfg, frames))
    o, f = statistics.median(ours_s), statistics.median(floor_s)
    print(f"machine: {platform.machine()} {platform.processor() or ''} python {platform.python_version()}")
    print(f"episode: 10 s, 2 cameras, 320x240 @ 30 Hz, {frames} camera frames, format {args.format}")
    print(f"ours  (render + shade + serialise + write): median {o:.2f} s  ({frames / o:.0f} frames/s)")
    print(f"floor (bare open3d cast_rays, same rays):   median {f:.2f} s  ({frames / f:.0f} frames/s)")
    print(f"ratio ours/floor: {o / f:.2f}x over {args.repeats} runs")


if __name__ == "__main__":
    main()
