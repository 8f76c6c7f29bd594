"""Fused point clouds: accuracy against the synthetic ground truth, extrinsics, crop, flying pixels, voxel parity
with open3d, real RGB-D frames, PLY round trip, bad inputs."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import yaml
from pydantic import ValidationError

from dynarend_data.errors import GeometryError
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.pointcloud import (
    DEFAULT_WORKSPACE,
    PointCloud,
    View,
    Workspace,
    backproject,
    flying_pixel_mask,
    fuse_episode_frame,
    fuse_views,
    valid_depth_mask,
    voxel_downsample,
)
from dynarend_data.geometry.se3 import as_transform, invert, transform_points
from dynarend_data.synthetic.config import RealismConfig, SynthConfig
from dynarend_data.synthetic.episode import generate_episode
from dynarend_data.synthetic.scene import make_mesh

T_NS = 2_000_000_000  # an instant at which the wrist camera looks at the table
TABLE_ID = 2


# ------------------------------------------------------------------------------------------------------- fixtures


@dataclass(frozen=True)
class Synth:
    views: dict[str, View]
    object_id: dict[str, np.ndarray]
    truth: o3d.t.geometry.RaycastingScene

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance of each point to the true surface (the scene meshes at T_NS), metres."""
        return self.truth.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, np.float32))).numpy()


@lru_cache(maxsize=2)
def synth(distortion: bool = False) -> Synth:
    """Noise-free 320x240 views of 2 fixed cameras and the wrist camera at one instant, with the true surface."""
    cfg = SynthConfig(width=320, height=240, wrist_camera=True, realism=RealismConfig(distortion=distortion))
    ep = generate_episode(cfg)
    frames = ep.frames_at(T_NS)
    views = {
        c.name: View(frames[c.name].depth_m, frames[c.name].rgb, c.intrinsics, frames[c.name].T_base_cam, c.name)
        for c in ep.cameras
    }
    scene = o3d.t.geometry.RaycastingScene()
    for obj in ep.objects_at(T_NS):  # the meshes the renderer ray-casts, posed as it poses them
        v, f = make_mesh(obj.prim)
        vb = (v.astype(np.float64) @ obj.T_base_obj[:3, :3].T + obj.T_base_obj[:3, 3]).astype(np.float32)
        scene.add_triangles(o3d.core.Tensor(vb), o3d.core.Tensor(f))
    return Synth(views, {k: f.object_id for k, f in frames.items()}, scene)


def o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))


def nn_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point of a to its nearest point of b."""
    return np.asarray(o3d_cloud(a).compute_point_cloud_distance(o3d_cloud(b)))


def voxel_keys(points: np.ndarray, origin: np.ndarray, voxel: float) -> np.ndarray:
    """The voxel of each point for a given grid origin, as one integer (a mean lies in its voxel: unique keys)."""
    c = np.floor((np.asarray(points, np.float64) - origin) / voxel).astype(np.int64)
    return (c[:, 0] * 1_000_003 + c[:, 1]) * 1_000_003 + c[:, 2]


def assert_matches_open3d(cloud: PointCloud, voxel: float) -> PointCloud:
    """voxel_downsample(cloud) has open3d's voxels: same count, each point within 1e-5 m, colours within 1 level."""
    ours = voxel_downsample(cloud, voxel)
    ref = cloud.to_open3d().voxel_down_sample(voxel)
    ref_p, ref_c = np.asarray(ref.points), np.asarray(ref.colors) * 255.0
    assert len(ours) == ref_p.shape[0]
    origin = cloud.points.astype(np.float64).min(axis=0) - voxel / 2  # open3d's grid origin
    k_ours, k_ref = voxel_keys(ours.points, origin, voxel), voxel_keys(ref_p, origin, voxel)
    assert np.unique(k_ours).size == len(ours)
    o, r = np.argsort(k_ours), np.argsort(k_ref)
    np.testing.assert_array_equal(k_ours[o], k_ref[r])  # the same voxel set
    err = np.abs(ours.points[o] - ref_p[r]).max()
    assert err < 1e-5, f"max point difference {err:.3g} m"
    assert np.abs(ours.colors[o].astype(np.float64) - ref_c[r]).max() <= 1.0
    return ours


# ------------------------------------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize("distortion", [False, True], ids=["pinhole", "plumb_bob"])
@pytest.mark.parametrize("voxel", [None, 0.005], ids=["voxel-off", "voxel-5mm"])
def test_fused_points_lie_on_the_true_surface(distortion: bool, voxel: float | None) -> None:
    s = synth(distortion)
    cloud = fuse_views(list(s.views.values()), voxel_size=voxel)
    d = s.distance(cloud.points)
    med, p99 = float(np.median(d)), float(np.percentile(d, 99))
    msg = f"{len(cloud)} points: median {med * 1e3:.5f} mm, p99 {p99 * 1e3:.4f} mm, max {d.max() * 1e3:.3f} mm"
    assert med < 1e-3, msg
    # measured: median 6e-5 mm with or without voxels; p99 1.5e-4 mm without, 0.05 mm with (averaging across edges)
    assert med < 1e-6 and p99 < (1e-6 if voxel is None else 2e-4), msg
    assert len(cloud) > (150_000 if voxel is None else 35_000), msg
    assert DEFAULT_WORKSPACE.contains(cloud.points).all()
    assert cloud.points.dtype == np.float32 and cloud.colors.dtype == np.uint8


def test_colours_come_from_the_registered_pixels_and_views_concatenate_in_order() -> None:
    views = list(synth().views.values())
    parts = [backproject(v.depth_m, v.rgb, v.intrinsics, v.T_base_cam) for v in views]
    for v, (_, cols) in zip(views, parts):
        np.testing.assert_array_equal(cols, v.rgb[valid_depth_mask(v.depth_m)])
    pts, cols = np.vstack([p for p, _ in parts]), np.vstack([c for _, c in parts])
    keep = DEFAULT_WORKSPACE.contains(pts)
    fused = fuse_views(views, voxel_size=None)
    np.testing.assert_array_equal(fused.points, pts[keep])
    np.testing.assert_array_equal(fused.colors, cols[keep])


def _table_points(s: Synth, cam: str, T_base_cam: np.ndarray | None = None) -> np.ndarray:
    v = s.views[cam]
    pts, _ = backproject(v.depth_m, v.rgb, v.intrinsics, v.T_base_cam if T_base_cam is None else T_base_cam)
    return pts[s.object_id[cam][valid_depth_mask(v.depth_m)] == TABLE_ID].astype(np.float64)


def _overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Points of a whose horizontal position is within 5 mm of one of b's (the table area both cameras see)."""
    a2, b2 = a.copy(), b.copy()
    a2[:, 2] = b2[:, 2] = 0.0
    return a[nn_distance(a2, b2) < 0.005]


def _shifted(T: np.ndarray, dz: float = 0.01) -> np.ndarray:
    out = T.copy()
    out[2, 3] += dz
    return out


@pytest.mark.parametrize("cam_a", ["front", "left_shoulder"])
def test_no_double_surface_nearest_neighbour(cam_a: str) -> None:
    # B = the wrist camera, which samples the table densely (~0.5 mm), so nearest-neighbour distance measures the
    # offset between the two surfaces rather than B's pixel spacing
    s = synth()
    a, b = _table_points(s, cam_a), _table_points(s, "wrist")
    a = _overlap(a, b)
    assert len(a) > 1000
    d = nn_distance(a, b)
    assert np.median(d) < 2e-3, f"median NN distance {np.median(d) * 1e3:.3f} mm"
    assert np.median(d) < 1e-3  # measured 0.5 mm
    # control: camera B's pose shifted by 1 cm makes a second table 1 cm above the first, and the check fails
    wrong = _table_points(s, "wrist", _shifted(s.views["wrist"].T_base_cam))
    d_wrong = nn_distance(a, wrong)
    assert np.median(d_wrong) > 5e-3, f"control: median NN distance {np.median(d_wrong) * 1e3:.3f} mm"


def test_no_double_surface_point_to_plane_between_fixed_cameras() -> None:
    # front and left_shoulder both sample the table at 4-6 mm: their nearest-neighbour distance (~2 mm median) is
    # the sampling; the offset along B's surface normal is what a wrong extrinsic changes
    s = synth()
    a, b = _table_points(s, "front"), _table_points(s, "left_shoulder")
    a = _overlap(a, b)

    def point_to_plane(bpts: np.ndarray) -> np.ndarray:
        cb = o3d_cloud(bpts)
        cb.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
        nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(bpts))
        nns.knn_index()
        idx = nns.knn_search(o3d.core.Tensor(a), 1)[0].numpy()[:, 0]
        return np.abs(np.sum((a - bpts[idx]) * np.asarray(cb.normals)[idx], axis=1))

    good, bad = (
        point_to_plane(b),
        point_to_plane(_table_points(s, "left_shoulder", _shifted(s.views["left_shoulder"].T_base_cam))),
    )
    nn = float(np.median(nn_distance(a, b)))
    assert np.median(good) < 1e-5, f"median point-to-plane {np.median(good) * 1e3:.5f} mm (NN median {nn * 1e3:.2f} mm)"
    assert np.median(bad) > 5e-3, f"control: median point-to-plane {np.median(bad) * 1e3:.3f} mm"
    assert nn < 3e-3  # sampling-limited, reported for reference


# --------------------------------------------------------------------------------------------------------- crop


def test_workspace_crop_is_exact() -> None:
    v = synth().views["front"]
    pts, cols = backproject(v.depth_m, v.rgb, v.intrinsics, v.T_base_cam)
    ws = Workspace(x_min=0.0, x_max=0.3, y_min=-0.2, y_max=0.2, z_min=0.74, z_max=0.9)  # cuts through objects
    keep = ws.contains(pts)
    assert 1000 < keep.sum() < len(pts) - 1000
    cloud = fuse_views([v], workspace=ws, voxel_size=None)
    np.testing.assert_array_equal(cloud.points, pts[keep])
    np.testing.assert_array_equal(cloud.colors, cols[keep])
    # bounds equal to a point's coordinate keep it (inclusive); the next float64 above drops it
    p = pts[keep][0]
    at = Workspace(x_min=float(p[0]), x_max=0.3, y_min=-0.2, y_max=0.2, z_min=0.74, z_max=0.9)
    above = Workspace(
        x_min=float(np.nextafter(np.float64(p[0]), 1.0)), x_max=0.3, y_min=-0.2, y_max=0.2, z_min=0.74, z_max=0.9
    )
    for w in (at, above):
        got = fuse_views([v], workspace=w, voxel_size=None).points
        np.testing.assert_array_equal(got, pts[w.contains(pts)])
    assert (pts[at.contains(pts)] == p).all(axis=1).any()
    assert not (pts[above.contains(pts)] == p).all(axis=1).any()
    # no crop at all
    assert len(fuse_views([v], workspace=None, voxel_size=None)) == len(pts)


def test_workspace_model() -> None:
    ws = Workspace()
    assert (ws.x_min, ws.x_max, ws.y_min, ws.y_max, ws.z_min, ws.z_max) == (-0.3, 0.7, -0.5, 0.5, 0.6, 1.6)
    np.testing.assert_allclose(ws.center, [0.2, 0.0, 1.1])
    np.testing.assert_allclose(ws.size, [1.0, 1.0, 1.0])
    pts = np.array([[-0.3, -0.5, 0.6], [0.7, 0.5, 1.6], [0.7000001, 0, 1], [0.2, 0, np.nan]])
    assert ws.contains(pts).tolist() == [True, True, False, False]
    assert Workspace.from_bounds((-1, -1, 0), (1, 1, 2)).upper.tolist() == [1, 1, 2]
    for bad in ({"x_min": 1.0}, {"z_max": float("nan")}, {"y_min": 0.5}, {"w": 1}):
        with pytest.raises(ValidationError):
            Workspace(**bad)
    with pytest.raises(ValidationError):
        ws.x_min = 0.0  # type: ignore[misc]
    assert "x [-0.3, 0.7]" in ws.describe()


# ------------------------------------------------------------------------------------------------ flying pixels


def _step_depth() -> np.ndarray:
    d = np.ones((40, 60), np.float32)
    d[:, 30:] = 1.5
    d[:, 30] = 1.25  # mixed foreground/background values along the step, as sensors produce
    return d


def test_flying_pixel_mask_marks_the_step_and_keeps_the_interior() -> None:
    d = _step_depth()
    d[10, 10] = 0.0  # a hole and a NaN in the flat part: excluded from the window statistics
    d[20, 5] = np.nan
    mask = flying_pixel_mask(d)
    cols = np.flatnonzero(mask.any(axis=0))
    assert cols.tolist() == [29, 30, 31]  # the flying column and its two neighbours
    assert mask[:, 29:32].all()
    assert not mask[10, 10] and not mask[20, 5]
    # a smooth slope (2 % over a 3x3 window) and a constant plane are kept everywhere, image borders included
    slope = np.tile(1.0 + 0.01 * np.arange(60, dtype=np.float32), (40, 1))
    assert not flying_pixel_mask(slope).any()
    strict = flying_pixel_mask(slope, threshold=0.01)  # 2 % > 1 % inside; at the borders the window spans 1 %
    assert strict[:, 1:-1].all() and not strict[:, [0, -1]].any()
    assert not flying_pixel_mask(d, window=1).any()
    with pytest.raises(GeometryError, match="window"):
        flying_pixel_mask(d, window=2)


def test_flying_pixels_are_dropped_before_fusion() -> None:
    d = _step_depth()
    intr = CameraIntrinsics(60, 40, 50.0, 50.0, 29.5, 19.5)
    rgb = np.full((40, 60, 3), 128, np.uint8)
    kept, _ = backproject(d, rgb, intr)
    every, _ = backproject(d, rgb, intr, drop_flying=False)
    assert len(every) == d.size and np.count_nonzero(every[:, 2] == np.float32(1.25)) == 40
    assert not np.any(kept[:, 2] == np.float32(1.25))  # no point floats between the two surfaces
    assert len(kept) == d.size - 3 * 40
    cloud = fuse_views([View(d, rgb, intr, np.eye(4))], workspace=None, voxel_size=None)
    np.testing.assert_array_equal(cloud.points, kept)


# ----------------------------------------------------------------------------------------------- voxel downsampling


def test_voxel_downsample_equals_open3d_on_a_fused_cloud() -> None:
    raw = fuse_views(list(synth().views.values()), voxel_size=None)
    ours = assert_matches_open3d(raw, 0.005)
    # fuse_views' voxel step is the same function
    fused = fuse_views(list(synth().views.values()), voxel_size=0.005)
    np.testing.assert_array_equal(fused.points, ours.points)
    np.testing.assert_array_equal(fused.colors, ours.colors)
    assert_matches_open3d(raw, 0.0123)


def test_voxel_downsample_code_paths_equal_open3d() -> None:
    rng = np.random.default_rng(3)
    pts = (rng.random((20_000, 3)) * [1.0, 0.8, 0.5] - [0.3, 0.4, -0.6]).astype(np.float32)
    cols = rng.integers(0, 256, (20_000, 3)).astype(np.uint8)
    cloud = PointCloud(pts, cols)
    assert_matches_open3d(cloud, 0.05)  # dense lookup table
    assert_matches_open3d(cloud, 0.0004)  # > 2**25 cells: np.unique
    assert_matches_open3d(cloud.select(np.arange(2000)), 1e-8)  # > 2**53 cells: unique integer rows
    # 600 points in one voxel: more than the packed colour sum can hold (514), per-channel sums instead
    crowd = PointCloud(
        np.vstack([pts, np.full((600, 3), 0.1, np.float32) + rng.random((600, 3), np.float32) * 1e-3]),
        np.vstack([cols, np.full((600, 3), 255, np.uint8)]),
    )
    out = assert_matches_open3d(crowd, 0.05)
    assert (out.colors == 255).all(axis=1).any() or out.colors.max() == 255
    # normals: renormalised mean per voxel
    n = rng.normal(size=(20_000, 3))
    with_n = PointCloud(pts, cols, n / np.linalg.norm(n, axis=1, keepdims=True))
    vn = voxel_downsample(with_n, 0.05)
    assert vn.normals is not None and np.allclose(np.linalg.norm(vn.normals, axis=1), 1.0, atol=1e-5)
    with pytest.raises(GeometryError, match="voxel_size"):
        voxel_downsample(cloud, 0.0)


# ------------------------------------------------------------------------------------------------------ real data


def _load_real(root: Path, frame: int) -> tuple[CameraIntrinsics, np.ndarray, np.ndarray, np.ndarray]:
    calib = yaml.safe_load((root / "calib" / f"{frame}.yaml").read_text().replace("%YAML:1.0", ""))
    K = np.array(calib["camera_matrix"]["data"], float).reshape(3, 3)
    T = as_transform(np.vstack([np.array(calib["local_transform"]["data"]).reshape(3, 4), [0, 0, 0, 1]]), tol=1e-5)
    depth_mm = cv2.imread(str(root / "depth" / f"{frame}.png"), cv2.IMREAD_UNCHANGED)
    bgr = cv2.imread(str(root / "rgb" / f"{frame}.jpg"), cv2.IMREAD_COLOR)
    rgb = cv2.resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth_mm.shape[::-1], interpolation=cv2.INTER_AREA)
    return CameraIntrinsics.from_K(K, calib["image_width"], calib["image_height"]), T, depth_mm, rgb


@pytest.mark.parametrize("frame", [17, 154])
def test_real_frames_reproject_to_their_pixels(real_fixtures: Path, frame: int) -> None:
    intr, T_base_cam, depth_mm, rgb = _load_real(real_fixtures / "rtabmap_rgbd", frame)
    depth = depth_mm / 1000.0
    valid = valid_depth_mask(depth, drop_flying=False)
    v, u = np.nonzero(valid)
    assert np.array_equal(valid, depth_mm > 0) and len(u) > 150_000
    # camera frame, float64: reprojection gives the pixel to 1e-6 and z is the stored depth exactly
    p_cam, cols = backproject(depth, rgb, intr, None, drop_flying=False, dtype=np.float64)
    np.testing.assert_array_equal(p_cam[:, 2], depth_mm[v, u] / 1000.0)
    err = np.abs(intr.project(p_cam) - np.stack([u, v], axis=1)).max()
    assert err < 1e-6, f"max reprojection error {err:.3g} px"
    np.testing.assert_array_equal(cols, rgb[v, u])
    # base frame, float64: back through the inverse pose
    p_base, _ = backproject(depth, rgb, intr, T_base_cam, drop_flying=False, dtype=np.float64)
    back = transform_points(invert(T_base_cam), p_base)
    assert np.abs(intr.project(back) - np.stack([u, v], axis=1)).max() < 1e-6
    assert np.abs(back[:, 2] - depth_mm[v, u] / 1000.0).max() < 1e-12
    # the float32 default: z exact in the camera frame, pixels to ~1e-4 px
    p32, _ = backproject(depth, rgb, intr, None, drop_flying=False)
    np.testing.assert_array_equal(p32[:, 2], (depth_mm[v, u] / 1000.0).astype(np.float32))
    assert np.abs(intr.project(p32) - np.stack([u, v], axis=1)).max() < 1e-3
    # flying pixels on real depth edges: a few percent, never the bulk
    n_fly = int(flying_pixel_mask(depth).sum())
    assert 0.001 * len(u) < n_fly < 0.1 * len(u)


# -------------------------------------------------------------------------------------------------------- PLY I/O


def test_ply_round_trip(tmp_path: Path) -> None:
    cloud = fuse_views(list(synth().views.values()))
    path = cloud.save_ply(tmp_path / "kf" / "cloud.ply")
    assert sorted(p.name for p in path.parent.iterdir()) == ["cloud.ply"]  # written atomically, nothing left over
    back = PointCloud.load_ply(path)
    np.testing.assert_array_equal(back.points, cloud.points)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    assert back.normals is None and len(back) == len(cloud)
    legacy = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(legacy.points), cloud.points.astype(np.float64))
    np.testing.assert_array_equal(np.rint(np.asarray(legacy.colors) * 255).astype(np.uint8), cloud.colors)
    # normals, and replacing an existing file
    n = np.tile(np.array([[0.0, 0.0, 1.0]], np.float32), (len(cloud), 1))
    PointCloud(cloud.points, cloud.colors, n).save_ply(path)
    with_n = PointCloud.load_ply(path)
    assert with_n.normals is not None
    np.testing.assert_array_equal(with_n.normals, n)
    # a PLY written by open3d's legacy writer (float64 points, float colours) reads back exactly too
    o3d.io.write_point_cloud(str(tmp_path / "legacy.ply"), cloud.to_open3d())
    leg = PointCloud.load_ply(tmp_path / "legacy.ply")
    np.testing.assert_array_equal(leg.points, cloud.points)
    np.testing.assert_array_equal(leg.colors, cloud.colors)


def test_ply_errors(tmp_path: Path) -> None:
    cloud = PointCloud(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8))
    with pytest.raises(GeometryError, match=r"\.ply"):
        cloud.save_ply(tmp_path / "cloud.txt")
    with pytest.raises(GeometryError, match="empty"):
        PointCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)).save_ply(tmp_path / "e.ply")
    with pytest.raises(GeometryError, match="no such"):
        PointCloud.load_ply(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply file")
    with pytest.raises(GeometryError, match="not a PLY"):
        PointCloud.load_ply(tmp_path / "junk.ply")
    with pytest.raises(GeometryError, match="colors"):
        PointCloud(np.zeros((2, 3), np.float32), np.zeros((3, 3), np.uint8))
    with pytest.raises(GeometryError, match="points"):
        PointCloud(np.zeros((2, 2), np.float32), np.zeros((2, 3), np.uint8))


# --------------------------------------------------------------------------------------------- options, backends


def test_outlier_removal_and_max_points() -> None:
    s = synth()
    front = s.views["front"]
    spiky = front.depth_m.copy()
    rng = np.random.default_rng(0)
    table = np.flatnonzero((s.object_id["front"] == TABLE_ID).reshape(-1))
    spikes = rng.choice(table, 30, replace=False)
    spiky.reshape(-1)[spikes] *= 0.85  # isolated points floating above the table
    views = [View(spiky, front.rgb, front.intrinsics, front.T_base_cam, "front")]
    plain = fuse_views(views, drop_flying=False)
    far = int((s.distance(plain.points) > 0.01).sum())
    assert far >= 20
    cleaned = fuse_views(views, drop_flying=False, outlier_removal=(20, 2.0))
    assert (s.distance(cleaned.points) > 0.01).sum() == 0 and len(cleaned) > 0.9 * len(plain)
    capped = fuse_views(views, max_points=5000, seed=1)
    assert len(capped) == 5000 and capped.points.dtype == np.float32
    again = fuse_views(views, max_points=5000, seed=1)
    np.testing.assert_array_equal(capped.points, again.points)
    full = fuse_views(views)
    assert set(map(tuple, capped.points.tolist())) <= set(map(tuple, full.points.tolist()))


def test_torch_backend_matches_numpy() -> None:
    pytest.importorskip("torch")
    views = list(synth().views.values())
    for drop_flying in (False, True):
        a = fuse_views(views, drop_flying=drop_flying)
        b = fuse_views(views, drop_flying=drop_flying, backend="torch", device="cpu")
        assert abs(len(a) - len(b)) <= 0.001 * len(a), (len(a), len(b))
        d = nn_distance(b.points, a.points)
        assert np.percentile(d, 99.9) < 1e-5 and d.max() < 0.005
    raw_a = fuse_views(views, voxel_size=None, drop_flying=False)
    raw_b = fuse_views(views, voxel_size=None, drop_flying=False, backend="torch")
    assert len(raw_a) == len(raw_b) and np.abs(raw_a.points - raw_b.points).max() < 1e-5
    np.testing.assert_array_equal(raw_a.colors, raw_b.colors)


def test_imports_stay_lazy() -> None:
    code = (
        "import sys\n"
        "import numpy as np\n"
        "from dynarend_data.geometry import pointcloud as pc\n"
        "from dynarend_data.geometry.cameras import CameraIntrinsics\n"
        "assert not {'torch', 'open3d', 'cv2'} & set(sys.modules), 'heavy import at module import'\n"
        "d = np.ones((8, 8), np.float32)\n"
        "c = pc.fuse_views([(d, np.zeros((8, 8, 3), np.uint8), CameraIntrinsics(8, 8, 8, 8, 3.5, 3.5), np.eye(4))],\n"
        "                  workspace=None)\n"
        "assert len(c) == 64, len(c)\n"
        "assert 'torch' not in sys.modules, 'torch imported on the numpy path'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


# ----------------------------------------------------------------------------------------------------- bad inputs


def _view(**kw: object) -> View:
    v = synth().views["front"]
    args = {"depth_m": v.depth_m, "rgb": v.rgb, "intrinsics": v.intrinsics, "T_base_cam": v.T_base_cam, "name": "front"}
    args.update(kw)
    return View(**args)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("kwargs", "view_kw", "match"),
    [
        ({}, {"depth_m": np.zeros((0, 0), np.float32)}, r"front: depth is empty"),
        ({}, {"depth_m": np.full((240, 320), np.nan, np.float32)}, r"front: depth has no valid pixel.*NaN"),
        ({}, {"depth_m": np.zeros((240, 320), np.float32)}, r"front: depth has no valid pixel"),
        ({"max_depth": 0.1}, {}, r"no valid pixel.*max_depth"),
        ({}, {"depth_m": np.ones((240, 320), np.uint16)}, r"expected float metres, found uint16"),
        ({}, {"depth_m": np.ones((120, 160), np.float32)}, r"depth: expected shape \(240, 320\)"),
        ({}, {"rgb": np.zeros((240, 320), np.uint8)}, r"front: rgb: expected"),
        ({}, {"T_base_cam": np.diag([1.0, 1.0, 2.0, 1.0])}, r"front: T_base_cam"),
        ({"workspace": Workspace(x_min=5, x_max=6)}, {}, r"empty after cropping to the workspace x \[5, 6\].*front"),
        ({"voxel_size": -1.0}, {}, r"voxel_size"),
        ({"voxel_size": float("nan")}, {}, r"voxel_size"),
        ({"outlier_removal": (0, 2.0)}, {}, r"nb_neighbors"),
        ({"outlier_removal": 3}, {}, r"outlier_removal"),
        ({"max_points": 0}, {}, r"max_points"),
        ({"backend": "jax"}, {}, r"backend"),
        ({"backend": "numpy", "device": "cuda"}, {}, r"CPU only"),
        ({"flying_window": 4}, {}, r"window"),
    ],
)
def test_bad_inputs_raise_augment_error(kwargs: dict, view_kw: dict, match: str) -> None:
    with pytest.raises(GeometryError, match=match):
        fuse_views([_view(**view_kw)], **kwargs)


def test_bad_inputs_more() -> None:
    with pytest.raises(GeometryError, match="at least one"):
        fuse_views([])
    with pytest.raises(GeometryError, match="View or a"):
        fuse_views([(1, 2)])  # type: ignore[list-item]
    d = np.full((240, 320), np.nan, np.float32)
    with pytest.raises(GeometryError, match="no valid pixel"):
        backproject(d, np.zeros((240, 320, 3), np.uint8), synth().views["front"].intrinsics)
    # NaN pixels among valid ones are simply skipped
    v = synth().views["front"]
    holes = v.depth_m.copy()
    holes[:100] = np.nan
    pts, _ = backproject(holes, v.rgb, v.intrinsics, v.T_base_cam, drop_flying=False)
    assert np.isfinite(pts).all() and len(pts) == int((holes > 0).sum())


def test_cuda_unavailable_is_a_clear_error() -> None:
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    with pytest.raises(GeometryError, match="CUDA is not available"):
        fuse_views([_view()], device="cuda")


# --------------------------------------------------------------------------------------------- stored episodes


def test_fuse_episode_frame_reads_a_stored_episode(tmp_path: Path) -> None:
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.ingest.store_writer import write_episode
    from dynarend_data.ingest.types import CameraInfo, SourceEpisode, StreamReport, SyncedFrame
    from dynarend_data.synthetic.robot import JOINT_NAMES

    ep = generate_episode(
        SynthConfig(duration_s=2, width=160, height=120, wrist_camera=True, camera_rate_hz=10, robot_rate_hz=10)
    )
    cams = [CameraInfo(c.name, c.intrinsics, c.T_base_cam) for c in ep.cameras]
    frames = []
    for t in (0, T_NS // 2):
        views = ep.frames_at(t)
        s = ep.robot_state_at(t)
        frames.append(
            SyncedFrame(
                t_ns=t,
                rgb={c: v.rgb for c, v in views.items()},
                depth_m={c: v.depth_m for c, v in views.items()},
                T_base_cam={c.name: views[c.name].T_base_cam for c in cams if c.moving},
                joint_pos=s["joint_pos"],
                joint_vel=s["joint_vel"],
                ee_pose=s["ee_pose"],
                gripper_open=bool(s["gripper_open"]),
            )
        )
    src = SourceEpisode(
        episode_id="ep0",
        source_path="/recordings/synth.bag",
        source_kind="synthetic",
        cameras=cams,
        joint_names=list(JOINT_NAMES),
        frame_count=2,
        frame_rate_hz=10.0,
        frames=iter(frames),
        instruction="put the cube on the plate",
        sync={c.name: StreamReport(2, 2, 0, 0.0, 0.0) for c in cams},
    )
    write_episode(src, tmp_path / "episodes")
    reader = EpisodeReader(tmp_path / "episodes" / "ep0")
    cloud = fuse_episode_frame(reader, 1)
    views = [
        View(reader.depth_m(c, 1), reader.rgb(c, 1), reader.intrinsics(c), reader.T_base_cam(c, 1), c)
        for c in reader.cameras
    ]
    same = fuse_views(views)
    np.testing.assert_array_equal(cloud.points, same.points)
    # millimetre depth quantisation: still well under a millimetre from the true surface
    scene = o3d.t.geometry.RaycastingScene()
    for obj in ep.objects_at(T_NS // 2):
        v, f = make_mesh(obj.prim)
        vb = (v.astype(np.float64) @ obj.T_base_obj[:3, :3].T + obj.T_base_obj[:3, 3]).astype(np.float32)
        scene.add_triangles(o3d.core.Tensor(vb), o3d.core.Tensor(f))
    d = scene.compute_distance(o3d.core.Tensor(cloud.points)).numpy()
    assert np.median(d) < 1e-3, f"median {np.median(d) * 1e3:.3f} mm"
    front_only = fuse_episode_frame(reader, 1, cameras=["front"], voxel_size=None)
    assert len(front_only) < len(fuse_episode_frame(reader, 1, voxel_size=None))
    with pytest.raises(GeometryError, match="nope"):
        fuse_episode_frame(reader, 1, cameras=["nope"])
