"""Robust alignment of a relative (affine-invariant inverse-depth) prediction to metric depth.

Monocular models such as Depth Anything V2 predict disparity up to an unknown scale and shift. Where metric depth
is known (the warped views' pixels), ``1 / depth = shift + scale * prediction`` is fitted robustly: RANSAC over
2-point samples picks the hypothesis with the most inliers (relative inverse-depth residual under ``threshold``),
then iteratively reweighted least squares (Tukey's biweight on the relative residual) refines it, and a final
weighted least-squares fit on the inliers gives the answer. Residuals are relative (divided by the target inverse
depth), so near and far pixels count alike; this is the scale-and-shift alignment of MiDaS / Depth Anything
evaluations, made robust to the warps' wrong pixels (splat edges, moved objects).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dynarend_data.errors import AugmentError


@dataclass(frozen=True)
class InverseDepthFit:
    """``1 / depth = shift + scale * prediction``; ``inliers`` is the fraction of fitted pixels within threshold."""

    scale: float
    shift: float
    inliers: float
    pixels: int

    def apply(self, prediction: np.ndarray, min_depth: float = 1e-3, max_depth: float = 1e3) -> np.ndarray:
        """Metric depth of ``prediction``; 0 where the fitted inverse depth is not positive or out of range."""
        inv = self.shift + self.scale * prediction.astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(inv > 0, 1.0 / inv, 0.0)
        return np.where((d >= min_depth) & (d <= max_depth), d, 0.0).astype(np.float32)


def _wls(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least squares of ``y = shift + scale * x`` (weights include the 1/y^2 of relative residuals)."""
    sw = w.sum()
    if sw <= 0:
        raise AugmentError("depth alignment: no pixel with positive weight")
    mx, my = (w * x).sum() / sw, (w * y).sum() / sw
    vx = (w * (x - mx) ** 2).sum()
    if vx <= 1e-18 * max(sw, 1.0):  # a constant prediction: only the shift is determined
        return 0.0, float(my)
    scale = float((w * (x - mx) * (y - my)).sum() / vx)
    return scale, float(my - scale * mx)


def fit_inverse_depth(
    prediction: np.ndarray,
    depth: np.ndarray,
    mask: np.ndarray,
    *,
    threshold: float = 0.05,
    iterations: int = 200,
    irls_steps: int = 10,
    max_pixels: int = 20000,
    seed: int = 0,
    min_pixels: int = 16,
) -> InverseDepthFit:
    """Fit ``1 / depth = shift + scale * prediction`` on the pixels where ``mask`` is True (and depth > 0).

    Args:
        prediction: relative inverse depth (any shape).
        depth: metric depth (same shape), metres.
        mask: where ``depth`` is known.
        threshold: inlier threshold on the relative residual ``|shift + scale * p - 1/d| * d``.
        iterations: RANSAC hypotheses (2-point samples).
        irls_steps: Tukey-biweight reweighting steps after RANSAC.
        max_pixels: pixels subsampled (deterministically) for RANSAC and IRLS; the final fit uses all inliers.
        seed: sampling seed.
        min_pixels: fewer known pixels raise :class:`AugmentError`.
    """
    sel = mask & np.isfinite(depth) & (depth > 0) & np.isfinite(prediction)
    x_all = prediction[sel].astype(np.float64)
    y_all = 1.0 / depth[sel].astype(np.float64)
    n = x_all.size
    if n < min_pixels:
        raise AugmentError(f"depth alignment: {n} pixels of known depth, at least {min_pixels} needed")
    rng = np.random.default_rng(seed)
    idx = rng.choice(n, size=max_pixels, replace=False) if n > max_pixels else np.arange(n)
    x, y = x_all[idx], y_all[idx]

    def rel(scale: float, shift: float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        return np.abs(shift + scale * xs - ys) / ys

    best = _wls(x, y, 1.0 / y**2)
    best_count = int((rel(*best, x, y) < threshold).sum())
    pairs = rng.integers(0, x.size, size=(iterations, 2))
    for i, j in pairs:
        if abs(x[i] - x[j]) <= 1e-12 * max(abs(x[i]), abs(x[j]), 1e-30):
            continue
        scale = (y[i] - y[j]) / (x[i] - x[j])
        shift = y[i] - scale * x[i]
        count = int((rel(scale, shift, x, y) < threshold).sum())
        if count > best_count:
            best, best_count = (float(scale), float(shift)), count
    scale, shift = best
    c = 4.685 * threshold / 1.96  # Tukey's constant on a residual scale where the threshold is ~2 sigma
    for _ in range(irls_steps):
        r = rel(scale, shift, x, y)
        w = np.where(r < c, (1 - (r / c) ** 2) ** 2, 0.0) / y**2
        if w.sum() <= 0:
            break
        new = _wls(x, y, w)
        if np.allclose(new, (scale, shift), rtol=1e-12, atol=1e-15):
            break
        scale, shift = new
    inl = rel(scale, shift, x_all, y_all) < threshold
    if inl.sum() >= 2:
        scale, shift = _wls(x_all[inl], y_all[inl], 1.0 / y_all[inl] ** 2)
        inl = rel(scale, shift, x_all, y_all) < threshold
    return InverseDepthFit(scale=float(scale), shift=float(shift), inliers=float(inl.mean()), pixels=int(n))
