"""``depth-anything-v2``: Depth Anything V2 through ``transformers``, aligned to the warped metric depth.

Relative checkpoints (``depth_estimation_type == "relative"``, e.g. ``depth-anything/Depth-Anything-V2-Small-hf``)
predict affine-invariant inverse depth; each view's prediction is aligned by the robust fit of
:mod:`dynarend_data.augment.depth.align` on its pixels of known warped depth (pooled over the trajectory when a view
has too few). Metric checkpoints (``...-Metric-Indoor-...``) are used as they are.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dynarend_data.augment.depth.align import InverseDepthFit, fit_inverse_depth
from dynarend_data.augment.depth.base import DepthEstimate
from dynarend_data.errors import AugmentError, ConfigError
from dynarend_data.plugins import require


def torch_dtype(name: str, device: str) -> Any:
    """``auto`` -> float16 on CUDA, float32 elsewhere; else the named torch dtype."""
    import torch

    if name == "auto":
        return torch.float16 if str(device).startswith("cuda") else torch.float32
    if name not in ("float32", "float16", "bfloat16"):
        raise ConfigError(f"dtype must be auto, float32, float16 or bfloat16, found {name!r}")
    return getattr(torch, name)


class DepthAnythingV2:
    """Depth Anything V2 (any ``AutoModelForDepthEstimation`` checkpoint), metric by alignment to the warp.

    Args:
        model: local directory or hub id (e.g. ``depth-anything/Depth-Anything-V2-Small-hf``).
        device: torch device.
        dtype: ``auto`` (float16 on CUDA, float32 on CPU), ``float32``, ``float16`` or ``bfloat16``.
        batch_size: views per forward pass.
        keep_hints: where the warped depth is known, keep it (measured) rather than the aligned estimate.
        threshold: inlier threshold of the alignment (relative inverse-depth residual).
        min_pixels: a view with fewer known pixels is aligned with the trajectory's pooled fit.
        metric: treat the output as metric depth (None: from the checkpoint's ``depth_estimation_type``).
        local_files_only: never contact the hub.
    """

    name = "depth-anything-v2"

    def __init__(self, *, model: str, device: str = "cpu", dtype: str = "auto", batch_size: int = 8,
                 keep_hints: bool = True, threshold: float = 0.05, min_pixels: int = 64, metric: bool | None = None,
                 local_files_only: bool = False) -> None:
        tr = require("transformers", what="depth estimator 'depth-anything-v2'")
        self.device = str(device)
        self.dtype = torch_dtype(dtype, self.device)
        try:
            self.processor: Any = tr.AutoImageProcessor.from_pretrained(str(model), local_files_only=local_files_only)
            self.model: Any = tr.AutoModelForDepthEstimation.from_pretrained(
                str(model), local_files_only=local_files_only, dtype=self.dtype)
        except (OSError, ValueError) as err:
            raise ConfigError(f"depth estimator 'depth-anything-v2': cannot load a depth model and its image "
                              f"processor from {model!r} (a local directory or a hub id): {err}") from err
        self.model.eval().to(self.device)
        if int(batch_size) < 1:
            raise ConfigError(f"depth estimator 'depth-anything-v2': batch_size must be >= 1, found {batch_size}")
        self.batch_size = int(batch_size)
        self.keep_hints = bool(keep_hints)
        self.threshold = float(threshold)
        self.min_pixels = int(min_pixels)
        kind = getattr(self.model.config, "depth_estimation_type", "relative")
        self.metric = (kind == "metric") if metric is None else bool(metric)
        self.model_id = str(model)

    def config(self) -> dict[str, Any]:
        """Model, precision and alignment settings."""
        return {"model": self.model_id, "dtype": str(self.dtype).removeprefix("torch."), "keep_hints": self.keep_hints,
                "threshold": self.threshold, "min_pixels": self.min_pixels, "metric": self.metric}

    def predict(self, images: np.ndarray) -> np.ndarray:
        """The raw model output at the images' size: ``(F, H, W) float32`` (relative inverse depth or metres)."""
        import torch

        F, H, W = images.shape[:3]
        out = np.zeros((F, H, W), np.float32)
        for s in range(0, F, self.batch_size):
            batch = self.processor(images=list(images[s:s + self.batch_size]), return_tensors="pt")
            pix = batch["pixel_values"].to(self.device, self.dtype)
            with torch.inference_mode():
                pred = self.model(pixel_values=pix).predicted_depth
            pred = torch.nn.functional.interpolate(pred[:, None].float(), size=(H, W), mode="bilinear",
                                                   align_corners=False)[:, 0]
            out[s:s + len(pred)] = pred.cpu().numpy()
        return out

    def estimate(self, images: np.ndarray, hint_depth: np.ndarray, hint_mask: np.ndarray) -> DepthEstimate:
        """Predict, align each view to its known pixels, keep the measured depth where known."""
        pred = self.predict(images)
        valid = hint_mask & (hint_depth > 0) & np.isfinite(hint_depth)
        depth = np.zeros(pred.shape, np.float32)
        conf = np.zeros(pred.shape, np.float32)
        if self.metric:
            depth = np.where(np.isfinite(pred) & (pred > 0), pred, 0).astype(np.float32)
            conf[:] = 0.5
        else:
            pooled: InverseDepthFit | None = None
            for n in range(pred.shape[0]):
                if valid[n].sum() >= self.min_pixels:
                    fit = fit_inverse_depth(pred[n], hint_depth[n], valid[n], threshold=self.threshold, seed=n)
                else:
                    if pooled is None:
                        if valid.sum() < self.min_pixels:
                            raise AugmentError(f"depth estimator 'depth-anything-v2': {int(valid.sum())} pixels of "
                                               f"known depth in the trajectory, at least {self.min_pixels} needed "
                                               f"to align the relative prediction")
                        pooled = fit_inverse_depth(pred, hint_depth, valid, threshold=self.threshold)
                    fit = pooled
                lo, hi = float(hint_depth[valid].min()), float(hint_depth[valid].max())
                depth[n] = fit.apply(pred[n], min_depth=lo / 4, max_depth=hi * 4)
                conf[n] = fit.inliers
        if self.keep_hints:
            depth = np.where(valid, hint_depth, depth).astype(np.float32)
            conf = np.where(valid, 1.0, conf).astype(np.float32)
        return DepthEstimate(depth, conf)
