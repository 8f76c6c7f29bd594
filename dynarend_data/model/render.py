"""Volumetric rendering of a triplane: rays, ray-box clipping, coarse-to-fine samples, render head, compositing.

Rays are built from pixels ``(u, v)`` (integer pixel centres, OpenCV axes) as ``o = t_base_cam``,
``d = R_base_cam K^-1 [u, v, 1]``: ``d`` has unit z in the camera, so the ray parameter ``t`` *is* the z-depth the
records store, and rendered depth compares to it directly. Distances between samples are ``delta_t * |d|``.

Sampling (GNFactor / pixelNeRF's hierarchy): ``coarse_samples`` stratified in ``[t_near, t_far]`` (the ray's segment
inside the workspace box; jittered in training, bin centres in evaluation); then ``fine_uniform_samples`` by
inverse-CDF of the coarse weights (``importance``: a 1e-5 floor keeps it uniform where the coarse pass saw nothing)
or stratified again (``stratified``), and ``fine_depth_samples`` from ``N(coarse depth, depth_std)``; the fine pass
is the head on the sorted union of coarse and fine samples (the coarse samples' head outputs are reused, not
evaluated again). Both passes are returned (losses use both).

Compositing: ``w_i = T_i (1 - exp(-sigma_i delta_i))``, ``T_i = prod_{j<i} (1 - alpha_j)``, the last interval ending
at ``t_far``; ``rgb = sum w c + (1 - sum w) background``, ``depth = sum w t + (1 - sum w) t_far``,
``semantic = sum w s``. Samples outside the box and rays that miss it have zero density, so zero weight.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from torch import Tensor, nn

from dynarend_data.model.kernels import sample_planes
from dynarend_data.model.triplane import normalize_points

__all__ = ["RenderHead", "RenderOutput", "composite", "pixel_rays", "ray_box", "render_rays", "sample_pdf",
           "sample_triplane"]


def pixel_rays(K: Tensor, T_base_cam: Tensor, uv: Tensor) -> tuple[Tensor, Tensor]:
    """Rays through pixels: ``K (..., 3, 3)``, ``T_base_cam (..., 4, 4)``, ``uv (..., R, 2)`` (u = column).

    Returns:
        ``origins, dirs`` ``(..., R, 3)`` in the base frame; ``dirs`` has unit z in the camera frame.
    """
    ones = torch.ones_like(uv[..., :1])
    pix = torch.cat([uv, ones], dim=-1)
    d_cam = pix @ torch.linalg.inv(K).transpose(-1, -2)
    R = T_base_cam[..., :3, :3]
    dirs = d_cam @ R.transpose(-1, -2)
    origins = T_base_cam[..., None, :3, 3].expand_as(dirs)
    return origins, dirs


def ray_box(origins: Tensor, dirs: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Slab-method ray-box intersection: ``t_near, t_far (...)`` clipped to ``t >= 0``, and ``hit (...) bool``.

    Rays that miss get ``t_near = t_far = 0``.
    """
    eps = 1e-9
    inv = 1.0 / torch.where(dirs.abs() < eps, torch.full_like(dirs, eps) * torch.sign(dirs + eps), dirs)
    t0 = (lo - origins) * inv
    t1 = (hi - origins) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(dim=-1)
    hit = far > near + 1e-6
    zero = torch.zeros_like(near)
    return torch.where(hit, near, zero), torch.where(hit, far, zero), hit


def sample_triplane(planes: tuple[Tensor, Tensor, Tensor], xyz_norm: Tensor) -> Tensor:
    """Bilinear features of points ``(B, P, 3)`` in ``[-1, 1]^3``, summed over the three planes -> ``(B, P, C)``.

    ``grid_sample`` with border padding and ``align_corners=False``; on the CPU in float32 the C kernel of
    :func:`~dynarend_data.model.kernels.sample_planes` computes the same (gradients to the planes only).
    """
    fast = sample_planes(planes, xyz_norm)
    if fast is not None:
        return fast
    f_xy, f_xz, f_yz = planes
    x, y, z = xyz_norm.unbind(-1)
    out = None
    # grid_sample's grid is (col, row): f_xy rows = x, cols = y, and so on.
    for plane, (r, c) in ((f_xy, (x, y)), (f_xz, (x, z)), (f_yz, (y, z))):
        g = torch.stack([c, r], dim=-1).unsqueeze(1).to(plane.dtype)  # (B, 1, P, 2)
        s = F.grid_sample(plane, g, mode="bilinear", padding_mode="border", align_corners=False)
        s = s.squeeze(2).transpose(1, 2)
        out = s if out is None else out + s
    assert out is not None
    return out


class _ResBlock(nn.Module):
    """``x + fc2(relu(ln(fc1(x))))``: the paper's render-head layer."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fc2(F.relu(self.norm(self.fc1(x))))


class RenderHead(nn.Module):
    """Triplane feature (C) -> residual trunk (width ``render_width``) -> density, RGB, semantic feature.

    density: ``softplus(linear(h))`` (>= 0); RGB: ``sigmoid(linear([h, d]))``; semantic: ``linear([h, d])``, with
    ``d`` the unit view direction. An input projection exists only when ``C != render_width``.
    """

    def __init__(self, in_dim: int, width: int, layers: int, semantic_dim: int) -> None:
        super().__init__()
        self.inp: nn.Module = nn.Identity() if in_dim == width else nn.Linear(in_dim, width)
        self.blocks = nn.Sequential(*[_ResBlock(width) for _ in range(layers)])
        self.density = nn.Linear(width, 1)
        self.rgb = nn.Linear(width + 3, 3)
        self.semantic: nn.Linear | None = nn.Linear(width + 3, semantic_dim) if semantic_dim else None

    def forward(self, feats: Tensor, viewdir: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """``feats (..., C)``, ``viewdir (..., 3)`` -> ``sigma (...)``, ``rgb (..., 3)``, ``sem (..., C')``."""
        h = self.blocks(self.inp(feats))
        sigma = F.softplus(self.density(h)).squeeze(-1)
        hd = torch.cat([h, viewdir.to(h.dtype)], dim=-1)
        rgb = torch.sigmoid(self.rgb(hd))
        sem = self.semantic(hd) if self.semantic is not None else None
        return sigma, rgb, sem

    def forward_rays(self, feats: Tensor, viewdir: Tensor) -> tuple[Tensor, Tensor, Tensor | None]:
        """:meth:`forward` for samples along rays: ``feats (B, R, S, C)``, one ``viewdir (B, R, 3)`` per ray.

        The same function as ``forward(feats, viewdir expanded over S)``: the RGB and semantic layers' matrices
        are split into their feature and direction columns, and the direction term (with the bias) is computed
        once per ray and broadcast over the samples, instead of concatenating ``S`` copies of the direction.
        """
        h = self.blocks(self.inp(feats))
        sigma = F.softplus(self.density(h)).squeeze(-1)
        w = h.shape[-1]
        d = viewdir.to(h.dtype)
        rgb = torch.sigmoid(F.linear(h, self.rgb.weight[:, :w]) +
                            F.linear(d, self.rgb.weight[:, w:], self.rgb.bias).unsqueeze(-2))
        sem = None
        if self.semantic is not None:
            sem = F.linear(h, self.semantic.weight[:, :w]) + \
                F.linear(d, self.semantic.weight[:, w:], self.semantic.bias).unsqueeze(-2)
        return sigma, rgb, sem


def composite(sigma: Tensor, t: Tensor, t_far: Tensor, dir_norm: Tensor) -> tuple[Tensor, Tensor]:
    """NeRF weights ``(..., S)`` of sorted samples ``t (..., S)`` with densities ``sigma``; and the accumulation.

    ``delta_i = (t_{i+1} - t_i) |d|``, the last interval ending at ``t_far``. Weights are >= 0 and sum to <= 1.
    """
    nxt = torch.cat([t[..., 1:], t_far.unsqueeze(-1)], dim=-1)
    delta = (nxt - t).clamp_min(0.0) * dir_norm.unsqueeze(-1)
    alpha = 1.0 - torch.exp(-sigma * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], dim=-1), dim=-1)
    w = alpha * trans[..., :-1]
    return w, w.sum(dim=-1)


def sample_pdf(t: Tensor, w: Tensor, t_far: Tensor, n: int, *, deterministic: bool,
               generator: torch.Generator | None) -> Tensor:
    """Inverse-CDF samples ``(..., n)`` from piecewise-constant weights ``w`` on intervals ``[t_i, t_{i+1})``."""
    edges = torch.cat([t, t_far.unsqueeze(-1)], dim=-1)
    pdf = w + 1e-5
    pdf = pdf / pdf.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[..., :1]), pdf.cumsum(dim=-1)], dim=-1)
    if deterministic:
        u = (torch.arange(n, device=t.device, dtype=t.dtype) + 0.5) / n
        u = u.expand(*t.shape[:-1], n).contiguous()
    else:
        u = torch.rand(*t.shape[:-1], n, generator=generator, device=t.device, dtype=t.dtype)
    idx = torch.searchsorted(cdf.contiguous(), u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    e0, e1 = edges.gather(-1, idx - 1), edges.gather(-1, idx)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0, 1)
    return e0 + frac * (e1 - e0)


def _stratified(t_near: Tensor, t_far: Tensor, n: int, *, deterministic: bool,
                generator: torch.Generator | None) -> Tensor:
    base = torch.arange(n, device=t_near.device, dtype=t_near.dtype)
    if deterministic:
        u = (base + 0.5).expand(*t_near.shape, n)
    else:
        u = base + torch.rand(*t_near.shape, n, generator=generator, device=t_near.device, dtype=t_near.dtype)
    return t_near.unsqueeze(-1) + (t_far - t_near).unsqueeze(-1) * (u / n)


@dataclass
class RenderOutput:
    """One rendering pass over rays ``(B, R)``.

    ``rgb (B, R, 3)``, ``depth (B, R)``, ``acc (B, R)``, ``semantic (B, R, C')`` or None, and the samples ``t`` and
    ``weights (B, R, S)``.
    """

    rgb: Tensor
    depth: Tensor
    acc: Tensor
    semantic: Tensor | None
    t: Tensor
    weights: Tensor


@dataclass
class _Samples:
    """The render head's outputs at samples ``t (B, R, S)`` of rays: density (0 outside the box), RGB, semantic."""

    t: Tensor
    sigma: Tensor
    rgb: Tensor
    sem: Tensor | None


def _evaluate(head: RenderHead, planes: tuple[Tensor, Tensor, Tensor], origins: Tensor, dirs: Tensor,
              viewdir: Tensor, t: Tensor, hit: Tensor, lo: Tensor, hi: Tensor) -> _Samples:
    B, R, S = t.shape
    pts = origins.unsqueeze(2) + dirs.unsqueeze(2) * t.unsqueeze(-1)  # (B, R, S, 3)
    inside = ((pts >= lo) & (pts <= hi)).all(dim=-1) & hit.unsqueeze(-1)
    feats = sample_triplane(planes, normalize_points(pts, lo, hi).reshape(B, R * S, 3)).reshape(B, R, S, -1)
    if isinstance(head, RenderHead):
        sigma, rgb, sem = head.forward_rays(feats, viewdir)
    else:  # any module with RenderHead's forward(feats, viewdir)
        sigma, rgb, sem = head(feats, viewdir.unsqueeze(2).expand(B, R, S, 3))
    return _Samples(t, sigma.float() * inside, rgb.float(), sem.float() if sem is not None else None)


def _merge(a: _Samples, b: _Samples) -> _Samples:
    """The union of two sample sets of the same rays, sorted by ``t``."""
    t, order = torch.sort(torch.cat([a.t, b.t], dim=-1), dim=-1)

    def pick(x: Tensor, y: Tensor) -> Tensor:
        xy = torch.cat([x, y], dim=2)
        idx = order if xy.dim() == 3 else order.unsqueeze(-1).expand(*order.shape, xy.shape[-1])
        return xy.gather(2, idx)

    sem = pick(a.sem, b.sem) if a.sem is not None and b.sem is not None else None
    return _Samples(t, pick(a.sigma, b.sigma), pick(a.rgb, b.rgb), sem)


def _shade(s: _Samples, t_far: Tensor, dir_norm: Tensor, background: float) -> RenderOutput:
    w, acc = composite(s.sigma, s.t, t_far, dir_norm)
    rgb_px = (w.unsqueeze(-1) * s.rgb).sum(dim=2) + (1.0 - acc).unsqueeze(-1) * background
    depth = (w * s.t).sum(dim=-1) + (1.0 - acc) * t_far
    sem_px = (w.unsqueeze(-1) * s.sem).sum(dim=2) if s.sem is not None else None
    return RenderOutput(rgb_px, depth, acc, sem_px, s.t, w)


def render_rays(head: RenderHead, planes: tuple[Tensor, Tensor, Tensor], origins: Tensor, dirs: Tensor, lo: Tensor,
                hi: Tensor, *, coarse: int, fine_uniform: int, fine_depth: int, fine_mode: str, depth_std: float,
                background: float, deterministic: bool,
                generator: torch.Generator | None = None) -> tuple[RenderOutput, RenderOutput | None]:
    """Render rays ``origins, dirs (B, R, 3)`` through ``planes``: the coarse pass and the fine pass (or None).

    ``depth_std`` is in metres along the camera z axis (the ray parameter).
    """
    t_near, t_far, hit = ray_box(origins, dirs, lo, hi)
    dir_norm = dirs.norm(dim=-1)
    viewdir = dirs / dir_norm.unsqueeze(-1).clamp_min(1e-9)
    t_c = _stratified(t_near, t_far, coarse, deterministic=deterministic, generator=generator)
    coarse_s = _evaluate(head, planes, origins, dirs, viewdir, t_c, hit, lo, hi)
    out_c = _shade(coarse_s, t_far, dir_norm, background)
    if fine_uniform + fine_depth == 0:
        return out_c, None
    extra = []
    if fine_uniform:
        if fine_mode == "importance":
            extra.append(sample_pdf(t_c, out_c.weights.detach(), t_far, fine_uniform, deterministic=deterministic,
                                    generator=generator))
        else:
            extra.append(_stratified(t_near, t_far, fine_uniform, deterministic=deterministic, generator=generator))
    if fine_depth:
        d = out_c.depth.detach().unsqueeze(-1)
        if deterministic:
            q = torch.linspace(-2.0, 2.0, fine_depth, device=d.device, dtype=d.dtype) if fine_depth > 1 else \
                torch.zeros(1, device=d.device, dtype=d.dtype)
            noise = q.expand(*d.shape[:-1], fine_depth)
        else:
            noise = torch.randn(*d.shape[:-1], fine_depth, generator=generator, device=d.device, dtype=d.dtype)
        extra.append(torch.minimum(torch.maximum(d + noise * depth_std, t_near.unsqueeze(-1)), t_far.unsqueeze(-1)))
    # the fine pass is the head at the sorted union of coarse and new samples: the coarse samples' outputs are
    # reused (the same values and, through both passes' losses, the same gradient as evaluating them again)
    fine_s = _merge(coarse_s, _evaluate(head, planes, origins, dirs, viewdir, torch.cat(extra, dim=-1), hit, lo, hi))
    return out_c, _shade(fine_s, t_far, dir_norm, background)
