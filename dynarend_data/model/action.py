"""Action decoder: plane heatmaps for translation, discretised Euler angles and gripper state from an MLP.

Translation: each plane of the triplane goes through ``conv3x3 -> ReLU -> conv1x1 -> pixel shuffle (x s) -> ReLU ->
conv3x3`` (shared over the planes; learned sub-pixel upsampling by ``s = heatmap_res / grid``) to one logit map per
plane. Targets are the ground-truth position projected onto each plane: a Gaussian (``heatmap_sigma`` pixels, RVT's
choice) normalised to sum 1; loss = cross-entropy with a softmax over each plane. At inference the three softmaxed
maps are broadcast and summed into a ``heatmap_res^3`` volume whose argmax cell centre is the position.

Rotation and gripper: the triplane is sampled at the position (ground truth in training, the argmax at inference),
summed over planes, and an MLP gives ``3 x bins`` Euler logits (extrinsic xyz, PerAct's discretisation:
``round((deg + 180) / res) mod bins``) and 2 gripper logits (0 closed, 1 open).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from torch import Tensor, nn

from dynarend_data.model.render import sample_triplane
from dynarend_data.model.triplane import normalize_points

__all__ = ["ActionDecoder", "bins_to_quat_xyzw", "decode_rotation_bins", "heatmap_targets", "quat_to_bins",
           "rotation_error_deg", "translation_ce"]


def quat_to_bins(quat_xyzw: np.ndarray, bin_deg: float) -> np.ndarray:
    """Discretise xyzw quaternions ``(..., 4)`` to extrinsic-xyz Euler bins ``(..., 3) int64`` (PerAct)."""
    from dynarend_data.geometry.se3 import matrix_to_euler_xyz, quat_xyzw_to_matrix

    deg = np.degrees(matrix_to_euler_xyz(quat_xyzw_to_matrix(quat_xyzw)))
    n = round(360.0 / bin_deg)
    return np.asarray(np.around((deg + 180.0) / bin_deg).astype(np.int64) % n)


def bins_to_quat_xyzw(bins: np.ndarray, bin_deg: float) -> np.ndarray:
    """Inverse of :func:`quat_to_bins` (bin centres)."""
    from dynarend_data.geometry.se3 import euler_xyz_to_matrix, matrix_to_quat_xyzw

    deg = np.asarray(bins, dtype=np.float64) * bin_deg - 180.0
    return matrix_to_quat_xyzw(euler_xyz_to_matrix(np.radians(deg)))


def decode_rotation_bins(logits: Tensor, how: str = "argmax") -> np.ndarray:
    """Euler bin coordinates ``(B, 3) float64`` of rotation logits ``(B, 3, bins)``.

    ``argmax``: each axis's most likely bin (PerAct, the paper). ``mean``: each axis's circular mean under its softmax
    (``atan2(sum p sin phi, sum p cos phi)`` over the bin centres ``phi``), a fractional bin: the expected angle,
    which for a broad unimodal distribution is far nearer the truth than its noisy peak. Both decode through
    :func:`bins_to_quat_xyzw` (fractional bins included).
    """
    if how == "argmax":
        return logits.argmax(dim=-1).cpu().numpy().astype(np.float64)
    if how != "mean":
        raise ValueError(f"decode_rotation_bins: how must be 'argmax' or 'mean', found {how!r}")
    n = logits.shape[-1]
    p = logits.float().softmax(dim=-1).cpu().numpy().astype(np.float64)
    phi = 2.0 * np.pi * np.arange(n) / n
    ang = np.arctan2((p * np.sin(phi)).sum(axis=-1), (p * np.cos(phi)).sum(axis=-1))
    return np.asarray(np.mod(ang / (2.0 * np.pi) * n, n))


def rotation_error_deg(bins: np.ndarray, quat_xyzw: np.ndarray, bin_deg: float) -> np.ndarray:
    """Geodesic angle in degrees between the rotations of ``bins (..., 3)`` (fractional too) and ``quat_xyzw``."""
    from dynarend_data.geometry.se3 import quat_xyzw_to_matrix, rotation_distance

    Rp = quat_xyzw_to_matrix(bins_to_quat_xyzw(bins, bin_deg))
    return np.degrees(rotation_distance(Rp, quat_xyzw_to_matrix(quat_xyzw)))


def heatmap_targets(pos: Tensor, lo: Tensor, hi: Tensor, res: int, sigma: float) -> Tensor:
    """Gaussian targets ``(B, 3, res, res)`` (each map sums to 1) of positions ``(B, 3)`` on the xy, xz, yz planes."""
    uv = (pos - lo) / (hi - lo) * res - 0.5  # continuous pixel coordinates, centres at integers
    r = torch.arange(res, device=pos.device, dtype=pos.dtype)
    maps = []
    for a, b in ((0, 1), (0, 2), (1, 2)):
        ga = torch.exp(-0.5 * ((r - uv[:, a : a + 1]) / sigma) ** 2)  # (B, res) rows
        gb = torch.exp(-0.5 * ((r - uv[:, b : b + 1]) / sigma) ** 2)
        m = ga.unsqueeze(2) * gb.unsqueeze(1)
        maps.append(m / m.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12))
    return torch.stack(maps, dim=1)


class ActionDecoder(nn.Module):
    """Heatmaps over the three planes and rotation / gripper logits at a queried position."""

    def __init__(self, dim: int, hidden: int, grid: int, heatmap_res: int, rotation_bins: int) -> None:
        super().__init__()
        s = heatmap_res // grid
        self.scale = s
        self.heat = nn.Sequential(
            nn.Conv2d(dim, hidden, 3, padding=1), nn.ReLU(),
            nn.Conv2d(hidden, hidden * s * s, 1), nn.PixelShuffle(s), nn.ReLU(),
            nn.Conv2d(hidden, 1, 3, padding=1),
        )
        self.bins = rotation_bins
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 3 * rotation_bins + 2))

    def heatmaps(self, planes: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        """Logits ``(B, 3, res, res)`` of the xy, xz, yz planes."""
        B = planes[0].shape[0]
        x = torch.cat(planes, dim=0)
        h = self.heat(x).squeeze(1)
        return h.reshape(3, B, *h.shape[1:]).transpose(0, 1)

    def query(self, planes: tuple[Tensor, Tensor, Tensor], pos: Tensor, lo: Tensor,
              hi: Tensor) -> tuple[Tensor, Tensor]:
        """Rotation logits ``(B, 3, bins)`` and gripper logits ``(B, 2)`` at positions ``(B, 3)``."""
        f = sample_triplane(planes, normalize_points(pos, lo, hi).unsqueeze(1)).squeeze(1)
        out = self.mlp(f)
        return out[:, : 3 * self.bins].reshape(-1, 3, self.bins), out[:, 3 * self.bins :]

    @staticmethod
    def decode_position(logits: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
        """Argmax position ``(B, 3)`` of the summed 3D heatmap ``p_xy[i,j] + p_xz[i,k] + p_yz[j,k]``."""
        B, _, n, _ = logits.shape
        p = logits.float().flatten(2).softmax(dim=-1).reshape(B, 3, n, n)
        vol = p[:, 0, :, :, None] + p[:, 1, :, None, :] + p[:, 2, None, :, :]
        idx = vol.flatten(1).argmax(dim=1)
        i, j, k = idx // (n * n), (idx // n) % n, idx % n
        cell = torch.stack([i, j, k], dim=-1).to(lo.dtype)
        return lo + (cell + 0.5) / n * (hi - lo)


def translation_ce(logits: Tensor, targets: Tensor) -> Tensor:
    """Cross-entropy of plane logits ``(B, 3, n, n)`` against target distributions (mean over planes, batch)."""
    logp = F.log_softmax(logits.float().flatten(2), dim=-1)
    return -(targets.flatten(2) * logp).sum(dim=-1).mean()

