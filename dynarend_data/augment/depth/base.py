"""The depth-estimator protocol: completed views (+ the warped metric depth as a hint) -> metric depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dynarend_data.errors import AugmentError


@dataclass(frozen=True)
class DepthEstimate:
    """Metric depth of F views and how much to trust each pixel.

    Attributes:
        depth: ``(F, H, W) float32`` z-depth in metres; 0 = unknown.
        confidence: ``(F, H, W) float32`` in [0, 1] (1 = measured), or None when the estimator gives none.
    """

    depth: np.ndarray
    confidence: np.ndarray | None = None


def as_estimate(out: Any, shape: tuple[int, int, int], what: str) -> DepthEstimate:
    """Accept a :class:`DepthEstimate` or a bare ``(F, H, W)`` array from an estimator; check shape and values."""
    est = out if isinstance(out, DepthEstimate) else DepthEstimate(np.asarray(out))
    depth = np.asarray(est.depth, dtype=np.float32)
    if depth.shape != shape:
        raise AugmentError(f"{what}: expected depth of shape {shape}, found {depth.shape}")
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    conf = est.confidence
    if conf is not None:
        conf = np.clip(np.nan_to_num(np.asarray(conf, np.float32)), 0, 1)
        if conf.shape != shape:
            raise AugmentError(f"{what}: expected confidence of shape {shape}, found {conf.shape}")
    return DepthEstimate(depth, conf)


@runtime_checkable
class DepthEstimator(Protocol):
    """Estimates metric depth of (generated) views.

    Attributes:
        name: the registry name.
        device: where it runs.
        batch_size: views it processes at once.
    """

    name: str
    device: str
    batch_size: int

    def config(self) -> dict[str, Any]:
        """Every setting that changes the output (JSON-able): part of the content hash of its outputs."""
        ...

    def estimate(self, images: np.ndarray, hint_depth: np.ndarray, hint_mask: np.ndarray) -> DepthEstimate | np.ndarray:
        """Metric depth of ``images`` (``(F, H, W, 3) uint8``).

        ``hint_depth`` (``(F, H, W) float32`` metres) is the warped depth, known where ``hint_mask``
        (``(F, H, W) bool``) is True. Returns a :class:`DepthEstimate` or a bare ``(F, H, W) float32`` array.
        """
        ...
