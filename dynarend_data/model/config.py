"""Configuration of the DynaRend triplane model (frozen, validated at construction, no torch import).

Two presets: ``paper`` (the architecture of the paper's Table 7: width 768, 12 heads, 4 + 4 layers, render head
width 768 with 2 residual layers, 16^3 grid, 128 coarse + 64 depth-guided + 64 fine samples) and ``tiny`` (the same
structure, narrow enough to train on a CPU in minutes). Every field can be overridden (:func:`model_config`).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, ValidationError, model_validator

from dynarend_data.formats.base import Frozen

__all__ = ["PRESETS", "ModelConfig", "model_config", "workspace_from_index"]


class ModelConfig(Frozen):
    """The DynaRend model: point encoder, triplane, E_recon / E_pred, render head, action decoder.

    Attributes:
        workspace_min: lower corner of the voxel grid (base frame, metres). The trainer takes it from the records
            index (the box the records' points were cropped to, :func:`workspace_from_index`) unless the job's
            ``model`` section sets it; the PerAct/RVT RLBench bounds otherwise.
        workspace_max: upper corner.
        grid: voxels per axis (H = W = D; paper 16).
        point_hidden: hidden widths of the per-point MLP (input xyz normalised to [-1, 1] and RGB in [0, 1]).
        width: triplane channels C = transformer width (paper 768).
        heads: attention heads (paper 12); ``width / heads`` must be even and split into three RoPE sections.
        recon_layers: Transformer blocks of E_recon (paper 4).
        pred_layers: Transformer blocks of E_pred (paper 4).
        mlp_ratio: SwiGLU hidden width / width (paper 4.0).
        qk_norm: RMS-normalise queries and keys per head (QK norm).
        rope_theta: RoPE base of each of the three axis sections (positions are voxel indices 0..grid-1).
        mask_ratio: fraction of the 3 * grid^2 triplane tokens replaced by the learnable mask token in pretraining.
        language: language encoder plugin (``hashing`` built in; ``clip`` with ``language_model``).
        language_model: local directory or hub id of the language model (``clip``).
        language_dim: token width of the ``hashing`` encoder (a CLIP encoder brings its own).
        language_max_tokens: language tokens per instruction (CLIP: 77).
        render_width: render head width (paper 768).
        render_layers: residual blocks of the render head (paper 2).
        coarse_samples: stratified samples per ray (paper 128).
        fine_depth_samples: depth-guided fine samples, Gaussian around the coarse depth (paper 64).
        fine_uniform_samples: the other fine samples (paper 64).
        fine_uniform_mode: ``importance`` (inverse-CDF of the coarse weights with uniform ``u``, GNFactor /
            pixelNeRF's ``n_fine``) or ``stratified`` (uniform over the ray's segment in the box).
        depth_std: standard deviation of the depth-guided samples, metres along z (pixelNeRF / GNFactor: 0.01).
        background: colour composited behind the rendered rays (0 = black).
        semantic_dim: channels C' of the semantic output (0: no semantic head; set from teacher features).
        heatmap_res: side of each plane's translation heatmap (a multiple of ``grid``).
        action_hidden: hidden width of the action decoder's convolutions and MLP.
        rotation_bin_deg: Euler angle bin width in degrees (360 must be a multiple).
        heatmap_sigma: standard deviation in heatmap pixels of the Gaussian translation target (RVT: 1.5).
        proprio: proprioceptive input added to every triplane token before E_recon: ``gripper`` (the current
            gripper open state, as RVT / PerAct / GNFactor give their policies) or ``none`` (the paper's text:
            points and language only). Its projection starts at zero, so a checkpoint without it loads unchanged.
    """

    workspace_min: tuple[float, float, float] = (-0.3, -0.5, 0.6)
    workspace_max: tuple[float, float, float] = (0.7, 0.5, 1.6)
    grid: int = Field(16, ge=2, le=128)
    point_hidden: tuple[int, ...] = (64, 128)
    width: int = Field(768, ge=6)
    heads: int = Field(12, ge=1)
    recon_layers: int = Field(4, ge=1)
    pred_layers: int = Field(4, ge=1)
    mlp_ratio: float = Field(4.0, gt=0)
    qk_norm: bool = True
    rope_theta: float = Field(100.0, gt=1.0)
    mask_ratio: float = Field(0.5, ge=0.0, le=1.0)
    language: str = "hashing"
    language_model: str | None = None
    language_dim: int = Field(512, ge=1)
    language_max_tokens: int = Field(77, ge=1)
    render_width: int = Field(768, ge=1)
    render_layers: int = Field(2, ge=0)
    coarse_samples: int = Field(128, ge=2)
    fine_depth_samples: int = Field(64, ge=0)
    fine_uniform_samples: int = Field(64, ge=0)
    fine_uniform_mode: Literal["importance", "stratified"] = "importance"
    depth_std: float = Field(0.01, gt=0)
    background: float = Field(0.0, ge=0.0, le=1.0)
    proprio: Literal["none", "gripper"] = "gripper"
    semantic_dim: int = Field(0, ge=0)
    heatmap_res: int = Field(64, ge=2)
    action_hidden: int = Field(256, ge=1)
    rotation_bin_deg: float = Field(5.0, gt=0, le=180)
    heatmap_sigma: float = Field(1.5, gt=0)

    @model_validator(mode="after")
    def _check(self) -> ModelConfig:
        lo, hi = self.workspace_min, self.workspace_max
        if not all(a < b for a, b in zip(lo, hi)):
            raise ValueError(f"workspace: expected workspace_min < workspace_max per axis, found {lo} / {hi}")
        if self.width % self.heads:
            raise ValueError(f"width: expected a multiple of heads ({self.heads}), found {self.width}")
        hd = self.width // self.heads
        if hd % 2 or hd // 2 < 3:
            raise ValueError(f"width / heads: expected an even head width >= 6 (three RoPE sections), found {hd}")
        if self.heatmap_res % self.grid:
            raise ValueError(f"heatmap_res: expected a multiple of grid ({self.grid}), found {self.heatmap_res}")
        n = 360.0 / self.rotation_bin_deg
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"rotation_bin_deg: 360 must be a multiple of it, found {self.rotation_bin_deg}")
        return self

    @property
    def rotation_bins(self) -> int:
        """Bins per Euler angle."""
        return round(360.0 / self.rotation_bin_deg)

    @property
    def tokens(self) -> int:
        """Triplane tokens: 3 * grid^2."""
        return 3 * self.grid * self.grid

    @property
    def head_dim(self) -> int:
        """Channels per attention head."""
        return self.width // self.heads

    @property
    def mlp_hidden(self) -> int:
        """SwiGLU hidden width: ``int(width * mlp_ratio)`` (timm's convention)."""
        return int(self.width * self.mlp_ratio)


#: Preset name -> field values (``paper`` is the default of every field).
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "tiny": dict(
        width=48, heads=4, recon_layers=2, pred_layers=2, mlp_ratio=4.0, point_hidden=(32, 48), language_dim=32,
        language_max_tokens=8, render_width=48, render_layers=2, coarse_samples=32, fine_depth_samples=16,
        fine_uniform_samples=16, heatmap_res=64, action_hidden=48, mask_ratio=0.25,
    ),
}


def workspace_from_index(index: Any) -> dict[str, tuple[float, float, float]]:
    """The ``workspace_min``/``workspace_max`` model fields of a records index (empty when it names no box).

    Args:
        index: a :class:`~dynarend_data.formats.records.RecordsIndex`: its ``workspace`` record, else the
            ``workspace_min``/``workspace_max`` of its ``config``.
    """
    ws = getattr(index, "workspace", None)
    if ws is not None:
        a, b = [float(v) for v in ws.lower], [float(v) for v in ws.upper]
        return {"workspace_min": (a[0], a[1], a[2]), "workspace_max": (b[0], b[1], b[2])}
    cfg = getattr(index, "config", None) or {}
    lo, hi = cfg.get("workspace_min"), cfg.get("workspace_max")
    if lo is not None and hi is not None:
        return {"workspace_min": (float(lo[0]), float(lo[1]), float(lo[2])),
                "workspace_max": (float(hi[0]), float(hi[1]), float(hi[2]))}
    return {}


def model_config(preset: str = "paper", **overrides: Any) -> ModelConfig:
    """Build a :class:`ModelConfig` from a preset and field overrides.

    Raises:
        ConfigError: an unknown preset or an invalid field (the message names it).
    """
    from dynarend_data.errors import ConfigError
    from dynarend_data.formats.base import describe_validation_error

    if preset not in PRESETS:
        raise ConfigError(f"model preset: expected one of {sorted(PRESETS)}, found {preset!r}")
    try:
        return ModelConfig(**{**PRESETS[preset], **overrides})
    except ValidationError as err:
        raise ConfigError(f"model config: {describe_validation_error(err)}") from err
