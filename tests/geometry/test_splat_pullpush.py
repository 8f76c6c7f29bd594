"""render_points(method="pullpush"): quality against the synthetic generator's exact render, beside the footprint.

The quality bars run the torch reference here; tests/geometry/test_pullpush_c.py runs the same bars with the C kernel
(the CPU default), so each path is checked against the truth once.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from dynarend_data.errors import GeometryError
from dynarend_data.geometry.orbit import perturbed_trajectory
from dynarend_data.geometry.splat import RENDER_KERNEL_ENV, render_points

from .test_splat import DEPTH_AGREE_M, K64, Scene, _metrics, _one_torch_thread, _plane, _truth  # noqa: F401
from .test_splat import scene as scene


@pytest.fixture
def torch_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    """Render the pull-push with the torch reference in this test."""
    monkeypatch.setenv(RENDER_KERNEL_ENV, "torch")


def _trajectory_metrics(s: Scene, method: str) -> dict[str, float]:
    tr = perturbed_trajectory(s.base["front"], s.center, rng=np.random.default_rng(3), max_angle_deg=30.0)
    poses = tr.poses[::3]  # 9 of the 25 poses, the largest offsets included
    res = render_points(s.points, s.colors, s.K, poses, splat_radius=s.radii, device="cpu", method=method)
    rows = [_metrics(res, k, _truth(s, T)) for k, T in enumerate(poses)]
    out = {f"mean_{key}": float(np.mean([r[key] for r in rows])) for key in ("psnr", "precision", "coverage")}
    out |= {f"worst_{key}": float(min(r[key] for r in rows)) for key in ("psnr", "precision", "coverage")}
    return out


@pytest.mark.usefixtures("torch_kernel")
def test_quality_against_truth_both_methods(scene: Scene) -> None:
    foot = _trajectory_metrics(scene, "footprint")
    pull = _trajectory_metrics(scene, "pullpush")
    print(f"\nfootprint {foot}\npullpush  {pull}")
    # Measured 2026-12-19: footprint PSNR mean 34.36 dB (worst 33.07), pull-push 34.32 dB (worst 33.04); precision
    # 0.998 / 0.999 (worst 0.996 / 0.994); coverage 0.922 / 0.951. Before the sample-position blend, the 4-parent
    # closing and the radius tolerances: pull-push 33.85 dB, coverage 0.935.
    assert foot["mean_psnr"] >= 33.5 and foot["worst_precision"] >= 0.99
    assert pull["mean_psnr"] >= foot["mean_psnr"] - 0.3  # the bar
    assert pull["worst_psnr"] >= 32.5
    assert pull["worst_precision"] >= 0.99 and pull["mean_precision"] >= foot["mean_precision"] - 0.001
    assert pull["mean_coverage"] >= foot["mean_coverage"] + 0.01


@pytest.mark.usefixtures("torch_kernel")
@pytest.mark.parametrize(("base", "foot_max", "pull_max"), [("front", 0.02, 0.003), ("left_shoulder", 0.02, 0.03)])
def test_close_up_hole_fraction_both_methods(scene: Scene, base: str, foot_max: float, pull_max: float) -> None:
    T = scene.base[base].copy()
    T[:3, 3] = scene.center + 0.5 * (T[:3, 3] - scene.center)  # half the distance: the cloud is 2x sparser
    truth = _truth(scene, T)
    objects = (truth.object_id >= 3) & (truth.object_id < 50)
    inside = cv2.erode(objects.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool) & truth.seen

    def holes(method: str) -> float:
        res = render_points(
            scene.points, scene.colors, scene.K, T, splat_radius=scene.radii, device="cpu", method=method
        )
        right = res.mask[0] & (np.abs(res.depth[0] - truth.depth) < DEPTH_AGREE_M)
        return float((inside & ~right).sum() / inside.sum())

    foot, pull = holes("footprint"), holes("pullpush")
    print(f"\n{base} close-up hole fraction: footprint {foot:.4f}, pullpush {pull:.4f}")
    # Measured 2026-12-19: front 0.0089 / 0.0007, left_shoulder 0.0112 / 0.0202 (before the 4-parent closing and the
    # radius tolerances: 0.0559 / 0.2566). From the left shoulder the pull-push still leaves 1.8x the footprint's
    # holes: the outline trim around single pixels of the surface behind (seen through the gaps of the cylinder and
    # the cube at a grazing angle) that neither the closing nor the replace test removed.
    assert foot < foot_max and pull < pull_max


def test_pullpush_batched_equals_one_pose_at_a_time(scene: Scene) -> None:
    tr = perturbed_trajectory(scene.base["front"], scene.center, rng=np.random.default_rng(5), frames=5)
    poses = np.concatenate([tr.poses, scene.base["left_shoulder"][None]])
    for radius in (scene.radii, "auto"):
        batch = render_points(scene.points, scene.colors, scene.K, poses, splat_radius=radius, method="pullpush")
        singles = [
            render_points(scene.points, scene.colors, scene.K, T, splat_radius=radius, method="pullpush") for T in poses
        ]
        for field in ("mask", "depth", "rgb"):
            np.testing.assert_array_equal(getattr(batch, field), np.concatenate([getattr(o, field) for o in singles]))


def test_pullpush_fills_the_near_plane_and_keeps_the_far_one_behind() -> None:
    near_p, near_c = _plane(1.0, 0.03, 0.3, (255, 0, 0))  # sparse: gaps of ~1.8 px between its points
    far_p, far_c = _plane(2.0, 0.01, 0.8, (0, 0, 255))
    pts, cols = np.concatenate([far_p, near_p]), np.concatenate([far_c, near_c])
    inner = np.zeros((64, 64), bool)
    inner[16:48, 16:48] = True
    for radius in (0.025, "auto"):
        res = render_points(pts, cols, K64, np.eye(4), splat_radius=radius, device="cpu", method="pullpush")
        m = res.mask[0] & inner
        assert m.sum() >= 0.95 * inner.sum()  # measured 0.972 with r = 0.025 (the outline trim drops a few)
        np.testing.assert_allclose(res.depth[0][m], 1.0, atol=1e-5)
        assert (res.rgb[0][m][:, 0] >= 250).all() and (res.rgb[0][m][:, 2] <= 5).all()
        far = res.depth[0] > 1.5
        assert far[10:12, 10:54].all()  # between the outlines the far plane is drawn, not the near one grown
    zbuf = render_points(pts, cols, K64, np.eye(4), splat_radius=0.0, device="cpu", method="pullpush")
    plain = render_points(pts, cols, K64, np.eye(4), splat_radius=0.0, device="cpu")
    np.testing.assert_array_equal(zbuf.depth, plain.depth)  # radius 0: the same pure z-buffer
    with pytest.raises(GeometryError, match="method"):
        render_points(pts, cols, K64, np.eye(4), method="disc")  # type: ignore[arg-type]


def test_pullpush_cuda_matches_cpu(scene: Scene) -> None:
    import torch

    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    poses = perturbed_trajectory(scene.base["front"], scene.center, rng=np.random.default_rng(2), frames=9).poses
    cpu = render_points(scene.points, scene.colors, scene.K, poses, device="cpu", method="pullpush")
    gpu = render_points(scene.points, scene.colors, scene.K, poses, device="cuda", method="pullpush")
    assert (cpu.mask == gpu.mask).mean() > 0.999
    same = cpu.mask & gpu.mask
    assert (np.abs(cpu.depth - gpu.depth)[same] < 1e-4).mean() > 0.999
    assert (np.abs(cpu.rgb.astype(int) - gpu.rgb)[same] <= 1).mean() > 0.999
