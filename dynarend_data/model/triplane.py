"""Points -> per-point MLP features -> voxel grid -> axis-aligned max pooling onto three planes; masking.

Grid and plane conventions (``n = grid``): voxel ``(i, j, k)`` covers ``[lo + i s, lo + (i + 1) s)`` along x, y, z
(``s = (hi - lo) / n`` per axis). The three planes, as tensors ``(B, C, rows, cols)``:

* ``f_xy``: rows x index i, cols y index j (max over z);
* ``f_xz``: rows x index i, cols z index k (max over y);
* ``f_yz``: rows y index j, cols z index k (max over x).

Tokens are the planes' cells in that order, row-major: ``3 * n^2`` tokens. Max pooling the voxel grid along an axis
equals scatter-max of the points straight onto the plane (max of maxima), which is what :func:`points_to_triplane`
computes (with ``torch.Tensor.scatter_reduce``, no extension); :func:`voxel_max_pool` builds the full grid first and
is kept for tests and inspection. Empty cells are 0.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dynarend_data.model.kernels import scatter_amax

__all__ = ["PointEncoder", "TriplaneMasker", "normalize_points", "plane_tokens", "points_to_triplane",
           "tokens_to_planes", "voxel_indices", "voxel_max_pool"]


def normalize_points(points: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """Map base-frame points ``(..., 3)`` into ``[-1, 1]^3`` over the workspace box."""
    return 2.0 * (points - lo) / (hi - lo) - 1.0


def voxel_indices(points: Tensor, lo: Tensor, hi: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """Voxel index ``(..., 3) int64`` of each point and whether it lies inside the box ``(...,) bool``."""
    rel = (points - lo) / (hi - lo)
    inside = ((rel >= 0) & (rel < 1)).all(dim=-1)
    idx = (rel * n).floor().long().clamp(0, n - 1)
    return idx, inside


class PointEncoder(nn.Module):
    """Per-point MLP: ``[xyz in [-1, 1], rgb in [0, 1]] (6) -> hidden... -> C`` (Linear, LayerNorm, ReLU)."""

    def __init__(self, hidden: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        d = 6
        for h in hidden:
            layers += [nn.Linear(d, h), nn.LayerNorm(h), nn.ReLU()]
            d = h
        layers.append(nn.Linear(d, out_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, xyz_norm: Tensor, rgb: Tensor) -> Tensor:
        """Features ``(B, N, C)`` of points ``(B, N, 3)`` with colours ``(B, N, 3)``."""
        return self.mlp(torch.cat([xyz_norm, rgb], dim=-1))


def _scatter_max(feats: Tensor, cell: Tensor, valid: Tensor, cells: int) -> Tensor:
    """Max of ``feats (B, N, C)`` per ``cell (B, N)`` in ``[0, cells)``; invalid points dropped; empty = 0.

    Training on the CPU runs the C kernel (:func:`~dynarend_data.model.kernels.scatter_amax`): the same values and
    gradients as torch's ``scatter_reduce``, whose backward is 3.5x its forward here (15 % of a tiny step).
    """
    B, _, C = feats.shape
    flat = cell + torch.arange(B, device=cell.device).unsqueeze(1) * cells
    flat = torch.where(valid, flat, torch.full_like(flat, B * cells))  # a dump row for invalid points
    out = scatter_amax(feats.reshape(-1, C), flat.reshape(-1), B * cells + 1)
    return out[:-1].reshape(B, cells, C)


def points_to_triplane(feats: Tensor, points: Tensor, valid: Tensor, lo: Tensor, hi: Tensor,
                       n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Scatter-max point features onto the three planes.

    Args:
        feats: ``(B, N, C)`` point features.
        points: ``(B, N, 3)`` base-frame points.
        valid: ``(B, N) bool``: real (not padding) points; points outside the box are dropped too.
        lo: ``(3,)`` box lower corner.
        hi: ``(3,)`` box upper corner.
        n: grid size.

    Returns:
        ``(f_xy, f_xz, f_yz)``, each ``(B, C, n, n)``.
    """
    idx, inside = voxel_indices(points, lo, hi, n)
    ok = valid & inside
    i, j, k = idx[..., 0], idx[..., 1], idx[..., 2]
    B, _, C = feats.shape
    planes = []
    for r, c in ((i, j), (i, k), (j, k)):
        p = _scatter_max(feats, r * n + c, ok, n * n)
        planes.append(p.transpose(1, 2).reshape(B, C, n, n))
    return planes[0], planes[1], planes[2]


def voxel_max_pool(feats: Tensor, points: Tensor, valid: Tensor, lo: Tensor, hi: Tensor,
                   n: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Scatter-max into the full ``(B, C, n, n, n)`` voxel grid, then max-pool along z, y and x.

    Empty voxels are left out of the pooling (a column without any point gives 0), so the planes equal
    :func:`points_to_triplane`'s, which pools the points directly; the model uses that one (no ``n^3`` grid).

    Returns:
        ``(grid, f_xy, f_xz, f_yz)``.
    """
    idx, inside = voxel_indices(points, lo, hi, n)
    ok = valid & inside
    cell = (idx[..., 0] * n + idx[..., 1]) * n + idx[..., 2]
    B, _, C = feats.shape
    occupied = _scatter_max(ok.unsqueeze(-1).to(feats.dtype), cell, ok, n**3).squeeze(-1) > 0
    vox = _scatter_max(feats, cell, ok, n**3)
    neg = torch.finfo(feats.dtype).min
    vox_m = torch.where(occupied.unsqueeze(-1), vox, torch.full_like(vox, neg))
    g = vox_m.transpose(1, 2).reshape(B, C, n, n, n)
    planes = [g.amax(dim=4), g.amax(dim=3), g.amax(dim=2)]
    planes = [torch.where(p == neg, torch.zeros_like(p), p) for p in planes]
    return vox.transpose(1, 2).reshape(B, C, n, n, n), planes[0], planes[1], planes[2]


def plane_tokens(f_xy: Tensor, f_xz: Tensor, f_yz: Tensor) -> Tensor:
    """Planes ``(B, C, n, n)`` x 3 -> tokens ``(B, 3 n^2, C)`` (xy, xz, yz; row-major)."""
    return torch.cat([p.flatten(2).transpose(1, 2) for p in (f_xy, f_xz, f_yz)], dim=1)


def tokens_to_planes(tokens: Tensor, n: int) -> tuple[Tensor, Tensor, Tensor]:
    """Inverse of :func:`plane_tokens`."""
    B, _, C = tokens.shape
    parts = tokens.split(n * n, dim=1)
    planes = [p.transpose(1, 2).reshape(B, C, n, n) for p in parts]
    return planes[0], planes[1], planes[2]


class TriplaneMasker(nn.Module):
    """Replace a random ``ratio`` of the tokens of each sample with a learnable mask embedding (MAE-style count)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.mask_token = nn.Parameter(torch.zeros(dim))
        nn.init.normal_(self.mask_token, std=0.02)

    def forward(self, tokens: Tensor, ratio: float, generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
        """Masked tokens ``(B, T, C)`` and the mask ``(B, T) bool`` (True = replaced); exactly ``round(ratio T)``."""
        B, T, _ = tokens.shape
        n_mask = round(ratio * T)
        noise = torch.rand(B, T, generator=generator, device=tokens.device)
        rank = noise.argsort(dim=1).argsort(dim=1)
        mask = rank < n_mask
        out = torch.where(mask.unsqueeze(-1), self.mask_token.to(tokens.dtype).expand_as(tokens), tokens)
        return out, mask
