"""Depth estimators: the robust inverse-depth alignment, ``rendered`` and ``depth-anything-v2`` (a tiny model)."""

from __future__ import annotations

import numpy as np
import pytest

from dynarend_data.augment.depth import DepthEstimate, DepthEstimator
from dynarend_data.augment.depth.align import fit_inverse_depth
from dynarend_data.augment.depth.rendered import fill_depth
from dynarend_data.errors import AugmentError, ConfigError
from dynarend_data.plugins import get_depth_estimator


def _scene(seed=0, H=48, W=64):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    depth = (0.8 + 0.02 * yy + 0.01 * xx + 0.3 * (((xx - 30) ** 2 + (yy - 20) ** 2) < 100)).astype(np.float32)
    return rng, depth


def test_alignment_recovers_scale_and_shift_exactly():
    rng, depth32 = _scene()
    depth = depth32.astype(np.float64)  # exact in float64 (float32 inputs are exact to float32 rounding)
    scale, shift = 2.5, -0.3
    pred = ((1.0 / depth) - shift) / scale  # 1/depth = shift + scale * pred
    mask = rng.random(depth.shape) < 0.5
    fit = fit_inverse_depth(pred, depth, mask)
    assert fit.scale == pytest.approx(scale, rel=1e-9) and fit.shift == pytest.approx(shift, abs=1e-9)
    assert fit.inliers == 1.0 and fit.pixels == mask.sum()
    np.testing.assert_allclose(fit.apply(pred), depth, rtol=1e-6)


def test_alignment_with_20_percent_outliers():
    rng, depth = _scene(1)
    scale, shift = 0.7, 0.4
    pred = ((1.0 / depth) - shift) / scale
    noisy = pred * (1 + 0.005 * rng.standard_normal(pred.shape))  # 0.5% noise on the prediction
    mask = np.ones(depth.shape, bool)
    bad = rng.random(depth.shape) < 0.2  # 20% outliers: wrong warped depth (0.3x .. 3x)
    hint = np.where(bad, depth * rng.uniform(0.3, 3.0, depth.shape), depth).astype(np.float32)
    fit = fit_inverse_depth(noisy, hint, mask)
    est = fit.apply(noisy)
    absrel = float(np.mean(np.abs(est - depth) / depth))
    assert absrel < 0.02, absrel
    assert 0.75 < fit.inliers < 0.85
    # plain least squares is far off on the same data (what the robust fit is for)
    x, y = noisy[mask], 1 / hint[mask]
    A = np.stack([x, np.ones_like(x)], 1)
    s_ls, b_ls = np.linalg.lstsq(A, y, rcond=None)[0]
    assert np.mean(np.abs(1 / (b_ls + s_ls * noisy) - depth) / depth) > 2 * absrel
    with pytest.raises(AugmentError, match="at least 16 needed"):
        fit_inverse_depth(pred, depth, np.zeros_like(mask))


def test_fill_nearest_and_background():
    d = np.array([[1.0, 0, 0, 3.0]] * 3, np.float32)
    v = d > 0
    near = fill_depth(d, v, "nearest")
    assert near[0].tolist() == [1.0, 1.0, 3.0, 3.0]
    back = fill_depth(d, v, "background")
    assert back[0].tolist() == [1.0, 3.0, 3.0, 3.0]
    # labels of distanceTransformWithLabels follow the row-major order of the valid pixels
    rng = np.random.default_rng(0)
    big = rng.uniform(0.5, 2, (40, 50)).astype(np.float32)
    vm = rng.random(big.shape) < 0.3
    filled = fill_depth(np.where(vm, big, 0), vm, "nearest")
    ys, xs = np.nonzero(vm)
    for y, x in [(0, 0), (17, 33), (39, 49), (20, 1)]:
        j = np.argmin((ys - y) ** 2 + (xs - x) ** 2)
        dist = np.hypot(ys - y, xs - x)
        assert filled[y, x] in big[ys[dist <= dist[j] + 0.5], xs[dist <= dist[j] + 0.5]]


def test_rendered_estimator():
    est = get_depth_estimator("rendered")
    assert isinstance(est, DepthEstimator) and est.config() == {"fill": "nearest", "falloff_px": 4.0}
    _, depth = _scene()
    mask = np.ones((2, *depth.shape), bool)
    mask[:, 10:20, 10:30] = False
    hint = np.where(mask, depth, 0).astype(np.float32)
    out = est.estimate(np.zeros((*mask.shape, 3), np.uint8), hint, mask)
    assert isinstance(out, DepthEstimate) and out.depth.dtype == np.float32 and out.depth.shape == mask.shape
    assert (out.depth > 0).all() and np.array_equal(out.depth[mask], hint[mask])
    assert np.all(out.confidence[mask] == 1) and np.all(out.confidence[~mask] < 1)
    assert np.mean(np.abs(out.depth - depth) / depth) < 0.01
    with pytest.raises(ConfigError, match="fill must be nearest or background"):
        get_depth_estimator("rendered", fill="magic")


def test_depth_anything_tiny_model(tiny_depth_anything_dir):
    est = get_depth_estimator("depth-anything-v2", model=str(tiny_depth_anything_dir), batch_size=2)
    assert isinstance(est, DepthEstimator) and not est.metric
    rng, depth = _scene(2)
    F = 3
    images = rng.integers(0, 255, (F, *depth.shape, 3), dtype=np.uint8)
    mask = np.ones((F, *depth.shape), bool)
    mask[:, :, 40:] = False
    hint = np.where(mask, depth, 0).astype(np.float32)
    pred = est.predict(images)
    assert pred.shape == (F, *depth.shape) and pred.dtype == np.float32 and np.isfinite(pred).all()
    assert np.array_equal(pred, est.predict(images))  # deterministic
    out = est.estimate(images, hint, mask)
    assert out.depth.shape == (F, *depth.shape) and out.depth.dtype == np.float32
    assert np.array_equal(out.depth[mask], hint[mask])  # measured depth kept
    assert np.isfinite(out.depth).all() and (out.depth >= 0).all()
    assert 0.1 < out.depth[~mask].mean() < 10
    # the alignment maps the model's own prediction exactly when the hint is derived from it
    inv = 0.2 + 3.0 * (pred - pred.min()) / max(float(np.ptp(pred)), 1e-12)
    exact = est.estimate(images, (1 / inv).astype(np.float32) * mask, mask)
    if np.ptp(pred) > 0:
        np.testing.assert_allclose(exact.depth[~mask], (1 / inv)[~mask], rtol=1e-3)
    with pytest.raises(ConfigError, match="cannot load a depth model"):
        get_depth_estimator("depth-anything-v2", model=str(tiny_depth_anything_dir / "missing"),
                            local_files_only=True)
