"""Depth-respecting pull-push hole filling over a z-buffer (``render_points(method="pullpush")``).

After pass 1 (a z-buffer keeping, per pixel, the most central point of the front depth layer), the holes of a sparse
cloud are filled with a pull-push pyramid (Grossman & Dally 1998; Marroquim et al. 2007, "Efficient point-based
rendering using image reconstruction"), made depth-aware so that it closes holes without dilating silhouettes:

* **Pull.** Level ``l`` halves level ``l - 1``. A cell's front depth is the nearest of its 2 x 2 children; only the
  children on that front surface (mean depth within the same-surface tolerance, which grows with the cell size:
  ``PULLPUSH_SURFACE_REL * z * 2**l``, a slanted surface spans more depth in a larger cell) contribute their
  weight-averaged depth, colour and splat radius.
* **Push**, coarse to fine. A pixel of level ``l - 1`` needs filling when it is empty or lies behind its parent's
  front surface (background showing through a gap of a nearer surface). It takes its parent's (already filled)
  value only if its 4 nearest parents at level ``l`` (the bilinear ones) are all covered by that surface or by
  something nearer (outside the image counts as covered): a closing (dilation then erosion) half a coarse cell wide,
  so holes inside a surface are filled, also next to an outline, while a silhouette does not grow over what lies
  behind it. The surface tolerance of that coverage test is also at least ``PULLPUSH_RADIUS_TOL`` point radii
  (slanted surfaces seen at a grazing angle, where the points are far apart in depth); a pixel counts as behind
  the surface (to be replaced) beyond the plain relative tolerance only (a few radii would keep the background
  seen through the gaps of a close-up). A pixel is filled from level ``l`` only where
  the front surface's point radius reaches that far (``2**l <= 2 r_px + 1``); the number of levels is capped by
  ``max_radius_px``. The value pushed is the bilinear interpolation of the valid parents (unless that leaves the
  parent's surface: then the parent's own).
* **Blend** (:func:`blend_samples`): each pixel's colour is the Gaussian-weighted (sigma ``BLEND_SIGMA_PX``) mean of
  its 3 x 3 neighbours' samples, each weighted by the distance from its point's exact projection (not its pixel
  centre) to the pixel centre: the footprint splat's soft z-buffer, which the PSNR needs (+0.6 dB on the synthetic
  truth over pixel-centre weights).

The cost is a few passes over the image pyramid (4/3 of the image's pixels), independent of the number of points.
Everything is batched over the poses of a chunk and written in torch, so the same code runs on CPU and on CUDA.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

__all__ = [
    "PULLPUSH_RADIUS_TOL",
    "PULLPUSH_SURFACE_REL",
    "PULLPUSH_TRIM_RADII",
    "blend_samples",
    "pullpush_fill",
    "pullpush_levels",
]

#: Same-surface tolerance of the pyramid at level 0, as a fraction of the depth (doubles with each level).
PULLPUSH_SURFACE_REL = 0.01
#: ... and at least this many point radii (as the footprint splat's ``SURFACE_TOLERANCE_RADII``) when radii are known.
PULLPUSH_RADIUS_TOL = 4.0
#: The outline trim after the fill: neighbours within this many point radii (or 1.5 % of the depth) are one surface.
PULLPUSH_TRIM_RADII = 2.0
#: Sigma (pixels) of the final same-surface colour blend over the 3 x 3 neighbourhood.
BLEND_SIGMA_PX = 0.5


def pullpush_levels(max_radius_px: float) -> int:
    """Number of pyramid levels above the image for holes up to ``2 * max_radius_px`` pixels across (>= 0)."""
    if max_radius_px <= 0:
        return 0
    return max(1, math.ceil(math.log2(2.0 * max_radius_px)))


def _pool(a: torch.Tensor) -> torch.Tensor:
    """Sum of each 2 x 2 block of the last two dimensions of ``a`` (even sizes; strided adds are the fastest)."""
    return a[..., 0::2, 0::2] + a[..., 1::2, 0::2] + a[..., 0::2, 1::2] + a[..., 1::2, 1::2]


def _min_pool(a: torch.Tensor) -> torch.Tensor:
    """Minimum of each 2 x 2 block of the last two dimensions of ``a`` (even sizes)."""
    import torch

    return torch.minimum(
        torch.minimum(a[..., 0::2, 0::2], a[..., 1::2, 0::2]), torch.minimum(a[..., 0::2, 1::2], a[..., 1::2, 1::2])
    )


def _sel(m: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a`` where ``m`` (broadcast over the channels of finite ``a``, ``b``), else ``b``.

    An exact lerp, which is
    an order of magnitude faster than a broadcast ``torch.where`` on CPU.
    """
    import torch

    return torch.lerp(b, a, m[:, None].to(a.dtype))


def _near4_max(a: torch.Tensor) -> torch.Tensor:
    """At 2x the resolution of ``(F, h, w)`` ``a``: each fine pixel's maximum over its 4 nearest coarse pixels."""
    import torch
    import torch.nn.functional as tnf

    p = tnf.pad(a, (1, 1, 1, 1), value=-math.inf)
    m = tnf.max_pool2d(p[:, None], 2, 1)[:, 0]  # (F, h + 1, w + 1): max of p[i:i+2, j:j+2] = a[i-1:i+1, j-1:j+1]
    F, h, w = a.shape
    rows = torch.stack([m[:, :-1], m[:, 1:]], 2).reshape(F, 2 * h, w + 1)
    return torch.stack([rows[..., :-1], rows[..., 1:]], 3).reshape(F, 2 * h, 2 * w)


def _up(a: torch.Tensor) -> torch.Tensor:
    """Nearest-neighbour 2x upsampling of the last two dimensions of ``(F, h, w)`` or ``(F, C, h, w)`` ``a``.

    Floats through ``interpolate`` (an exact copy, 3x faster than the expand on CPU for several channels); bools by
    expanding (``interpolate`` has no bool kernel).
    """
    import torch.nn.functional as tnf

    if a.is_floating_point():
        return tnf.interpolate(a[:, None] if a.dim() == 3 else a, scale_factor=2, mode="nearest").view(
            *a.shape[:-2], 2 * a.shape[-2], 2 * a.shape[-1]
        )
    *lead, h, w = a.shape
    return a[..., :, None, :, None].expand(*lead, h, 2, w, 2).reshape(*lead, 2 * h, 2 * w)


def pullpush_fill(
    hit: torch.Tensor,
    z: torch.Tensor,
    rgb: torch.Tensor,
    r_px: torch.Tensor | None,
    *,
    levels: int,
    depth_tolerance: float | None,
    focal_px: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Fill the holes of z-buffered views with the depth-aware pull-push pyramid (see the module docstring).

    Args:
        hit: ``(F, H, W) bool`` pixels with a point.
        z: ``(F, H, W) float32`` the point's z-depth (any value where not ``hit``).
        rgb: ``(F, 3, H, W) float32`` its colour.
        r_px: ``(F, H, W) float32`` its splat radius in pixels, or None (no radius limit besides ``levels``).
        levels: pyramid levels above the image (0: nothing is filled).
        depth_tolerance: same-surface tolerance in metres at level 0 (doubling per level), or None for
            ``PULLPUSH_SURFACE_REL * z`` (and at least ``PULLPUSH_RADIUS_TOL`` radii ``r_px * z / focal_px``).
        focal_px: focal length in pixels (turns ``r_px`` into metres for the surface tolerance).

    Returns:
        ``(filled, mask, z, rgb, r_px)``: ``filled (F, H, W) bool`` pixels whose value came from the pyramid (not
        their own point), the new ``mask``, ``z``, ``rgb`` and ``r_px`` (own values where not ``filled``; ``r_px``
        None without radii).
    """
    import torch
    import torch.nn.functional as tnf

    F, H, W = z.shape
    if levels <= 0 or not bool(hit.any()):
        return torch.zeros_like(hit), hit, z, rgb, r_px
    dev = z.device
    inf = torch.full((), math.inf, device=dev)
    s = 1 << levels
    Hp, Wp = -(-H // s) * s, -(-W // s) * s
    padded = (Hp, Wp) != (H, W)
    # Channels: weight, depth, [radius,] r, g, b (depth, radius and colour as weighted sums).
    hf = hit.to(z.dtype)[:, None]
    chans = [hf, z[:, None] * hf] + ([r_px[:, None] * hf] if r_px is not None else []) + [rgb * hf]
    sums = torch.cat(chans, 1)
    c0 = sums.shape[1] - 3  # first colour channel
    front0 = torch.where(hit, z, inf)
    outside = None
    if padded:
        pad = (0, Wp - W, 0, Hp - H)
        sums = tnf.pad(sums, pad)
        front0 = tnf.pad(front0, pad, value=math.inf)
        outside = torch.ones((F, Hp, Wp), dtype=torch.bool, device=dev)
        outside[:, :H, :W] = False

    def tol(zl: torch.Tensor, level: int) -> torch.Tensor:
        base = PULLPUSH_SURFACE_REL * zl if depth_tolerance is None else torch.full_like(zl, depth_tolerance)
        return base * float(1 << level)

    # Pull: per level, the weighted sums of the front-surface children and the front depth.
    pyr_sums = [sums]
    pyr_front = [front0]
    pyr_out = [outside]
    zmean = front0  # level 0: one point per pixel, weight 1
    for level in range(1, levels + 1):
        prev = pyr_sums[-1]
        if level > 1:
            zmean = torch.where(prev[:, 0] > 0, prev[:, 1] / prev[:, 0].clamp(min=1e-20), inf)
        zmin = _min_pool(zmean)
        same = zmean <= _up(zmin + tol(zmin, level))
        pyr_sums.append(_pool(prev * same[:, None]))
        pyr_front.append(zmin)
        out = pyr_out[-1]
        pyr_out.append(None if out is None else _min_pool(out.to(torch.uint8)).bool())
    # Push, coarse to fine: a pixel empty or behind its parent's surface takes the parent's (filled) mean values
    # where its 4 nearest parents are covered by that surface or something nearer.
    top = pyr_sums[-1]
    mean = top / top[:, :1].clamp(min=1e-20)
    valid = top[:, 0] > 0
    front = torch.where(valid, pyr_front[-1], inf)
    take = valid
    for level in range(levels, 0, -1):
        zv = torch.where(valid, front, 0.0)
        zbehind = front + tol(zv, level)  # a pixel farther than this shows what lies behind: replaced
        zlim = zbehind
        if r_px is not None and depth_tolerance is None:  # or within SURFACE_TOLERANCE_RADII world radii
            zlim = torch.maximum(zlim, front + mean[:, 2] * zv * (PULLPUSH_RADIUS_TOL / focal_px))
        out = pyr_out[level]
        cover = front if out is None else torch.where(out, -inf, front)
        # closing over each fine pixel's 4 nearest parents (its bilinear ones): all covered by its own parent's
        # surface or something nearer (outside the image counts as covered)
        ok_up = _up(valid) & (_near4_max(cover) <= _up(zlim))
        if r_px is not None:
            ok_up &= _up(float(1 << level) <= 2.0 * mean[:, 2] + 1.0)
        fine = pyr_sums[level - 1]
        fw = fine[:, 0]
        has = fw > 0
        fmean = fine if level == 1 else fine / fw[:, None].clamp(min=1e-20)  # level 0: one point, weight 1
        zlim_up = _up(zlim)
        # Without radii, a pixel showing a farther surface is replaced only at level 1 (background seen through a
        # gap of a pixel or two): a coarse cell holding a sliver of a nearer outline would paint over the background
        # beside it. With radii, the radius test above bounds that reach.
        replace = level == 1 or r_px is not None
        take = ok_up & (~has | (pyr_front[level - 1] > _up(zbehind))) if replace else ok_up & ~has
        # bilinear push (the 9/16, 3/16, 1/16 weights of the valid parents), unless that leaves the parent's surface
        upm = _up(mean)
        wv = valid.to(mean.dtype)[:, None]
        both = tnf.interpolate(torch.cat([mean * wv, wv], 1), scale_factor=2, mode="bilinear", align_corners=False)
        bil = both[:, :-1] / both[:, -1:].clamp(min=1e-20)
        close = (bil[:, 1] - upm[:, 1]).abs() <= (zlim_up - upm[:, 1])
        mean = _sel(take, _sel(close, bil, upm), fmean)
        valid = take | has
        front = torch.where(take, mean[:, 1], pyr_front[level - 1])
    filled = take[:, :H, :W]
    mask = valid[:, :H, :W]
    zo = torch.where(mask, mean[:, 1, :H, :W], 0.0)
    r_out = None if r_px is None else mean[:, 2, :H, :W]
    return filled, mask, zo, mean[:, c0:, :H, :W], r_out


def blend_samples(rgb: torch.Tensor, mask: torch.Tensor, du: torch.Tensor, dv: torch.Tensor) -> torch.Tensor:
    """Gaussian-weighted (``BLEND_SIGMA_PX``) mean colour of the samples of each pixel's 3 x 3 rendered neighbours.

    A sample's weight is ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance in pixels from its position (the pixel
    centre plus its offset ``(du, dv)``: its point's exact projection; 0 for a filled pixel) to the pixel centre.
    Over all rendered neighbours: call it after the outline trim, which leaves no rendered pixel with a 4-neighbour
    rendered on another surface (a diagonal sample weighs at most ``exp(-1)`` of a central one, usually far less).

    Args:
        rgb: ``(F, 3, H, W) float32`` colours.
        mask: ``(F, H, W) bool`` rendered pixels.
        du: ``(F, H, W) float32`` x offset of each pixel's sample from its centre, pixels (``[-0.5, 0.5]``).
        dv: ``(F, H, W) float32`` y offset.

    Returns:
        ``(F, 3, H, W) float32`` blended colours (0 where nothing is rendered).
    """
    import torch

    k = -1.0 / (2 * BLEND_SIGMA_PX**2)
    F, _, H, W = rgb.shape
    v = mask.to(rgb.dtype)
    x = torch.cat([v[:, None], rgb * v[:, None]], 1)
    wx = [((du + o).square_().mul_(k)).exp_() for o in (-1, 0, 1)]
    wy = [((dv + o).square_().mul_(k)).exp_() for o in (-1, 0, 1)]
    acc = torch.zeros((F, 4, H + 2, W + 2), dtype=rgb.dtype, device=rgb.device)
    for iy, oy in enumerate((-1, 0, 1)):
        for ix, ox in enumerate((-1, 0, 1)):
            w = (wx[ix] * wy[iy])[:, None] * x
            # the point of pixel q = p + o weighs on p: add w[q] at p = q - o
            acc[:, :, 1 - oy : 1 - oy + H, 1 - ox : 1 - ox + W] += w
    acc = acc[:, :, 1:-1, 1:-1]
    return acc[:, 1:] / acc[:, :1].clamp(min=1e-20)
