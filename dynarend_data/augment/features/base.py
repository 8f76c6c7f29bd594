"""The feature-teacher protocol: images -> dense patch features (the semantic targets of the render head)."""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class FeatureTeacher(Protocol):
    """A vision foundation model that gives dense features of images (DINOv2, RADIO, ...).

    Attributes:
        name: the registry name.
        device: where it runs.
        batch_size: images it processes at once.
    """

    name: str
    device: str
    batch_size: int

    def config(self) -> dict[str, Any]:
        """Every setting that changes the output (JSON-able): part of the content hash of its outputs."""
        ...

    def features(self, images: np.ndarray) -> np.ndarray:
        """Dense features of ``images`` (``(F, H, W, 3) uint8`` RGB): ``(F, h, w, C) float16`` on the patch grid."""
        ...
