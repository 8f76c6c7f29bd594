"""CPU generators: ``none`` (the warped views as they are) and ``opencv-inpaint`` (Telea / Navier-Stokes fill)."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np

from dynarend_data.augment.generators.base import WarpedTrajectory
from dynarend_data.errors import ConfigError


class NoneGenerator:
    """The warped views as they are (holes stay black); the stage writes nothing for it."""

    name = "none"
    device = "cpu"
    batch_size = 64

    def config(self) -> dict[str, Any]:
        """No settings."""
        return {}

    def generate(self, reference: np.ndarray, warped: WarpedTrajectory) -> np.ndarray:
        """The warped RGB."""
        return warped.rgb.copy()


class OpenCVInpaintGenerator:
    """Fill the holes of every warped view with OpenCV's inpainting (``cv2.inpaint``), on the CPU.

    Args:
        method: ``telea`` (fast marching, Telea 2004; the default) or ``ns`` (Navier-Stokes, Bertalmio 2001).
        radius: neighbourhood radius in pixels each filled pixel is computed from (OpenCV's ``inpaintRadius``).
        dilate: grow the holes by this many pixels first, so the unreliable rim of every hole (splat edges) is
            filled too rather than propagated inwards (0 = off).
    """

    name = "opencv-inpaint"
    device = "cpu"
    batch_size = 1

    def __init__(self, *, method: Literal["telea", "ns"] = "telea", radius: float = 3.0, dilate: int = 0) -> None:
        if method not in ("telea", "ns"):
            raise ConfigError(f"generator 'opencv-inpaint': method must be telea or ns, found {method!r}")
        if not float(radius) > 0:
            raise ConfigError(f"generator 'opencv-inpaint': radius must be > 0, found {radius!r}")
        if int(dilate) < 0:
            raise ConfigError(f"generator 'opencv-inpaint': dilate must be >= 0, found {dilate!r}")
        self.method = method
        self.radius = float(radius)
        self.dilate = int(dilate)

    def config(self) -> dict[str, Any]:
        """Method, radius and dilation."""
        return {"method": self.method, "radius": self.radius, "dilate": self.dilate}

    def generate(self, reference: np.ndarray, warped: WarpedTrajectory) -> np.ndarray:
        """Inpaint every view's holes (``~mask``); the covered pixels stay exactly as warped."""
        import cv2

        flag = cv2.INPAINT_TELEA if self.method == "telea" else cv2.INPAINT_NS
        out = np.empty_like(warped.rgb)
        for n in range(warped.frames):
            holes = (~warped.mask[n]).astype(np.uint8) * 255
            if self.dilate:
                size = 2 * self.dilate + 1
                holes = cv2.dilate(holes, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
            if not holes.any():
                out[n] = warped.rgb[n]
                continue
            if holes.all():  # nothing to propagate from
                out[n] = warped.rgb[n]
                continue
            out[n] = cv2.inpaint(np.ascontiguousarray(warped.rgb[n]), holes, self.radius, flag)
        return out
