"""Small image helpers for PNGs people look at: depth colourisation, labelled grids."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def colorize_depth(depth_m: np.ndarray, near: float | None = None, far: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo colour map; no measurement = black)."""
    import cv2

    valid = depth_m > 0
    if not valid.any():
        return np.zeros((*depth_m.shape, 3), np.uint8)
    lo = float(np.percentile(depth_m[valid], 1)) if near is None else near
    hi = float(np.percentile(depth_m[valid], 99)) if far is None else far
    x = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((x * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = bgr[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def label(image: np.ndarray, text: str) -> np.ndarray:
    """Draw ``text`` in the top-left corner of an RGB image (returns a copy)."""
    import cv2

    out = np.ascontiguousarray(image.copy())
    scale = max(out.shape[1] / 640, 0.35)
    cv2.putText(out, text, (4, int(16 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (4, int(16 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def grid(rows: Sequence[Sequence[np.ndarray]], pad: int = 2) -> np.ndarray:
    """Tile RGB images (each row may differ in count; cells are padded to the largest cell) into one image."""
    h = max(im.shape[0] for r in rows for im in r)
    w = max(im.shape[1] for r in rows for im in r)
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, ncol * (w + pad) + pad, 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y : y + im.shape[0], x : x + im.shape[1]] = im
    return out


def save_png(path: object, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG, atomically."""
    from pathlib import Path

    import cv2

    from dynarend_data.errors import DynarendError
    from dynarend_data.io import atomic_write_bytes

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    if not ok:  # pragma: no cover
        raise DynarendError(f"{path}: PNG encoding failed")
    atomic_write_bytes(Path(str(path)), buf.tobytes())
