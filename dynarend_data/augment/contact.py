"""Contact sheets of the augment stage: per keyframe, the base view, warped frames, masks and generated views."""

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


def _fit(img: np.ndarray, min_width: int = 160) -> np.ndarray:
    """Upscale small views by an integer factor (nearest) so labels stay readable; larger ones as they are."""
    f = -(-min_width // img.shape[1])
    return np.repeat(np.repeat(img, f, axis=0), f, axis=1) if f > 1 else img


def _mask_rgb(mask: np.ndarray) -> np.ndarray:
    return np.repeat(((mask > 0) * 255).astype(np.uint8)[..., None], 3, axis=2)


def contact_sheet(keyframe_dir: Path, out: Path, *, columns: int = 5, base_rgb: np.ndarray | None = None) -> Path:
    """Draw one keyframe's trajectories into a PNG.

    Per trajectory: a row of warped frames, a row of their masks (white = a surface point covers the pixel), a row
    of warped depth, and for every generator / depth estimator recorded in ``poses.json`` ``outputs`` a row of its
    completed views or estimated depth (colourised with the warped depth's range, so they compare).

    Args:
        keyframe_dir: ``DATASET/augment/<episode>/<keyframe>``.
        out: the PNG to write.
        columns: frames shown per trajectory (evenly spaced, first and last included).
        base_rgb: the base camera's real image at the keyframe, shown first when given.

    Returns:
        ``out``.

    Raises:
        FileNotFoundError: when the keyframe has no finished trajectory or a referenced image is missing.
    """
    import cv2

    from dynarend_data.viz import colorize_depth, grid, label, save_png

    def _cell(img: np.ndarray, text: str) -> np.ndarray:
        return label(_fit(img), text)

    rows: list[list[np.ndarray]] = []
    for traj_dir in sorted(p for p in Path(keyframe_dir).iterdir() if (p / AugmentTrajectory.FILENAME).exists()):
        meta = AugmentTrajectory.load(traj_dir / AugmentTrajectory.FILENAME)
        n = len(meta.poses)
        picks = sorted({round(x) for x in np.linspace(0, n - 1, min(columns, n))})
        rgb_row, mask_row, depth_row = [], [], []
        extra: list[list[np.ndarray]] = []
        ranges: list[tuple[float, float] | None] = []
        for j in picks:
            rgb = _read(traj_dir / "warp" / "rgb" / f"{j:02d}.png", color=True)
            mask = _read(traj_dir / "warp" / "mask" / f"{j:02d}.png", color=False)
            depth = _read(traj_dir / "warp" / "depth" / f"{j:02d}.png", color=False).astype(np.float32) * 1e-3
            valid = depth[depth > 0]
            rng = (float(np.percentile(valid, 1)), float(np.percentile(valid, 99))) if valid.size else None
            ranges.append(rng)
            rgb_row.append(_cell(rgb, f"traj {meta.trajectory} pose {j} ({meta.base_camera})"))
            mask_row.append(_cell(_mask_rgb(mask), f"mask {100 * (mask > 0).mean():.0f}%"))
            depth_row.append(_cell(colorize_depth(depth, *(rng or (None, None))), "warped depth"))
        for o in meta.outputs:
            row = []
            kind = o.folder.replace("\\", "/").split("/")[0]
            for j, rng in zip(picks, ranges):
                if kind == "depth":
                    d = _read(traj_dir / o.folder / f"{j:02d}.png", color=False).astype(np.float32) * 1e-3
                    row.append(_cell(colorize_depth(d, *(rng or (None, None))), f"depth: {o.plugin}"))
                else:
                    row.append(_cell(_read(traj_dir / o.folder / "rgb" / f"{j:02d}.png", color=True),
                                     f"generated: {o.plugin}"))
            extra.append(row)
        if base_rgb is not None:
            h, w = rgb_row[0].shape[:2]
            base = cv2.resize(base_rgb, (w, round(base_rgb.shape[0] * w / base_rgb.shape[1])))[:h]
            rgb_row.insert(0, label(base, "real base view"))
            blank = np.full_like(rgb_row[1], 255)
            for r in (mask_row, depth_row, *extra):
                r.insert(0, blank)
        rows += [rgb_row, mask_row, depth_row, *extra]
    if not rows:
        raise FileNotFoundError(f"{keyframe_dir}: no finished trajectory (poses.json)")
    save_png(out, grid(rows))
    return Path(out)
