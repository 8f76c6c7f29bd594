"""The DynaRend model: points -> triplane -> mask -> E_recon -> E_pred -> rendering (pretrain) or actions (finetune).

``forward(batch, mode=...)`` is the single entry point (what DDP wraps):

* ``mode="pretrain"``: masked triplane -> ``V_now = E_recon(masked, l)``, ``V_future = E_pred(V_now, l)``; the rays of
  the current-frame target view are rendered from ``V_now``, those of the next-keyframe view from ``V_future``.
* ``mode="finetune"``: no masking; ``V_future`` feeds the action decoder (heatmaps; rotation and gripper logits at
  the ground-truth position, and at the predicted one when ``predict=True``).

Inputs (a dict, see :mod:`dynarend_data.train.data`): ``points (B, N, 3)`` base frame, ``colors (B, N, 3)`` in
[0, 1], ``point_valid (B, N) bool``, ``lang (B, L, Dl)``, ``lang_valid (B, L) bool``, ``proprio (B, P)`` (with
``model.proprio``); pretraining adds
``t_origins, t_dirs, k_origins, k_dirs (B, R, 3)``; finetuning ``action_pos (B, 3)``.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from dynarend_data.model.action import ActionDecoder
from dynarend_data.model.config import ModelConfig
from dynarend_data.model.render import RenderHead, RenderOutput, render_rays
from dynarend_data.model.transformer import TriplaneTransformer
from dynarend_data.model.triplane import (
    PointEncoder,
    TriplaneMasker,
    normalize_points,
    plane_tokens,
    points_to_triplane,
    tokens_to_planes,
)

__all__ = ["PROPRIO_DIMS", "DynaRend", "Planes", "parameter_counts"]

Planes = tuple[Tensor, Tensor, Tensor]

#: Width of the proprioceptive input per ``ModelConfig.proprio`` (``gripper``: the open state as -1 / +1).
PROPRIO_DIMS = {"none": 0, "gripper": 1}


class DynaRend(nn.Module):
    """The triplane encoder (point MLP, mask token, E_recon, E_pred), the render head and the action decoder.

    Args:
        cfg: the model configuration.
        language_dim: width of the language encoder's tokens (``cfg.language_dim`` for the hashing encoder).
    """

    lo: Tensor
    hi: Tensor

    def __init__(self, cfg: ModelConfig, language_dim: int | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        C = cfg.width
        ld = cfg.language_dim if language_dim is None else language_dim
        self.register_buffer("lo", torch.tensor(cfg.workspace_min, dtype=torch.float32), persistent=False)
        self.register_buffer("hi", torch.tensor(cfg.workspace_max, dtype=torch.float32), persistent=False)
        self.point_encoder = PointEncoder(cfg.point_hidden, C)
        self.masker = TriplaneMasker(C)
        self.plane_embed = nn.Parameter(torch.zeros(3, C))
        nn.init.normal_(self.plane_embed, std=0.02)
        kw: dict[str, Any] = dict(qk_norm=cfg.qk_norm, theta=cfg.rope_theta)
        self.recon = TriplaneTransformer(C, cfg.recon_layers, cfg.heads, cfg.mlp_hidden, ld, cfg.grid, **kw)
        self.pred = TriplaneTransformer(C, cfg.pred_layers, cfg.heads, cfg.mlp_hidden, ld, cfg.grid, **kw)
        self.render_head = RenderHead(C, cfg.render_width, cfg.render_layers, cfg.semantic_dim)
        self.action = ActionDecoder(C, cfg.action_hidden, cfg.grid, cfg.heatmap_res, cfg.rotation_bins)
        p_dim = PROPRIO_DIMS[cfg.proprio]
        self.proprio: nn.Linear | None = nn.Linear(p_dim, C) if p_dim else None
        self.apply(_init)
        if self.proprio is not None:  # starts as "no input": a checkpoint trained without it behaves the same
            nn.init.zeros_(self.proprio.weight)
            nn.init.zeros_(self.proprio.bias)

    # ------------------------------------------------------------------------------------------------ encoder
    def triplane(self, points: Tensor, colors: Tensor, valid: Tensor) -> Tensor:
        """Triplane tokens ``(B, 3 n^2, C)`` of a point cloud (before masking and plane embeddings)."""
        feats = self.point_encoder(normalize_points(points, self.lo, self.hi), colors)
        return plane_tokens(*points_to_triplane(feats, points, valid, self.lo, self.hi, self.cfg.grid))

    def encode(self, batch: dict[str, Any], *, mask_ratio: float,
               generator: torch.Generator | None = None) -> tuple[Planes, Planes, Tensor | None]:
        """``(V_now, V_future, mask)``: planes ``(B, C, n, n)`` x 3 each, and the token mask (None unmasked)."""
        n = self.cfg.grid
        tok = self.triplane(batch["points"], batch["colors"], batch["point_valid"])
        mask = None
        if mask_ratio > 0:
            tok, mask = self.masker(tok, mask_ratio, generator)
        tok = tok + self.plane_embed.repeat_interleave(n * n, dim=0).to(tok.dtype)
        if self.proprio is not None:
            if "proprio" not in batch:
                raise ValueError(f"batch: model.proprio is {self.cfg.proprio!r}, but the batch has no 'proprio'")
            tok = tok + self.proprio(batch["proprio"].to(tok.dtype)).unsqueeze(1)
        lang, lang_valid = batch["lang"], batch["lang_valid"]
        now = self.recon(tok, lang, lang_valid)
        fut = self.pred(now, lang, lang_valid)
        return tokens_to_planes(now, n), tokens_to_planes(fut, n), mask

    # ----------------------------------------------------------------------------------------------- heads
    def render(self, planes: Planes, origins: Tensor, dirs: Tensor, *, deterministic: bool,
               generator: torch.Generator | None = None) -> tuple[RenderOutput, RenderOutput | None]:
        """Render rays ``(B, R, 3)``: coarse and fine passes (see :func:`~dynarend_data.model.render.render_rays`)."""
        c = self.cfg
        planes_f = tuple(p.float() for p in planes)
        return render_rays(self.render_head, (planes_f[0], planes_f[1], planes_f[2]), origins.float(),
                           dirs.float(), self.lo, self.hi, coarse=c.coarse_samples,
                           fine_uniform=c.fine_uniform_samples, fine_depth=c.fine_depth_samples,
                           fine_mode=c.fine_uniform_mode, depth_std=c.depth_std, background=c.background,
                           deterministic=deterministic, generator=generator)

    def forward(self, batch: dict[str, Any], *, mode: str, mask_ratio: float | None = None, predict: bool = False,
                generator: torch.Generator | None = None) -> dict[str, Any]:
        """Run one phase's forward pass (see the module docstring); returns a dict of outputs."""
        if mode == "pretrain":
            ratio = self.cfg.mask_ratio if mask_ratio is None else mask_ratio
            now, fut, mask = self.encode(batch, mask_ratio=ratio if self.training else 0.0, generator=generator)
            det = not self.training
            t_out = self.render(now, batch["t_origins"], batch["t_dirs"], deterministic=det, generator=generator)
            k_out = self.render(fut, batch["k_origins"], batch["k_dirs"], deterministic=det, generator=generator)
            return {"t": t_out, "k": k_out, "mask": mask, "now": now, "future": fut}
        if mode == "finetune":
            _, fut, _ = self.encode(batch, mask_ratio=0.0)
            out: dict[str, Any] = {"heatmaps": self.action.heatmaps(fut), "future": fut}
            if "action_pos" in batch:
                out["rot"], out["grip"] = self.action.query(fut, batch["action_pos"], self.lo, self.hi)
            if predict:
                pos = ActionDecoder.decode_position(out["heatmaps"], self.lo, self.hi)
                out["pred_pos"] = pos
                out["pred_rot"], out["pred_grip"] = self.action.query(fut, pos, self.lo, self.hi)
            return out
        raise ValueError(f"mode: expected 'pretrain' or 'finetune', found {mode!r}")

    def phase_parameters(self, phase: str) -> dict[str, nn.Parameter]:
        """The parameters a phase trains (name -> parameter): everything but the other phase's head."""
        skip = ("action.",) if phase == "pretrain" else ("render_head.", "masker.")
        return {n: p for n, p in self.named_parameters() if not n.startswith(skip)}


def _init(m: nn.Module) -> None:
    if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def parameter_counts(model: DynaRend) -> dict[str, int]:
    """Parameters per part and in all.

    Keys: ``point_encoder``, ``mask_token``, ``plane_embed``, ``recon``, ``pred``, ``render_head``, ``action``,
    ``proprio`` (with ``model.proprio``), ``total``.
    """
    parts: dict[str, nn.Module] = {"point_encoder": model.point_encoder, "mask_token": model.masker,
                                   "recon": model.recon, "pred": model.pred, "render_head": model.render_head,
                                   "action": model.action}
    if model.proprio is not None:
        parts["proprio"] = model.proprio
    out = {k: sum(p.numel() for p in m.parameters()) for k, m in parts.items()}
    out["plane_embed"] = model.plane_embed.numel()
    out["total"] = sum(p.numel() for p in model.parameters())
    return out
