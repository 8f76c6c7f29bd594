"""Losses and metrics: MSE (RGB, semantic), SiLog depth, PSNR, depth AbsRel; all over masked rays."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["abs_rel", "masked_mse", "psnr", "silog", "termination"]


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Mean squared error over ``mask (...)`` rays of ``(..., D)`` values (0 when the mask is empty)."""
    m = mask.to(pred.dtype)
    err = ((pred - target) ** 2).mean(dim=-1)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def silog(pred: Tensor, target: Tensor, mask: Tensor, *, variance_focus: float = 0.85, scale: float = 10.0,
          eps: float = 1e-6) -> Tensor:
    """Scale-invariant log loss (Eigen et al. 2014, in the form of BTS / AdaBins / ZoeDepth).

    ``g = log(pred) - log(target)`` over the masked rays; ``scale * sqrt(mean(g^2) - variance_focus * mean(g)^2)``.
    With ``variance_focus = 1`` it is fully scale invariant, with 0 it is the RMS log error.
    """
    m = mask & (target > eps)
    if not bool(m.any()):
        return pred.sum() * 0.0
    g = torch.log(pred[m].clamp_min(eps)) - torch.log(target[m])
    d = (g**2).mean() - variance_focus * g.mean() ** 2
    return scale * torch.sqrt(d.clamp_min(0.0) + eps)


def termination(weights: Tensor, t: Tensor, target: Tensor, mask: Tensor, *, sigma: float = 0.02,
                eps: float = 1e-5) -> Tensor:
    """Ray-termination loss of depth-supervised NeRF (DS-NeRF, Deng et al. 2022) over the masked rays.

    Cross-entropy ``-sum_i q_i log(w_i + eps)`` between the compositing weights ``w (..., S)`` at samples
    ``t (..., S)`` and ``q``, a Gaussian of standard deviation ``sigma`` (metres along the ray parameter, i.e. camera
    z) around the measured depth ``target (...)``, discretised on the same intervals (``q_i ~ g(t_i) d_i``). Unlike a
    loss on the expected depth, which a weight spread evenly around the surface also satisfies, it asks for the
    weight *at* the surface.
    """
    m = mask & (target > 0)
    if not bool(m.any()):
        return weights.sum() * 0.0
    w, tt, d = weights[m].float(), t[m].float(), target[m].float().unsqueeze(-1)
    width = torch.cat([tt[:, 1:] - tt[:, :-1], tt[:, -1:] - tt[:, -2:-1]], dim=-1).clamp_min(0.0)
    q = torch.exp(-0.5 * ((tt - d) / sigma) ** 2) * width
    q = q / q.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    return -(q * torch.log(w + eps)).sum(dim=-1).mean()


def psnr(pred: Tensor, target: Tensor, mask: Tensor) -> float:
    """PSNR in dB of colours in [0, 1] over the masked rays."""
    mse = float(masked_mse(pred.float(), target.float(), mask))
    return 10.0 * math.log10(1.0 / max(mse, 1e-10))


def abs_rel(pred: Tensor, target: Tensor, mask: Tensor) -> float:
    """Mean ``|pred - target| / target`` over masked rays with ``target > 0``."""
    m = mask & (target > 0)
    if not bool(m.any()):
        return float("nan")
    return float(((pred[m] - target[m]).abs() / target[m]).mean())
