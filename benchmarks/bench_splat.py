"""Splat rendering speed: 300k points into 25 poses at 256x256, ours beside open3d's tensor point projection.

Peer: ``open3d.t.geometry.PointCloud.project_to_rgbd_image`` (positions + colours; intrinsics and the extrinsic
camera-from-world ``inv(T_base_cam)`` as tensors), once per pose. Ours: ``render_points`` batched over the 25 poses,
on the same inputs in the same run, as a pure z-buffer (``splat_radius=0``, the same task as open3d's) and with
footprint splats (per-point radii computed once, as the augment stage does, and their cost printed apart), and with
the pull-push hole filling (``method="pullpush"``, the same radii), both with its torch reference kernel and with its C
kernel (``dynarend_data.geometry._pullpush_c``, the CPU default; ``DYNAREND_RENDER_KERNEL`` picks one). Output
check: where both render, the fraction of pixels whose depths agree within 1 mm, and both renders' pixel counts.
On a shared CPU, torch's multi-threaded ops stall when another process holds a core (each op waits for its
threads); ``--threads 1`` shows the single-thread figure, steadier under contention.
Run: .venv/bin/python benchmarks/bench_splat.py [--repeats N] [--points N] [--device cpu|cuda] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def build_inputs(n_points: int) -> tuple[np.ndarray, np.ndarray, Any, np.ndarray]:
    """A fused synthetic keyframe cut to ``n_points``, 256x256 intrinsics and a 25-pose trajectory."""
    from dynarend_data.geometry.orbit import perturbed_trajectory, robust_centroid
    from dynarend_data.geometry.pointcloud import View, fuse_views
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    ep = generate_episode(SynthConfig(seed=0, num_cameras=4, width=400, height=300))
    frames = ep.frames_at(ep.meta.keyframe_events[0].t_ns)
    views = [View(f.depth_m, f.rgb, c.intrinsics, f.T_base_cam, c.name) for c, f in zip(ep.cameras, frames.values())]
    cloud = fuse_views(views, voxel_size=None, drop_flying=False, max_points=n_points, seed=0)
    K, _ = ep.cameras[0].intrinsics.resize_short_edge_center_crop(256)
    center = robust_centroid(cloud.points)
    traj = perturbed_trajectory(frames["front"].T_base_cam, center, rng=np.random.default_rng(0), frames=25)
    return cloud.points, cloud.colors, K, traj.poses


def open3d_render(points: np.ndarray, colors: np.ndarray, K: Any, poses: np.ndarray) -> Callable[[], np.ndarray]:
    """Return a function rendering every pose with open3d (tensors built once, outside the timing)."""
    import open3d as o3d

    from dynarend_data.geometry.se3 import invert

    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(points))
    pc.point.colors = o3d.core.Tensor(colors.astype(np.float32) / 255.0)
    Kt = o3d.core.Tensor(K.K)
    extrinsics = [o3d.core.Tensor(invert(T)) for T in poses]

    def run() -> np.ndarray:
        images = [
            pc.project_to_rgbd_image(K.width, K.height, Kt, ext, depth_scale=1.0, depth_max=100.0) for ext in extrinsics
        ]
        return np.stack([np.asarray(im.depth.as_tensor().numpy())[..., 0] for im in images])

    return run


def with_kernel(kernel: str, fn: Callable[[], Any]) -> Any:
    """Call ``fn`` with ``DYNAREND_RENDER_KERNEL=kernel`` (``torch`` or ``c``), restoring the variable after."""
    from dynarend_data.geometry.splat import RENDER_KERNEL_ENV

    before = os.environ.get(RENDER_KERNEL_ENV)
    os.environ[RENDER_KERNEL_ENV] = kernel
    try:
        return fn()
    finally:
        if before is None:
            del os.environ[RENDER_KERNEL_ENV]
        else:
            os.environ[RENDER_KERNEL_ENV] = before


def timed(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Median wall time of ``repeats`` calls after one warm-up call, and the last result."""
    out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    import torch

    from dynarend_data.geometry.splat import point_radii, render_points

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--points", type=int, default=300_000)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads for ours (0: torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    points, colors, K, poses = build_inputs(args.points)
    F = len(poses)
    peer = open3d_render(points, colors, K, poses)
    t_radii, radii = timed(lambda: point_radii(points), max(1, args.repeats // 2))
    runs: dict[str, Callable[[], Any]] = {
        "peer": peer,
        "zbuf": lambda: render_points(points, colors, K, poses, splat_radius=0.0, device=args.device),
        "splat": lambda: render_points(points, colors, K, poses, splat_radius=radii, device=args.device),
        "pullpush": lambda: with_kernel(
            "torch",
            lambda: render_points(points, colors, K, poses, splat_radius=radii, device=args.device, method="pullpush"),
        ),
    }
    if args.device == "cpu":
        runs["pullpush_c"] = lambda: with_kernel(
            "c", lambda: render_points(points, colors, K, poses, splat_radius=radii, device="cpu", method="pullpush")
        )
    # Interleaved (peer, ours, ours-splat) rounds: on a shared machine the load drifts between blocks of runs, so
    # each round's ratio compares runs made seconds apart; the medians of times and of per-round ratios are printed.
    results = {name: fn() for name, fn in runs.items()}  # warm-up
    times: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.repeats):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            results[name] = fn()
            times[name].append(time.perf_counter() - t0)
    depth_peer, ours, splat = results["peer"], results["zbuf"], results["splat"]
    t_peer, t_zbuf, t_splat = (statistics.median(times[n]) for n in ("peer", "zbuf", "splat"))
    r_zbuf = statistics.median(p / o for p, o in zip(times["peer"], times["zbuf"]))
    r_splat = statistics.median(p / o for p, o in zip(times["peer"], times["splat"]))
    t_pp = statistics.median(times["pullpush"])
    r_pp = statistics.median(p / o for p, o in zip(times["peer"], times["pullpush"]))
    r_pp_splat = statistics.median(s / o for s, o in zip(times["splat"], times["pullpush"]))

    both = (depth_peer > 0) & ours.mask
    agree = float((np.abs(depth_peer - ours.depth)[both] < 1e-3).mean())
    print(
        f"machine: {platform.machine()} {platform.processor() or ''}, torch threads {torch.get_num_threads()}, "
        f"python {platform.python_version()}, device {args.device}"
    )
    print(f"inputs: {len(points)} points, {F} poses, {K.width}x{K.height}; median of {args.repeats} interleaved rounds")
    print(f"open3d project_to_rgbd_image x{F}:   {t_peer * 1e3:7.1f} ms  ({t_peer / F * 1e3:.1f} ms/pose)")
    print(
        f"ours render_points, z-buffer:        {t_zbuf * 1e3:7.1f} ms  ({t_zbuf / F * 1e3:.1f} ms/pose)"
        f"   ratio open3d/ours {r_zbuf:.2f}x (median of per-round ratios)"
    )
    print(
        f"ours render_points, splat (radii):   {t_splat * 1e3:7.1f} ms  ({t_splat / F * 1e3:.1f} ms/pose)"
        f"   ratio open3d/ours {r_splat:.2f}x"
    )
    print(
        f"ours render_points, pull-push torch: {t_pp * 1e3:7.1f} ms  ({t_pp / F * 1e3:.1f} ms/pose)"
        f"   ratio open3d/ours {r_pp:.2f}x; footprint/pull-push {r_pp_splat:.2f}x"
    )
    if "pullpush_c" in times:
        t_c = statistics.median(times["pullpush_c"])
        r_c = statistics.median(p / o for p, o in zip(times["peer"], times["pullpush_c"]))
        r_c_torch = statistics.median(t / o for t, o in zip(times["pullpush"], times["pullpush_c"]))
        cpp, tpp = results["pullpush_c"], results["pullpush"]
        both_pp = cpp.mask & tpp.mask
        drgb = np.abs(cpp.rgb.astype(int) - tpp.rgb).max(-1)[both_pp]
        print(
            f"ours render_points, pull-push (C):   {t_c * 1e3:7.1f} ms  ({t_c / F * 1e3:.1f} ms/pose)"
            f"   ratio open3d/ours {r_c:.2f}x; torch/C {r_c_torch:.2f}x"
        )
        print(
            f"pull-push C vs torch: masks differ on {int((cpp.mask != tpp.mask).sum())} px, rgb max diff "
            f"{int(drgb.max(initial=0))} (off on {int((drgb > 0).sum())} px), depth max diff "
            f"{float(np.abs(cpp.depth - tpp.depth)[both_pp].max(initial=0)):.2e} m"
        )
    print(f"ours point_radii (once per cloud, both splats): {t_radii * 1e3:7.1f} ms")
    print(
        f"equal output (z-buffer): open3d renders {int((depth_peer > 0).sum())} px, ours {int(ours.mask.sum())} px, "
        f"both {int(both.sum())}; depth within 1 mm on {agree * 100:.3f}% of those"
    )
    print(
        f"coverage: footprint {splat.mask.mean() * 100:.1f}%, pull-push {results['pullpush'].mask.mean() * 100:.1f}% "
        f"of pixels (z-buffer {ours.mask.mean() * 100:.1f}%); quality vs truth: tests/geometry/test_splat_pullpush.py"
    )


if __name__ == "__main__":
    main()
