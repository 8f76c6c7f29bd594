"""``CONFIG.yaml`` of ``dynarend train``: a model preset with field overrides and the trainer's config.

```yaml
format: dynarend.train          # optional in a hand-written file
format_version: 1               # optional
preset: tiny                    # paper | tiny
model: {mask_ratio: 0.5}        # ModelConfig fields (dynarend_data/model/config.py) over the preset
train: {phase: pretrain, steps: 300, batch_size: 8}
```
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, model_validator

from dynarend_data.formats.base import Frozen, Manifest

__all__ = ["LossWeights", "TrainConfig", "TrainJob"]


class LossWeights(Frozen):
    """Loss weights (paper defaults).

    ``L = recon * L_recon + pred * L_pred`` with ``L_x = rgb * MSE(rgb) + sem * MSE(semantic) + depth *
    SiLog(depth)``; finetuning ``trans * CE + rot * CE + gripper * CE``.

    Attributes:
        rgb: colour MSE in each rendering loss.
        sem: semantic-feature MSE in each rendering loss (with a teacher's features in the records).
        depth: SiLog depth loss in each rendering loss.
        recon: ``L_recon``, the masked reconstruction of the current views.
        pred: ``L_pred``, the future prediction of the next keyframe's views.
        coarse: the coarse rendering pass against the fine one (pixelNeRF / GNFactor sum both).
        trans: finetuning: cross-entropy of the translation heatmap.
        rot: finetuning: cross-entropy of the three Euler-angle bins.
        gripper: finetuning: cross-entropy of the gripper open/closed logit.
        termination: DS-NeRF's ray-termination loss against the target depth (0 = off: the paper's losses).
    """

    rgb: float = Field(1.0, ge=0)
    sem: float = Field(0.1, ge=0)
    depth: float = Field(0.01, ge=0)
    recon: float = Field(1.0, ge=0)
    pred: float = Field(1.0, ge=0)
    coarse: float = Field(1.0, ge=0)
    trans: float = Field(1.0, ge=0)
    rot: float = Field(1.0, ge=0)
    gripper: float = Field(1.0, ge=0)
    termination: float = Field(0.0, ge=0)


class TrainConfig(Frozen):
    """How a run trains: phase, schedule, optimiser, data, augmentation, logging, checkpoints.

    Attributes:
        phase: ``pretrain`` (masked reconstruction + future prediction by rendering) or ``finetune`` (actions).
        init_from: a checkpoint folder or run folder whose weights start the run (finetune from pretraining);
            None starts from scratch (the ablation).
        steps: optimiser steps (paper: ~60k pretraining, ~30k finetuning).
        batch_size: samples per step and process (paper: 256 over 8 GPUs in all; the global batch is
            ``batch_size * world_size``).
        lr: peak learning rate (paper 1e-4), reached after ``warmup_steps`` of linear warm-up, then cosine decay to
            ``min_lr``.
        min_lr: the learning rate the cosine schedule ends at.
        warmup_steps: steps of linear warm-up from 0 to ``lr``.
        weight_decay: AdamW weight decay (not applied to biases, norms, embeddings and the mask token).
        betas: AdamW betas.
        grad_clip: gradient norm clip (0 = off).
        rays_per_view: pixels sampled per target view and step (paper's ray batch: 32).
        augment: SE(3) augmentation of points, camera poses and actions together.
        aug_translation: largest translation per axis in metres (paper 0.125).
        aug_rotation_deg: largest rotation about z in degrees (paper 45), about the workspace centre.
        holdout_every: every ``holdout_every``-th sample (index ``g % holdout_every == holdout_every - 1``) is held
            out of training and used for evaluation; 0 holds nothing out.
        eval_every: evaluate on held-out samples every this many steps (0: only at the end).
        eval_samples: held-out samples per evaluation (0: all).
        log_every: steps between metric lines.
        checkpoint_every: steps between checkpoints (one is always written at the end).
        keep_checkpoints: checkpoints kept (oldest removed).
        num_workers: DataLoader workers (the data order and augmentation do not depend on it).
        seed: seed of the data order, augmentation, masking and ray sampling.
        device: ``auto`` (CUDA when available), ``cpu`` or ``cuda``.
        amp: ``auto`` (bf16 autocast on CUDA), ``bf16`` or ``off``.
        compile: wrap the model in ``torch.compile``.
        losses: loss weights.
        silog_variance_focus: SiLog's lambda (0.85 as BTS / AdaBins).
        silog_scale: SiLog's scale (10 as BTS / AdaBins).
    """

    phase: Literal["pretrain", "finetune"] = "pretrain"
    init_from: str | None = None
    steps: int = Field(60_000, ge=1)
    batch_size: int = Field(32, ge=1)
    lr: float = Field(1e-4, gt=0)
    min_lr: float = Field(0.0, ge=0)
    warmup_steps: int = Field(1000, ge=0)
    weight_decay: float = Field(0.05, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)
    grad_clip: float = Field(1.0, ge=0)
    rays_per_view: int = Field(32, ge=1)
    augment: bool = True
    aug_translation: float = Field(0.125, ge=0)
    aug_rotation_deg: float = Field(45.0, ge=0, le=180)
    holdout_every: int = Field(10, ge=0)
    eval_every: int = Field(0, ge=0)
    eval_samples: int = Field(16, ge=0)
    log_every: int = Field(10, ge=1)
    checkpoint_every: int = Field(1000, ge=1)
    keep_checkpoints: int = Field(3, ge=1)
    num_workers: int = Field(0, ge=0)
    seed: int = 0
    device: Literal["auto", "cpu", "cuda"] = "auto"
    amp: Literal["auto", "bf16", "off"] = "auto"
    compile: bool = False
    losses: LossWeights = LossWeights()
    silog_variance_focus: float = Field(0.85, ge=0, le=1)
    silog_scale: float = Field(10.0, gt=0)

    @model_validator(mode="after")
    def _check(self) -> TrainConfig:
        if self.holdout_every == 1:
            raise ValueError("holdout_every: 1 would hold out every sample; use 0 (none) or >= 2")
        if self.min_lr > self.lr:
            raise ValueError(f"min_lr: expected <= lr ({self.lr}), found {self.min_lr}")
        return self



class TrainJob(Manifest):
    """A training run's configuration: model preset and overrides, trainer settings."""

    FORMAT = "dynarend.train"
    VERSION = 1
    FILENAME = "config.json"

    preset: str = Field("tiny", description="model preset: 'paper' or 'tiny'")
    model: dict[str, Any] = Field(default_factory=dict,
                                  description="ModelConfig fields overriding the preset (see docs/trainer.md)")
    train: TrainConfig = TrainConfig()

    @classmethod
    def load(cls, path: Path) -> TrainJob:
        """Read a YAML (or JSON) config; ``format`` and ``format_version`` may be left out of a hand-written one."""
        job = cls.load_yaml(path, "a training config YAML", empty_ok=True)
        job.model_cfg(source=str(path))
        return job

    def model_cfg(self, *, source: str = "config") -> Any:
        """The resolved :class:`~dynarend_data.model.config.ModelConfig` (ConfigError naming ``model.<field>``)."""
        from dynarend_data.errors import ConfigError, FormatError
        from dynarend_data.model.config import model_config

        try:
            return model_config(self.preset, **self.model)
        except ConfigError as err:
            msg = str(err).replace("field '", "field 'model.")
            raise FormatError(f"{source}: {msg}") from err
        except TypeError as err:  # pragma: no cover - non-string keys
            raise FormatError(f"{source}: field 'model': {err}") from err
