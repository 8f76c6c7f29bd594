"""``dynarend inspect RECORDS``: what training sees, as a sample grid on the static page of ``dynarend inspect``.

Written under ``OUT``::

    OUT/index.html             the counts (samples, generated views, action-less samples) and one grid per sample
    OUT/summary.json           the same numbers, and per sample shown its key, views and action pixel
    OUT/samples/<g:06d>.png    sample ``g`` (its position in the records' unshuffled order), rows:

    1. the input: the points (``points``/``colors``) rendered with the splat renderer
       (:func:`dynarend_data.geometry.splat.render_points`) from two target cameras' poses at t (one when the
       records have one camera); with ``input = "views"`` the input views themselves;
    2. the target views at t (``t.rgb``) and, below, their masks (``t.mask``);
    3. the views at the next keyframe k(t) (``k.rgb``, real cameras then augment views) and their masks; a generated
       view has a magenta frame and says ``GENERATED`` (``meta.generated``), an augment view left as warped (no
       generator) an orange one and says ``WARP``.

The action (``action.position``, the end-effector position at k(t), base frame) is drawn into every view as a
projected cross (green; yellow in the input renders): ``K @ T_cam_base @ p`` with the view's own ``K`` and
``T_base_cam``. A view it falls behind or outside of says so instead; a sample without an action (a camera-only
episode) says ``no action``. Nothing is guessed: every number drawn is in the sample.

The folder is built under a temporary name and renamed at the end (like ``inspect DATASET``).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.errors import DynarendError
from dynarend_data.progress import note, track

__all__ = ["RecordsInspectReport", "inspect_records", "project_point"]

_GENERATED = (255, 0, 255)
_WARP = (255, 128, 0)
_ACTION = (0, 255, 0)
_ACTION_INPUT = (255, 255, 0)


@dataclass
class RecordsInspectReport:
    """What :func:`inspect_records` wrote and counted."""

    out: Path
    index_html: Path
    samples: int
    generated_views: int
    samples_with_generated: int
    samples_without_action: int
    shown: list[dict[str, Any]] = field(default_factory=list)  # per grid: key, index, image (relative), views

    @property
    def images(self) -> list[Path]:
        """Every PNG written (absolute paths)."""
        return [self.out / s["image"] for s in self.shown]


def project_point(K: np.ndarray, T_base_cam: np.ndarray, p_base: np.ndarray) -> tuple[float, float] | None:
    """Pixel ``(u, v)`` of the base-frame point ``p_base`` in a pinhole view, or None when it is behind the camera."""
    T_base_cam = np.asarray(T_base_cam, np.float64)
    p_cam = T_base_cam[:3, :3].T @ (np.asarray(p_base, np.float64) - T_base_cam[:3, 3])
    if p_cam[2] <= 1e-6:
        return None
    uvw = np.asarray(K, np.float64) @ p_cam
    return float(uvw[0] / uvw[2]), float(uvw[1] / uvw[2])


def _marker(img: np.ndarray, uv: tuple[float, float] | None, color: tuple[int, int, int]) -> bool:
    """Draw a cross at ``uv`` when it lies in ``img``; True when drawn."""
    import cv2

    if uv is None:
        return False
    h, w = img.shape[:2]
    if not (0 <= uv[0] < w and 0 <= uv[1] < h):
        return False
    size = max(6, w // 12)
    x, y = round(uv[0]), round(uv[1])
    cv2.drawMarker(img, (x, y), (0, 0, 0), cv2.MARKER_CROSS, size + 2, 3)
    cv2.drawMarker(img, (x, y), color, cv2.MARKER_CROSS, size, 1)
    return True


def _cell(rgb: np.ndarray, scale: int) -> np.ndarray:
    import cv2

    return cv2.resize(np.ascontiguousarray(rgb), (rgb.shape[1] * scale, rgb.shape[0] * scale),
                      interpolation=cv2.INTER_NEAREST)


def _mask_rgb(mask: np.ndarray) -> np.ndarray:
    """Valid pixels light grey, the rest dark (both set apart from the white page)."""
    return np.repeat(np.where(np.asarray(mask) > 0, 210, 40).astype(np.uint8)[..., None], 3, axis=2)


def _frame(img: np.ndarray, color: tuple[int, int, int], width: int = 3) -> np.ndarray:
    out = img.copy()
    out[:width], out[-width:], out[:, :width], out[:, -width:] = color, color, color, color
    return out


def _input_renders(sample: dict[str, Any], res: int) -> list[tuple[np.ndarray, str, np.ndarray, np.ndarray]]:
    """(image, caption, K, T_base_cam) of the input: the points rendered from <= 2 target poses at t, or the views."""
    from dynarend_data.geometry.cameras import CameraIntrinsics
    from dynarend_data.geometry.splat import render_points

    meta = sample["meta"]
    Ks, Ts = np.asarray(sample["t.intrinsics"]), np.asarray(sample["t.t_base_cam"])
    picks = list(range(min(2, len(Ks))))
    if meta["input"] == "views" or "points" not in sample:
        return [(np.asarray(sample["t.rgb"][i]), f"input view {meta['cameras'][i]}", Ks[i], Ts[i]) for i in picks]
    points = np.asarray(sample["points"], np.float32)
    colors = np.asarray(sample["colors"], np.uint8)
    out = []
    for i in picks:
        cam = CameraIntrinsics.from_K(Ks[i], res, res)
        if len(points):
            img = render_points(points, colors, cam, Ts[i][None].astype(np.float64), device="cpu").rgb[0]
        else:
            img = np.zeros((res, res, 3), np.uint8)
        out.append((img, f"input {len(points)} pts from {meta['cameras'][i]}", Ks[i], Ts[i]))
    return out


def _sample_grid(sample: dict[str, Any], path: Path, scale: int) -> dict[str, Any]:
    """Draw the grid of one sample to ``path``; return what it shows (JSON-ready)."""
    from dynarend_data.viz import grid, label, save_png

    meta = sample["meta"]
    res = int(meta["resolution"])
    action = np.asarray(sample["action.position"], np.float64) if meta.get("has_action", True) and \
        "action.position" in sample else None
    info: dict[str, Any] = {"key": sample["__key__"], "index": int(sample["__index__"]),
                            "frame": meta["frame"], "next_keyframe": meta["next_keyframe"],
                            "action_position": None if action is None else [round(float(x), 4) for x in action],
                            "action_pixels": {}, "generated": list(meta["generated"])}

    def view(img: np.ndarray, K: np.ndarray, T: np.ndarray, caption: str, color: tuple[int, int, int]) -> np.ndarray:
        img = np.ascontiguousarray(np.asarray(img, np.uint8))
        if action is None:
            return label(_cell(img, scale), f"{caption} | no action")
        uv = project_point(K, T, action)
        info["action_pixels"][caption] = None if uv is None else [round(uv[0], 2), round(uv[1], 2)]
        big = _cell(img, scale)
        drawn = _marker(big, None if uv is None else (uv[0] * scale, uv[1] * scale), color)
        if not drawn:
            caption += " | action behind" if uv is None else " | action outside"
        return label(big, caption)

    rows = [[view(img, K, T, cap, _ACTION_INPUT) for img, cap, K, T in _input_renders(sample, res)]]
    tK, tT = np.asarray(sample["t.intrinsics"]), np.asarray(sample["t.t_base_cam"])
    rows.append([view(sample["t.rgb"][i], tK[i], tT[i], f"t={meta['frame']} {cam}", _ACTION)
                 for i, cam in enumerate(meta["cameras"])])
    rows.append([label(_cell(_mask_rgb(sample["t.mask"][i]), scale), f"mask t {cam}")
                 for i, cam in enumerate(meta["cameras"])])
    kK, kT = np.asarray(sample["k.intrinsics"]), np.asarray(sample["k.t_base_cam"])
    k_row, k_masks = [], []
    for i, v in enumerate(meta["k_views"]):
        gen, aug = bool(meta["generated"][i]), v.get("trajectory") is not None
        name = f"k={meta['next_keyframe']} {v['camera']}" + (f" tr{v['trajectory']}/{v['view']}" if aug else "")
        tag = "GENERATED " if gen else "WARP " if aug else ""
        img = view(sample["k.rgb"][i], kK[i], kT[i], tag + name, _ACTION)
        m = label(_cell(_mask_rgb(sample["k.mask"][i]), scale), f"mask k {v['camera']}")
        color = _GENERATED if gen else _WARP if aug else None
        k_row.append(img if color is None else _frame(img, color))
        k_masks.append(m if color is None else _frame(m, color))
    rows += [k_row, k_masks]
    save_png(path, grid(rows))
    return info


def inspect_records(
    records: Path,
    out: Path,
    *,
    samples: int = 8,
    scale: int | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> RecordsInspectReport:
    """Write the sample grids, ``summary.json`` and ``index.html`` of a records folder to ``out``.

    Args:
        records: a records folder (``index.json``).
        out: the folder to write (replaced only with ``overwrite``).
        samples: how many samples to draw, evenly spaced over the records' order (all when fewer).
        scale: integer upscale of each view (default: views become about 160 px wide).
        overwrite: replace an existing ``out``.
        log: where to say what happens and what was written.

    Returns:
        The report: the counts over every sample, and the grids drawn.

    Raises:
        DynarendError: when ``records`` is not a records folder (the reader's error), ``samples < 1``, or ``out``
            exists without ``overwrite``.
    """
    from dynarend_data.inspection.html import write_page
    from dynarend_data.io import atomic_output, check_apart
    from dynarend_data.records.reader import RecordsDataset

    records, out = Path(records), Path(out)
    check_apart(out, records)
    if samples < 1:
        raise DynarendError(f"--samples: expected a positive count, found {samples}")
    ds = RecordsDataset(records, decode="numpy", depth="metres")
    if out.exists() and not overwrite:
        raise DynarendError(f"{out} exists: pass --overwrite or choose another --out")
    total = ds.total_samples
    note(f"verifying and counting {total} sample(s) in {len(ds.index.shards)} shard(s)")
    metas = RecordsDataset(records, decode="numpy", fields=())
    generated = with_generated = without_action = 0
    for s in track(metas.iter_positions(range(total)), "reading sample metadata", total=total):
        n = sum(bool(g) for g in s["meta"]["generated"])
        generated += n
        with_generated += n > 0
        without_action += not s["meta"].get("has_action", True)
    positions = sorted({round(x) for x in np.linspace(0, total - 1, min(samples, total))}) if total else []
    report = RecordsInspectReport(out=out, index_html=out / "index.html", samples=total,
                                  generated_views=generated, samples_with_generated=with_generated,
                                  samples_without_action=without_action)
    with atomic_output(out, overwrite=True, is_dir=True) as tmp:
        for sample in track(ds.iter_positions(positions), "drawing samples", total=len(positions)):
            res = int(sample["meta"]["resolution"])
            k = scale or max(1, round(160 / res))
            rel = f"samples/{int(sample['__index__']):06d}.png"
            info = _sample_grid(sample, tmp / rel, k)
            info["image"] = rel
            report.shown.append(info)
        summary = {"records": str(records), "samples": total, "generated_views": generated,
                   "samples_with_generated": with_generated, "samples_without_action": without_action,
                   "shown": report.shown}
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        write_page(tmp / "index.html", title=f"dynarend inspect: {records.name}", source=str(records),
                   counts={"samples": total, "generated": generated, "shown": len(report.shown)},
                   intro=(f"{total} sample(s), {generated} generated view(s) in {with_generated} sample(s), "
                          f"{without_action} sample(s) without an action; {len(report.shown)} shown"),
                   figures=[(f"{s['key']} (sample {s['index']}; next keyframe {s['next_keyframe']}): input "
                             f"renders, views at t and masks, views at k(t) and masks; + = the action "
                             f"(next end-effector position)", s["image"]) for s in report.shown])
    if log:
        log(f"{total} sample(s), {generated} generated view(s), {len(report.shown)} drawn: {report.index_html}")
    return report
