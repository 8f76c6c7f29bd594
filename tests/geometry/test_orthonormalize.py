"""Real numbers (issue 16): rotations stored as float32 or printed with 4 decimals are re-orthonormalised (SVD) within
1e-3 and their deviation returned; beyond that, the clear error naming the matrix. Fusion takes such poses."""

from __future__ import annotations

import numpy as np
import pytest

from dynarend_data.errors import GeometryError
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.pointcloud import View, fuse_views
from dynarend_data.geometry.se3 import (
    ORTHONORMAL_TOL,
    make_transform,
    orthonormality_error,
    orthonormalize,
    orthonormalize_transform,
    random_rotation,
    transform_points,
)


def float32_rotation(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A rotation and its copy as datasets store it: from a float32 quaternion of norm^2 1 + 5.6e-5 turned into a
    matrix without normalising, printed with 4 decimals, read as float32 (``max |R^T R - I|`` ~ 1.1e-4)."""
    R = random_rotation(np.random.default_rng(seed))
    return R, np.round(R * (1.0 + 5.6e-5), 4).astype(np.float32)


def off_by(R: np.ndarray, eps: float) -> np.ndarray:
    """``R`` with its first column scaled by ``1 + eps``: ``max |R^T R - I| = 2 eps + eps^2``."""
    out = R.copy()
    out[:, 0] *= 1.0 + eps
    return out


def test_float32_rotation_is_projected_and_its_deviation_returned():
    R, R32 = float32_rotation()
    measured = float(orthonormality_error(R32))
    assert 1e-4 < measured < ORTHONORMAL_TOL  # the case: over the old 1e-4 tolerance
    out, deviation = orthonormalize(R32, name="R_cam")
    assert out.dtype == np.float64 and deviation == measured
    assert float(orthonormality_error(out)) < 1e-15 and abs(np.linalg.det(out) - 1.0) < 1e-15
    assert np.abs(out - R).max() < 1e-4  # the closest rotation: within the rounding of the input
    # SVD's U V^T is the closest rotation in the Frobenius norm: no rotation near it is closer to the input
    rng = np.random.default_rng(0)
    best = np.linalg.norm(out - R32)
    for _ in range(20):
        w = rng.normal(size=3) * 1e-4
        Wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        near = out @ (np.eye(3) + Wx + Wx @ Wx / 2)
        assert np.linalg.norm(orthonormalize(near)[0] - R32) >= best - 1e-12


def test_batch_deviation_is_the_largest():
    rots = random_rotation(np.random.default_rng(1), 5)
    rots[2] = off_by(rots[2], 2e-4)
    rots[4] = off_by(rots[4], 1e-5)
    out, deviation = orthonormalize(rots)
    assert out.shape == (5, 3, 3)
    assert deviation == pytest.approx(4e-4 + 4e-8, rel=1e-9)
    assert float(orthonormality_error(out).max()) < 1e-15


def test_transform_keeps_its_translation():
    _, R32 = float32_rotation(5)
    T32 = make_transform(R32, [0.1, -0.25, 1.5]).astype(np.float32)
    T, deviation = orthonormalize_transform(T32, name="T_base_cam")
    assert deviation == float(orthonormality_error(T32[:3, :3]))
    np.testing.assert_array_equal(T[:3, 3], np.float32([0.1, -0.25, 1.5]).astype(np.float64))
    assert T[3].tolist() == [0.0, 0.0, 0.0, 1.0] and float(orthonormality_error(T[:3, :3])) < 1e-15


def test_beyond_the_tolerance_is_the_error_naming_the_matrix():
    R = random_rotation(np.random.default_rng(2))
    with pytest.raises(GeometryError) as err:
        orthonormalize_transform(make_transform(off_by(R, 1e-3), [0, 0, 1]), name="T_base_front")
    msg = str(err.value)
    assert msg.startswith("T_base_front rotation: expected a rotation matrix") and "within tol 0.001" in msg
    assert "found max |R^T R - I| = 0.002" in msg


def fusion_views(T: np.ndarray) -> tuple[View, CameraIntrinsics]:
    K = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    depth = np.full((48, 64), 0.8, np.float32)
    rgb = np.zeros((48, 64, 3), np.uint8)
    return View(depth, rgb, K, T, name="front"), K


def test_fusion_takes_a_float32_pose():
    R, R32 = float32_rotation(7)
    T_true = make_transform(R, [0.2, 0.0, 1.2])
    T32 = make_transform(R32, [0.2, 0.0, 1.2]).astype(np.float32)
    view, K = fusion_views(T32)
    cloud = fuse_views([view], workspace=None, voxel_size=None, drop_flying=False)
    v, u = np.mgrid[0:48, 0:64]
    pix = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    truth = transform_points(T_true, K.unproject(pix, np.full(pix.shape[0], 0.8)))
    assert cloud.points.shape == (64 * 48, 3)
    err = np.linalg.norm(cloud.points - truth, axis=1)
    assert err.max() < 2e-4  # the pose's 4-decimal rounding at 0.8 m, no more
    projected = transform_points(orthonormalize_transform(T32)[0], K.unproject(pix, np.full(pix.shape[0], 0.8)))
    assert np.abs(cloud.points - projected).max() < 1e-5  # float32 points of the re-orthonormalised pose


def test_fusion_refuses_a_pose_that_is_no_rotation():
    R = random_rotation(np.random.default_rng(8))
    view, _ = fusion_views(make_transform(off_by(R, 1e-3), [0.0, 0.0, 1.0]))
    with pytest.raises(GeometryError) as err:
        fuse_views([view], workspace=None, voxel_size=None)
    assert str(err.value).startswith("front: T_base_cam rotation: expected a rotation matrix")
    assert "found max |R^T R - I| = 0.002" in str(err.value)


def test_episode_store_reorthonormalises_poses_and_records_the_deviation(tmp_path):
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.geometry.pointcloud import fuse_episode_frame
    from dynarend_data.ingest.store_writer import write_episode
    from dynarend_data.ingest.types import CameraInfo, SourceEpisode, SyncedFrame

    K = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    _, R_front32 = float32_rotation(11)
    _, R_wrist32 = float32_rotation(12)
    T_front32 = make_transform(R_front32, [0.0, 0.0, 1.5]).astype(np.float32)
    T_wrist32 = np.stack([make_transform(R_wrist32, [0.1 * i, 0.0, 1.0]) for i in range(3)]).astype(np.float32)
    T_wrist32[1, :3, :3] = R_wrist32 * np.float32(1.0 + 1e-4)  # frame 1 the furthest off
    depth, rgb = np.full((48, 64), 0.8, np.float32), np.zeros((48, 64, 3), np.uint8)
    frames = [SyncedFrame(t_ns=i + 1, rgb={"front": rgb, "wrist": rgb}, depth_m={"front": depth, "wrist": depth},
                          T_base_cam={"wrist": T_wrist32[i]}) for i in range(3)]
    src = SourceEpisode("f32", "poses.npy", "synthetic", [CameraInfo("front", K, T_front32),
                                                          CameraInfo("wrist", K, None)], [], 3, 10.0, iter(frames))
    manifest = write_episode(src, tmp_path)
    front, wrist = manifest.cameras["front"], manifest.cameras["wrist"]
    assert front.pose_rotation_deviation == float(orthonormality_error(T_front32[:3, :3]))
    assert wrist.pose_rotation_deviation == float(orthonormality_error(T_wrist32[:, :3, :3]).max())
    assert wrist.pose_rotation_deviation == float(orthonormality_error(T_wrist32[1, :3, :3])) > 3e-4
    reader = EpisodeReader(tmp_path / "f32")
    assert reader.manifest.cameras["wrist"].pose_rotation_deviation == wrist.pose_rotation_deviation
    for cam in ("front", "wrist"):
        for i in range(3):
            assert float(orthonormality_error(reader.T_base_cam(cam, i)[:3, :3])) < 1e-14
    np.testing.assert_array_equal(reader.T_base_cam("wrist", 2)[:3, 3], [np.float32(0.2), 0.0, 1.0])
    cloud = fuse_episode_frame(reader, 1, workspace=None, voxel_size=None, drop_flying=False)
    assert cloud.points.shape == (2 * 64 * 48, 3)


def test_episode_store_refuses_a_pose_that_is_no_rotation(tmp_path):
    from dynarend_data.errors import IngestError
    from dynarend_data.ingest.store_writer import write_episode
    from dynarend_data.ingest.types import CameraInfo, SourceEpisode, SyncedFrame

    K = CameraIntrinsics(width=64, height=48, fx=50.0, fy=50.0, cx=31.5, cy=23.5)
    T = make_transform(off_by(np.eye(3), 1e-3), [0.0, 0.0, 1.0])
    frame = SyncedFrame(t_ns=1, rgb={"front": np.zeros((48, 64, 3), np.uint8)})
    src = SourceEpisode("bad", "x", "synthetic", [CameraInfo("front", K, T, has_depth=False)], [], 1, 10.0,
                        iter([frame]))
    with pytest.raises(IngestError) as err:
        write_episode(src, tmp_path)
    assert str(err.value).startswith("camera 'front': T_base_cam rotation: expected a rotation matrix")
    assert "found max |R^T R - I| = 0.002" in str(err.value)
