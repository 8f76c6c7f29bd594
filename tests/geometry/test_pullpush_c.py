"""The C kernel of render_points(method="pullpush") on the CPU: built, equal to the torch reference, same quality.

The torch path (``DYNAREND_RENDER_KERNEL=torch``) is the reference; the C path ports it operation by operation, in the
same float32 order where it is known (the projection as torch's ``baddbmm``: ``((b + a0 x) + a1 y) + a2 z``), so the
z-buffer, the masks and the depths are the same; torch's bilinear and vectorised exp kernels round a few colours
differently by an ulp, which moves a rounded channel by one level now and then.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from c_extensions import assert_built_and_fresh

from dynarend_data.errors import GeometryError
from dynarend_data.geometry.cameras import CameraIntrinsics
from dynarend_data.geometry.orbit import perturbed_trajectory
from dynarend_data.geometry.splat import RENDER_KERNEL_ENV, SplatResult, render_points

from . import test_splat_pullpush as reference
from .test_splat import K64, Scene, _one_torch_thread, _plane  # noqa: F401
from .test_splat import scene as scene


@pytest.fixture
def c_kernel(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Render with the C kernel (an error if it is not built) in this test."""
    monkeypatch.setenv(RENDER_KERNEL_ENV, "c")
    yield


def _both(monkeypatch: pytest.MonkeyPatch, *args: Any, **kw: Any) -> tuple[SplatResult, SplatResult]:
    """The same render with the torch reference and with the C kernel."""
    kw = {"device": "cpu", "method": "pullpush"} | kw
    monkeypatch.setenv(RENDER_KERNEL_ENV, "torch")
    ref = render_points(*args, **kw)
    monkeypatch.setenv(RENDER_KERNEL_ENV, "c")
    out = render_points(*args, **kw)
    monkeypatch.delenv(RENDER_KERNEL_ENV)
    return ref, out


def _differences(ref: SplatResult, out: SplatResult) -> dict[str, float]:
    """Fractions of pixels that differ: mask (of all), rgb by more than a level or at all and depth by more than 1e-5
    relative (of those both render)."""
    assert out.rgb.shape == ref.rgb.shape and out.rgb.dtype == np.uint8
    assert out.depth.dtype == np.float32 and out.mask.dtype == np.bool_
    assert not out.rgb[~out.mask].any() and not out.depth[~out.mask].any()  # nothing outside the mask
    both = ref.mask & out.mask
    drgb = np.abs(ref.rgb.astype(int) - out.rgb).max(-1)[both]
    rel = np.abs(ref.depth - out.depth)[both] / ref.depth[both]
    n = max(int(both.sum()), 1)
    return {
        "mask": float((ref.mask != out.mask).mean()),
        "rgb_gt1": float((drgb > 1).sum() / n),
        "rgb_ne": float((drgb > 0).sum() / n),
        "rgb_max": float(drgb.max(initial=0)),
        "depth": float((rel > 1e-5).sum() / n),
        "rendered": float(ref.mask.mean()),
    }


def test_the_extension_is_built_and_used_by_default(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    from dynarend_data.geometry import (
        _pullpush_c,  # type: ignore[attr-defined]  # fails when the build is missing
        splat,
    )

    assert_built_and_fresh(_pullpush_c, Path(splat.__file__).with_name("_pullpush_c.c"))
    monkeypatch.delenv(RENDER_KERNEL_ENV, raising=False)
    assert splat._c_kernel() is _pullpush_c
    monkeypatch.setenv(RENDER_KERNEL_ENV, "torch")
    assert splat._c_kernel() is None
    cpu = torch.device("cpu")
    assert splat._c_kernel_wanted(0.01, True, cpu, 8.0) and not splat._c_kernel_wanted(0.0, True, cpu, 8.0)
    assert not splat._c_kernel_wanted(0.01, False, cpu, 8.0)  # the footprint splat has no C kernel
    assert not splat._c_kernel_wanted(0.01, True, cpu, 1e5)  # 18 pyramid levels: the torch code
    monkeypatch.setenv(RENDER_KERNEL_ENV, "fast")
    with pytest.raises(GeometryError, match=f"{RENDER_KERNEL_ENV}: expected 'auto', 'c' or 'torch', found 'fast'"):
        render_points(np.zeros((1, 3)), np.zeros((1, 3), np.uint8), K64, np.eye(4), method="pullpush")


def test_bad_buffers_are_refused() -> None:
    from dynarend_data.geometry import _pullpush_c  # type: ignore[attr-defined]

    x = np.zeros(4, np.float32)
    rec = np.zeros((4, 8), np.float32)
    mats = np.zeros((1, 3, 4), np.float32)
    rgb, depth, mask = np.zeros((1, 8, 8, 3), np.uint8), np.zeros((1, 8, 8), np.float32), np.zeros((1, 8, 8), bool)
    args = (x, x, x, rec, mats, rgb, depth, mask, 8, 8, 100.0, 1e-3, -1.0, 8.0, 4, 1, 1)
    _pullpush_c.render(*args, 0, 1)
    with pytest.raises(ValueError, match="records: expected 128 bytes, found 96"):
        _pullpush_c.render(x, x, x, rec[:3], *args[4:], 0, 1)
    with pytest.raises(ValueError, match="out_depth: expected 256 bytes, found 252"):
        _pullpush_c.render(*args[:6], depth.reshape(-1)[1:], *args[7:], 0, 1)
    with pytest.raises(ValueError, match="f1 2"):
        _pullpush_c.render(*args, 0, 2)
    cols = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 255]], np.uint8)
    _pullpush_c.records(x + 1, x + 2, x + 3, x + 4, cols, rec, 0, 4)
    np.testing.assert_array_equal(rec[:, :4], np.tile([1.0, 2.0, 3.0, 4.0], (4, 1)))
    np.testing.assert_array_equal(rec[:, 4:5].view(np.uint8), np.pad(cols, ((0, 0), (0, 1))))
    assert not rec[:, 5:].any()
    with pytest.raises(ValueError, match="colors: expected 12 bytes, found 9"):
        _pullpush_c.records(x, x, x, x, cols[:3], rec, 0, 4)


def test_c_equals_torch_on_the_synthetic_cloud(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    """Measured 2026-12-20, 9 poses of a 30-degree trajectory and a close-up at 256x256 (68 % of the pixels
    rendered): identical masks, rgb within one level (0.0007 % of the pixels off by one), depth within 1e-5 relative
    everywhere; with ``depth_tolerance=0.01`` (0.0005 %) and without blend or trim (0.0004 %) alike."""
    tr = perturbed_trajectory(scene.base["front"], scene.center, rng=np.random.default_rng(3), max_angle_deg=30.0)
    close = scene.base["left_shoulder"].copy()
    close[:3, 3] = scene.center + 0.5 * (close[:3, 3] - scene.center)
    poses = np.concatenate([tr.poses[::3], close[None]])
    for kw in ({}, {"depth_tolerance": 0.01}, {"blend": False, "trim_boundary": False}):
        ref, out = _both(monkeypatch, scene.points, scene.colors, scene.K, poses, splat_radius=scene.radii, **kw)
        d = _differences(ref, out)
        print(kw, d)
        assert d["rendered"] > 0.3
        assert d["mask"] == 0.0 and d["rgb_max"] <= 1 and d["depth"] == 0.0, (kw, d)


def _random_cloud(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A jittered far wall, a sparse near square in front of it, uniform clutter, and points behind the camera and
    outside the image."""
    g = np.stack(np.meshgrid(np.linspace(-4.0, 4.0, 200), np.linspace(-2.5, 2.5, 130)), -1).reshape(-1, 2)
    wall = np.c_[g + rng.normal(0, 0.004, g.shape), 3.0 + rng.normal(0, 0.01, len(g))]
    s = np.stack(np.meshgrid(np.linspace(-0.3, 0.3, 25), np.linspace(-0.3, 0.3, 25)), -1).reshape(-1, 2)
    square = np.c_[s, np.full(len(s), 1.5)]
    clutter = rng.uniform([-2, -1.5, 0.2], [2, 1.5, 4], (n, 3))
    behind = rng.uniform([-1, -1, -2], [1, 1, 1e-3], (200, 3))  # z <= near: dropped
    outside = rng.uniform([5, 5, 1], [9, 9, 2], (200, 3))  # beyond the image
    pts = np.concatenate([wall, square, clutter, behind, outside]).astype(np.float32)
    perm = rng.permutation(len(pts))
    return pts[perm], rng.integers(0, 256, (len(pts), 3), dtype=np.uint8)


@pytest.mark.parametrize(
    ("case", "kw"),
    [
        ("250x130, per-point radii", {}),
        ("250x130, one radius, 3 levels", {"splat_radius": 0.02, "max_radius_px": 3.0}),
        ("250x130, depth tolerance, no blend", {"depth_tolerance": 0.05, "blend": False}),
        ("250x130, no trim, edge filter", {"trim_boundary": False, "edge_filter": 0.05}),
        ("250x130, no fill levels, no trim", {"max_radius_px": 0.0, "trim_boundary": False}),
    ],
)
def test_c_equals_torch_on_random_clouds(case: str, kw: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    """Measured 2026-12-20 (46-61 % of the pixels rendered): identical masks and depths (within 1e-5 relative) in
    every case, identical colours but for 0.002 % of the pixels one level off without blend."""
    rng = np.random.default_rng(7)
    pts, cols = _random_cloud(rng, 4000)
    K = CameraIntrinsics(250, 130, 110.0, 115.0, 124.3, 63.8)  # not a multiple of the pyramid's cell (16)
    radii = np.abs(rng.normal(0.035, 0.01, len(pts))).astype(np.float32)
    poses = np.repeat(np.eye(4)[None], 3, 0)
    poses[1, :3, 3] = [0.2, -0.1, 0.3]
    c, s = np.cos(0.2), np.sin(0.2)
    poses[2, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    kw = {"splat_radius": radii} | kw
    d = _differences(*_both(monkeypatch, pts, cols, K, poses, **kw))
    print(case, d)
    assert d["rendered"] > 0.2
    assert d["mask"] == 0.0 and d["rgb_max"] <= 1 and d["depth"] == 0.0, (case, d)


def test_c_edge_cases_equal_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(1)
    pts, cols = _random_cloud(rng, 500)
    K = CameraIntrinsics(33, 17, 20.0, 20.0, 16.0, 8.0)  # smaller than the pyramid's top cell
    ref, out = _both(monkeypatch, pts, cols, K, np.eye(4), splat_radius=0.02)  # one pose
    d = _differences(ref, out)
    assert out.mask.shape == (1, 17, 33) and d["rendered"] > 0.3
    assert d["mask"] == 0.0 and d["rgb_max"] <= 1 and d["depth"] == 0.0, d
    for empty in (np.zeros((0, 3), np.float32), np.array([[0.0, 0.0, -1.0]], np.float32)):  # nothing in front
        ref, out = _both(monkeypatch, empty, np.zeros(empty.shape, np.uint8), K64, np.eye(4), splat_radius=0.01)
        assert not out.mask.any() and not out.rgb.any() and not out.depth.any()
        np.testing.assert_array_equal(out.mask, ref.mask)
    # radius 0: the pure z-buffer, the same code for both kernels
    ref, out = _both(monkeypatch, pts, cols, K, np.eye(4), splat_radius=0.0)
    np.testing.assert_array_equal(out.depth, ref.depth)


def test_c_threads_render_what_one_thread_renders(
    scene: Scene, monkeypatch: pytest.MonkeyPatch, c_kernel: None
) -> None:
    import torch

    poses = perturbed_trajectory(scene.base["front"], scene.center, rng=np.random.default_rng(5), frames=5).poses
    one = render_points(scene.points, scene.colors, scene.K, poses, splat_radius=scene.radii, method="pullpush")
    torch.set_num_threads(2)
    try:
        two = render_points(scene.points, scene.colors, scene.K, poses, splat_radius=scene.radii, method="pullpush")
    finally:
        torch.set_num_threads(1)
    for field in ("mask", "depth", "rgb"):
        np.testing.assert_array_equal(getattr(two, field), getattr(one, field))


@pytest.mark.slow  # as its reference (an integration test): it renders the footprint splat too
def test_quality_against_truth_with_the_c_kernel(scene: Scene, c_kernel: None) -> None:
    """test_splat_pullpush's bars with the C kernel. Measured 2026-12-20: PSNR mean 34.32 dB (worst 33.04),
    precision worst 0.994, coverage 0.951, as the torch path."""
    reference.test_quality_against_truth_both_methods(scene)


@pytest.mark.parametrize(("base", "foot_max", "pull_max"), [("front", 0.02, 0.003), ("left_shoulder", 0.02, 0.03)])
def test_close_up_hole_fraction_with_the_c_kernel(
    scene: Scene, base: str, foot_max: float, pull_max: float, c_kernel: None
) -> None:
    """Measured 2026-12-20 with the C kernel: front 0.0007, left shoulder 0.0202, as the torch path."""
    reference.test_close_up_hole_fraction_both_methods(scene, base, foot_max, pull_max)
