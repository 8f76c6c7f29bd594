"""Evaluation on held-out samples: rendering metrics on whole target views, action metrics.

Rendering: for each sample, target view 0 at t is rendered from ``V_now`` and view 0 at the next keyframe from
``V_future`` (deterministic samples, no masking, no augmentation), at the records' resolution. Metrics are pooled
over the pixels with valid depth whose point lies inside the workspace (the pixels the model is trained on): PSNR,
the PSNR of the best constant colour (each view's mean target colour: the constant-colour baseline) and depth
AbsRel. Actions: translation error (argmax of the summed 3D heatmap; mean and median over the samples), rotation
(all three Euler bins right, and the geodesic error of the decoded bins) and gripper accuracy, with rotation and
gripper decoded at the predicted position.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dynarend_data.model.action import ActionDecoder, rotation_error_deg
from dynarend_data.model.dynarend import DynaRend
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.train.data import PrepConfig, _valid_pixels, collate, prepare_sample, view_rays

__all__ = ["EvalImage", "EvalResult", "evaluate", "render_view"]


@dataclass
class EvalImage:
    """One rendered view beside its target: ``(H, W, 3)`` float RGB in [0, 1], depth in metres, valid mask."""

    key: str
    which: str
    target_rgb: np.ndarray
    rgb: np.ndarray
    target_depth: np.ndarray
    depth: np.ndarray
    valid: np.ndarray


@dataclass
class EvalResult:
    """Metrics (name -> value) and the first rendered views."""

    metrics: dict[str, float]
    images: list[EvalImage] = field(default_factory=list)


@torch.no_grad()
def render_view(model: DynaRend, planes: Any, K: np.ndarray, T_base_cam: np.ndarray, H: int, W: int, *,
                chunk: int = 2048) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a whole ``H x W`` view of one sample's planes: RGB ``(H, W, 3)``, depth ``(H, W)``, acc ``(H, W)``."""
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    o, d = view_rays(K, T_base_cam, uv)
    dev = planes[0].device
    rgb, depth, acc = [], [], []
    for a in range(0, len(uv), chunk):
        oc = torch.from_numpy(o[a : a + chunk]).to(dev).unsqueeze(0)
        dc = torch.from_numpy(d[a : a + chunk]).to(dev).unsqueeze(0)
        c, f = model.render(planes, oc, dc, deterministic=True)
        out = f if f is not None else c
        rgb.append(out.rgb[0].float().cpu())
        depth.append(out.depth[0].float().cpu())
        acc.append(out.acc[0].float().cpu())
    return (torch.cat(rgb).reshape(H, W, 3).numpy(), torch.cat(depth).reshape(H, W).numpy(),
            torch.cat(acc).reshape(H, W).numpy())


@torch.no_grad()
def evaluate(model: DynaRend, records: RecordsDataset, positions: Sequence[int] | np.ndarray, prep: PrepConfig,
             language: Callable[[list[str]], tuple[torch.Tensor, torch.Tensor]], device: torch.device, *,
             render: bool = True, actions: bool = True, keep_images: int = 0) -> EvalResult:
    """Evaluate ``model`` on the samples at records indices ``positions`` (see the module docstring)."""
    was_training = model.training
    model.eval()
    lo, hi = np.asarray(prep.lo), np.asarray(prep.hi)
    noaug = PrepConfig(**{**prep.__dict__, "augment": False, "phase": "finetune"})
    se: dict[str, float] = {"t": 0.0, "k": 0.0}
    se_base: dict[str, float] = {"t": 0.0, "k": 0.0}
    npx: dict[str, int] = {"t": 0, "k": 0}
    rel_sum, rel_n = 0.0, 0
    trans, rot_ok, rot_err, grip_ok = [], [], [], []
    images: list[EvalImage] = []
    try:
        for s in records.iter_positions(np.asarray(positions, dtype=np.int64)):
            row = prepare_sample(s, noaug, 0)
            batch = collate([row])
            batch = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
            batch["lang"], batch["lang_valid"] = language(batch["instruction"])
            now, fut, _ = model.encode(batch, mask_ratio=0.0)
            if render:
                for which, planes in (("t", now), ("k", fut)):
                    R = s[f"{which}.rgb"].shape[1]
                    K = s[f"{which}.intrinsics"][0].astype(np.float64)
                    T = s[f"{which}.t_base_cam"][0].astype(np.float64)
                    tgt_rgb = s[f"{which}.rgb"][0].astype(np.float32) / 255.0
                    tgt_d = s[f"{which}.depth"][0].astype(np.float32)
                    ok = _valid_pixels(tgt_d, s[f"{which}.mask"][0], K, T, lo, hi)
                    rgb, depth, _ = render_view(model, planes, K, T, R, R)
                    if ok.any():
                        se[which] += float(((rgb[ok] - tgt_rgb[ok]) ** 2).mean(axis=1).sum())
                        se_base[which] += float(((tgt_rgb[ok] - tgt_rgb[ok].mean(axis=0)) ** 2).mean(axis=1).sum())
                        npx[which] += int(ok.sum())
                        rel_sum += float((np.abs(depth[ok] - tgt_d[ok]) / tgt_d[ok]).sum())
                        rel_n += int(ok.sum())
                    if len(images) < keep_images:
                        images.append(EvalImage(str(s["__key__"]), which, tgt_rgb, rgb, tgt_d, depth, ok))
            if actions:
                logits = model.action.heatmaps(fut)
                pos = ActionDecoder.decode_position(logits, model.lo, model.hi)
                rl, gl = model.action.query(fut, pos, model.lo, model.hi)
                trans.append(float((pos[0] - batch["action_pos"][0]).norm()))
                bins = rl.argmax(dim=-1)[0].cpu().numpy()
                rot_ok.append(float(np.all(bins == row["rot_bins"])))
                rot_err.append(float(rotation_error_deg(bins, row["action_quat"].astype(np.float64),
                                                        prep.rotation_bin_deg)))
                grip_ok.append(float(int(gl.argmax(dim=-1)[0]) == int(row["gripper"])))
    finally:
        model.train(was_training)

    def _psnr(err: float, n: int) -> float:
        return 10.0 * math.log10(1.0 / max(err / n, 1e-10)) if n else float("nan")

    m: dict[str, float] = {"samples": float(len(positions))}
    if render:
        n_all = npx["t"] + npx["k"]
        m |= {"psnr": _psnr(se["t"] + se["k"], n_all), "psnr_t": _psnr(se["t"], npx["t"]),
              "psnr_k": _psnr(se["k"], npx["k"]), "psnr_constant": _psnr(se_base["t"] + se_base["k"], n_all),
              "depth_absrel": rel_sum / rel_n if rel_n else float("nan")}
    if actions and trans:
        m |= {"trans_err_m": float(np.mean(trans)), "trans_err_median_m": float(np.median(trans)),
              "rot_acc": float(np.mean(rot_ok)),
              "rot_err_deg": float(np.mean(rot_err)), "gripper_acc": float(np.mean(grip_ok))}
    return EvalResult(m, images)
