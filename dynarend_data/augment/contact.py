"""Contact sheets of the augment stage: per keyframe, the base view, warped frames and masks of each trajectory."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dynarend_data.formats import AugmentTrajectory


def _read(path: Path, *, color: bool) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR if color else cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileNotFoundError(path)
    return img[..., ::-1] if color else img


def contact_sheet(keyframe_dir: Path, out: Path, *, columns: int = 5, base_rgb: np.ndarray | None = None) -> Path:
    """Draw one keyframe's trajectories into a PNG: per trajectory a row of warped frames over a row of masks.

    Args:
        keyframe_dir: ``DATASET/augment/<episode>/<keyframe>``.
        out: the PNG to write.
        columns: frames shown per trajectory (evenly spaced, first and last included).
        base_rgb: the base camera's real image at the keyframe, shown first when given.

    Returns:
        ``out``.
    """
    import cv2

    from dynarend_data.viz import grid, label, save_png

    rows: list[list[np.ndarray]] = []
    for traj_dir in sorted(p for p in Path(keyframe_dir).iterdir() if (p / AugmentTrajectory.FILENAME).exists()):
        meta = AugmentTrajectory.load(traj_dir / AugmentTrajectory.FILENAME)
        n = len(meta.poses)
        picks = sorted({round(x) for x in np.linspace(0, n - 1, min(columns, n))})
        rgb_row, mask_row = [], []
        for j in picks:
            rgb = _read(traj_dir / "warp" / "rgb" / f"{j:02d}.png", color=True)
            mask = _read(traj_dir / "warp" / "mask" / f"{j:02d}.png", color=False)
            rgb_row.append(label(rgb, f"traj {meta.trajectory} pose {j} ({meta.base_camera})"))
            mask_row.append(label(np.repeat(mask[..., None], 3, axis=2), f"mask {100 * (mask > 0).mean():.0f}%"))
        if base_rgb is not None:
            h, w = rgb_row[0].shape[:2]
            base = cv2.resize(base_rgb, (w, round(base_rgb.shape[0] * w / base_rgb.shape[1])))[:h]
            rgb_row.insert(0, label(base, "real base view"))
            mask_row.insert(0, np.full_like(rgb_row[1], 255))
        rows += [rgb_row, mask_row]
    if not rows:
        raise FileNotFoundError(f"{keyframe_dir}: no finished trajectory (poses.json)")
    save_png(out, grid(rows))
    return Path(out)
