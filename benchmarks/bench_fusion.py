"""Point-cloud fusion speed: ours (`fuse_views`) beside open3d on the same 4 RGB-D views, in one run.

Inputs: one instant of a synthetic episode, 4 fixed cameras at 640x480 (`SynthConfig(width=640, height=480,
num_cameras=4)`), noise-free depth.

- ours: `dynarend_data.geometry.pointcloud.fuse_views(views, workspace=Workspace(), voxel_size=0.005,
  drop_flying=False)`: back-project every view, crop to the workspace, average per 5 mm voxel.
- open3d: per view `RGBDImage.create_from_color_and_depth(depth_scale=1, depth_trunc=1e6,
  convert_rgb_to_intensity=False)` + `PointCloud.create_from_rgbd_image(rgbd, K, extrinsic=T_cam_base)`, the clouds
  summed, then `crop(AxisAlignedBoundingBox)` and `voxel_down_sample(0.005)`.

Flying-pixel removal is off for the comparison (open3d has none); its cost is timed separately. The two are run
alternately, `--repeats` times each, so that load from other processes hits both alike; the script prints the
median (and min) of each, the ratio of the medians, and checks that the outputs agree: voxel count within 1 %
and every open3d point within half a voxel of one of ours (median and maximum distance printed).

Run: .venv/bin/python benchmarks/bench_fusion.py [--repeats N] [--voxel 0.005]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np


def make_views(width: int, height: int, num_cameras: int) -> list:
    from dynarend_data.geometry.pointcloud import View
    from dynarend_data.synthetic.config import SynthConfig
    from dynarend_data.synthetic.episode import generate_episode

    ep = generate_episode(SynthConfig(width=width, height=height, num_cameras=num_cameras))
    frames = ep.frames_at(2_000_000_000)
    return [
        View(frames[c.name].depth_m, frames[c.name].rgb, c.intrinsics, frames[c.name].T_base_cam, c.name)
        for c in ep.cameras
    ]


def open3d_fuse(views: list, lower: np.ndarray, upper: np.ndarray, voxel: float):
    import open3d as o3d

    from dynarend_data.geometry.se3 import invert

    acc = o3d.geometry.PointCloud()
    for v in views:
        K = v.intrinsics
        pinhole = o3d.camera.PinholeCameraIntrinsic(K.width, K.height, K.fx, K.fy, K.cx, K.cy)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(v.rgb),
            o3d.geometry.Image(v.depth_m),
            depth_scale=1.0,
            depth_trunc=1e6,
            convert_rgb_to_intensity=False,
        )
        acc += o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, pinhole, invert(v.T_base_cam))
    acc = acc.crop(o3d.geometry.AxisAlignedBoundingBox(lower, upper))
    return acc.voxel_down_sample(voxel)


def main() -> None:
    import open3d as o3d

    from dynarend_data.geometry.pointcloud import PointCloud, Workspace, fuse_views

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--voxel", type=float, default=0.005)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--cameras", type=int, default=4)
    args = parser.parse_args()

    views = make_views(args.width, args.height, args.cameras)
    ws = Workspace()
    n_px = sum(v.depth_m.size for v in views)

    def ours() -> PointCloud:
        return fuse_views(views, workspace=ws, voxel_size=args.voxel, drop_flying=False)

    def ours_flying() -> PointCloud:
        return fuse_views(views, workspace=ws, voxel_size=args.voxel, drop_flying=True)

    def peer() -> object:  # an open3d cloud
        return open3d_fuse(views, ws.lower, ws.upper, args.voxel)

    ours(), peer(), ours_flying()  # warm-up: caches, lazy imports, thread pools
    t_ours: list[float] = []
    t_peer: list[float] = []
    t_fly: list[float] = []
    for _ in range(args.repeats):
        for fn, acc in ((ours, t_ours), (peer, t_peer), (ours_flying, t_fly)):
            t0 = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t0)

    a, b = ours(), peer()
    ref = np.asarray(b.points)
    n_ours, n_ref = len(a), ref.shape[0]
    # every open3d point against its nearest point of ours
    dist = np.asarray(
        o3d.geometry.PointCloud(o3d.utility.Vector3dVector(ref)).compute_point_cloud_distance(a.to_open3d())
    )
    count_ok = abs(n_ours - n_ref) <= 0.01 * n_ref
    dist_ok = bool(dist.max() <= 0.5 * args.voxel)

    med_o, med_p, med_f = (statistics.median(t) * 1e3 for t in (t_ours, t_peer, t_fly))
    print(
        f"fusion: {args.cameras} views {args.width}x{args.height} ({n_px} px), crop to the RLBench workspace, "
        f"{args.voxel * 1e3:g} mm voxels; median of {args.repeats} (min in brackets)"
    )
    print(
        f"  host: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"load average {os.getloadavg()[0]:.2f}, open3d {o3d.__version__}"
    )
    print(f"  ours   (fuse_views, no flying-pixel test) {med_o:8.1f} ms  ({min(t_ours) * 1e3:.1f})  -> {n_ours} points")
    print(
        f"  open3d (create_from_rgbd_image + crop + voxel_down_sample) {med_p:8.1f} ms  ({min(t_peer) * 1e3:.1f})"
        f"  -> {n_ref} points"
    )
    print(f"  ratio  open3d / ours {med_p / med_o:.2f}x (medians), {min(t_peer) / min(t_ours):.2f}x (mins)")
    print(f"  ours with the flying-pixel test {med_f:8.1f} ms  ({min(t_fly) * 1e3:.1f})")
    print(
        f"  equal output: voxel count {n_ours} vs {n_ref} ({100 * (n_ours - n_ref) / n_ref:+.3f} %, "
        f"{'ok' if count_ok else 'FAIL'}), open3d point to nearest of ours: median {np.median(dist) * 1e6:.3f} um, "
        f"max {dist.max() * 1e6:.3f} um ({'ok' if dist_ok else 'FAIL'}, limit half a voxel)"
    )
    if not (count_ok and dist_ok):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
