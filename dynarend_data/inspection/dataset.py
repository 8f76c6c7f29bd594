"""``dynarend inspect DATASET``: per episode a summary, PNGs people look at, and a static ``index.html``.

Written under ``OUT``::

    OUT/index.html                        every episode: summary table, sync report, the images below
    OUT/summary.json                      the same summaries for machines
    OUT/<episode>/frames.png              every camera at each keyframe: RGB beside colourised depth
    OUT/<episode>/timeline.png            the keyframe timeline (speeds, gripper, thresholds, keyframes)
    OUT/<episode>/augment/<k:06d>.png     the augmentation contact sheet of keyframe k (when augment has run)

The whole folder is built under a temporary name and renamed at the end, so an interrupted run leaves no partial
page; an existing ``OUT`` is replaced only with ``overwrite=True``. The page is static (no server, no network): open
it from disk. Frames are chosen from ``keyframes.json``; an episode that has not been through ``dynarend keyframe``
shows 5 evenly spaced frames instead (the summary says so).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.dataset.layout import episode_augment_dir
from dynarend_data.errors import DynarendError
from dynarend_data.progress import track

__all__ = ["EpisodeSummary", "InspectReport", "frame_grid", "inspect_dataset", "summarize_episode"]


@dataclass
class EpisodeSummary:
    """What one episode holds (JSON-ready) and the images drawn for it (paths relative to ``OUT``)."""

    id: str
    info: dict[str, Any]
    images: list[tuple[str, str]] = field(default_factory=list)  # (caption, relative path)


@dataclass
class InspectReport:
    """What ``inspect_dataset`` wrote."""

    out: Path
    index_html: Path
    episodes: list[EpisodeSummary]

    @property
    def images(self) -> list[Path]:
        """Every PNG written (absolute paths)."""
        return [self.out / rel for ep in self.episodes for _, rel in ep.images]


def summarize_episode(episode_dir: Path) -> dict[str, Any]:
    """Frames, duration, cameras, sync report and keyframes of a stored episode, as a JSON-ready dict."""
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.formats.keyframes import KeyframesManifest

    reader = EpisodeReader(Path(episode_dir))
    m = reader.manifest
    t_ns = reader.state()["t_ns"]
    cameras = {}
    for name, c in m.cameras.items():
        cameras[name] = {
            "size": f"{c.calibration.width}x{c.calibration.height}",
            "depth": c.depth_key is not None,
            "mounting": "fixed" if c.T_base_cam is not None else "moving (per-frame pose)",
            "distortion": c.calibration.distortion_model,
            "fx": round(float(c.calibration.K[0][0]), 2),
        }
    kf_path = Path(episode_dir) / KeyframesManifest.FILENAME
    keyframes: dict[str, Any]
    if kf_path.exists():
        kf = KeyframesManifest.load(kf_path)
        keyframes = {"method": kf.method, "count": len(kf.keyframes), "frames": kf.keyframes,
                     "times_s": [round(float(t_ns[k] - t_ns[0]) / 1e9, 3) for k in kf.keyframes]}
    else:
        keyframes = {"method": None, "count": 0, "frames": [], "note": "dynarend keyframe has not run"}
    return {
        "id": m.id,
        "instruction": m.instruction,
        "source": {"path": m.source.path, "kind": m.source.kind},
        "frames": m.frame_count,
        "duration_s": round(float(t_ns[-1] - t_ns[0]) / 1e9, 3) if len(t_ns) else 0.0,
        "frame_rate_hz": round(m.frame_rate_hz, 3),
        "cameras": cameras,
        "sync": {s: v.model_dump(mode="json") for s, v in m.sync.items()},
        "keyframes": keyframes,
    }


def frame_grid(reader: Any, frames: Sequence[int], out: Path, *, cell_width: int = 240) -> Path:
    """Every camera at each of ``frames``: one row per frame, RGB beside colourised depth per camera."""
    import cv2

    from dynarend_data.viz import colorize_depth, grid, label, save_png

    t_ns = reader.state()["t_ns"]
    rows = []
    for i in frames:
        row = []
        for cam in reader.cameras:
            rgb = reader.rgb(cam, i)
            h = max(1, round(rgb.shape[0] * cell_width / rgb.shape[1]))
            row.append(label(cv2.resize(rgb, (cell_width, h), interpolation=cv2.INTER_AREA),
                             f"{cam} #{i} t={(t_ns[i] - t_ns[0]) / 1e9:.2f}s"))
            if reader.manifest.cameras[cam].depth_key is not None:
                d = cv2.resize(reader.depth_m(cam, i), (cell_width, h), interpolation=cv2.INTER_NEAREST)
                row.append(label(colorize_depth(d), f"{cam} depth"))
        rows.append(row)
    save_png(out, grid(rows))
    return Path(out)


def _episode_pages(ep_dir: Path, dataset: Path, tmp: Path) -> EpisodeSummary:
    from dynarend_data.augment.contact import contact_sheet
    from dynarend_data.dataset.episodes import EpisodeReader
    from dynarend_data.formats import AugmentTrajectory
    from dynarend_data.keyframes.plot import plot_episode

    info = summarize_episode(ep_dir)
    reader = EpisodeReader(ep_dir)
    summary = EpisodeSummary(id=reader.id, info=info)
    frames = list(info["keyframes"]["frames"])
    caption = "every camera at each keyframe"
    if not frames:
        frames = sorted({round(x) for x in np.linspace(0, reader.frame_count - 1, min(5, reader.frame_count))})
        caption = "every camera at 5 evenly spaced frames (no keyframes.json yet)"
    rel = f"{reader.id}/frames.png"
    frame_grid(reader, frames, tmp / rel)
    summary.images.append((caption, rel))
    rel = f"{reader.id}/timeline.png"
    try:
        plot_episode(ep_dir, tmp / rel)
        summary.images.append(("keyframe timeline", rel))
    except DynarendError as err:  # e.g. an episode without robot state: the page says why there is no timeline
        info["timeline_error"] = str(err)
    aug_root = episode_augment_dir(dataset, reader.id)
    if aug_root.is_dir():
        base_cam = reader.cameras[0]
        for kf_dir in sorted(p for p in aug_root.iterdir() if p.is_dir() and p.name.isdigit()):
            k = int(kf_dir.name)
            rel = f"{reader.id}/augment/{kf_dir.name}.png"
            try:
                base = None
                first = next((t for t in sorted(kf_dir.iterdir()) if (t / AugmentTrajectory.FILENAME).exists()), None)
                if first is not None:
                    base_cam = AugmentTrajectory.load(first / AugmentTrajectory.FILENAME).base_camera
                if base_cam in reader.cameras and k < reader.frame_count:
                    base = reader.rgb(base_cam, k)
                contact_sheet(kf_dir, tmp / rel, base_rgb=base)
            except FileNotFoundError:
                continue  # a keyframe without a finished trajectory: nothing to show
            summary.images.append((f"augmentation of keyframe {k} (base view, warped frames, masks, depth, "
                                   f"generated views)", rel))
    return summary


def inspect_dataset(
    dataset: Path,
    out: Path,
    *,
    episode: str | None = None,
    overwrite: bool = False,
    log: Callable[[str], None] | None = None,
) -> InspectReport:
    """Write the summaries, PNGs and ``index.html`` of a dataset (or one episode of it) to ``out``.

    Args:
        dataset: a dataset folder (``dataset.json``).
        out: the folder to write (replaced only with ``overwrite``).
        episode: only this episode id.
        overwrite: replace an existing ``out``.
        log: where to say what was written.

    Returns:
        The report (``index_html`` is the page to open).

    Raises:
        DynarendError: when ``dataset`` is not a dataset, ``episode`` is unknown, or ``out`` exists.
    """
    from dynarend_data.dataset.episodes import EpisodeReader, select_episodes
    from dynarend_data.formats import DatasetManifest
    from dynarend_data.inspection.html import write_index
    from dynarend_data.io import atomic_output, check_apart

    dataset, out = Path(dataset), Path(out)
    check_apart(out, dataset)
    episodes = select_episodes(dataset, episode)
    DatasetManifest.load(dataset / DatasetManifest.FILENAME)
    for ep in episodes:  # every store whole (chunks there, checksums right) before the page is started
        EpisodeReader(ep).verify_chunks()
    if out.exists() and not overwrite:
        raise DynarendError(f"{out} exists: pass --overwrite or choose another --out")
    with atomic_output(out, overwrite=True, is_dir=True) as tmp:
        summaries = [_episode_pages(ep, dataset, tmp) for ep in track(episodes, "inspecting episodes")]
        (tmp / "summary.json").write_text(json.dumps([s.info for s in summaries], indent=2) + "\n")
        write_index(tmp / "index.html", summaries, title=f"dynarend inspect: {dataset.name}", source=str(dataset))
    report = InspectReport(out=out, index_html=out / "index.html", episodes=summaries)
    if log:
        log(f"{len(summaries)} episode(s), {len(report.images)} image(s): {report.index_html}")
    return report
