"""``dynarend synth``: write synthetic episodes in one recording format, each with its ground-truth file.

Output layout (``OUT`` is created atomically: written under a temporary name, renamed at the end)::

    OUT/<episode_id>.bag                ros1
    OUT/<episode_id>/                   ros2-sqlite, ros2-mcap (a ROS2 bag folder)
    OUT/<episode_id>.mcap               mcap
    OUT/<task>/variation0/episodes/episode<i>/   rlbench
    OUT/ground_truth/<episode_id>.json  every format (see :mod:`dynarend_data.synthetic.ground_truth`)
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from dynarend_data.errors import SynthError
from dynarend_data.io import atomic_output
from dynarend_data.progress import track
from dynarend_data.synthetic.config import SynthConfig

RLBENCH_TASK = "pick_and_place_synthetic"


@dataclass(frozen=True)
class SynthItem:
    """One written episode."""

    episode_id: str
    recording: Path
    ground_truth: Path
    frames: int
    seconds: float


@dataclass(frozen=True)
class SynthReport:
    """What ``synthesize`` wrote."""

    out: Path
    ground_truth_dir: Path
    episodes: tuple[SynthItem, ...]


def recording_name(episode_id: str, fmt: str, index: int) -> str:
    """Relative path of an episode's recording inside the output folder."""
    if fmt == "ros1":
        return f"{episode_id}.bag"
    if fmt == "mcap":
        return f"{episode_id}.mcap"
    if fmt == "rlbench":
        return f"{RLBENCH_TASK}/variation0/episodes/episode{index}"
    return episode_id


def synthesize(
    configs: Sequence[SynthConfig],
    out: Path,
    fmt: str,
    *,
    depth_encoding: str = "16UC1",
    overwrite: bool = False,
) -> SynthReport:
    """Generate and write ``configs`` as recordings of format ``fmt`` under ``out``."""
    from dynarend_data.synthetic.episode import generate_episode
    from dynarend_data.synthetic.ground_truth import ground_truth_of
    from dynarend_data.synthetic.writers import FORMATS, write_episode

    if fmt not in FORMATS:
        raise SynthError(f"--format: expected one of {', '.join(FORMATS)}, found {fmt!r}")
    ids = [c.name for c in configs]
    if len(set(ids)) != len(ids):
        raise SynthError(f"episode ids must be distinct, found {ids}")
    out = Path(out)
    if out.exists() and not overwrite:
        raise SynthError(f"{out} exists: choose another output folder or pass --overwrite")
    items = []
    with atomic_output(out, overwrite=True, is_dir=True) as tmp:
        gt_dir = tmp / "ground_truth"
        gt_dir.mkdir(parents=True)
        for i, cfg in enumerate(track(configs, f"writing {fmt} episodes")):
            t0 = time.perf_counter()
            episode = generate_episode(cfg)
            rel = recording_name(cfg.name, fmt, i)
            if fmt == "rlbench":
                from dynarend_data.synthetic.writers.rlbench import write_rlbench

                write_rlbench(episode, tmp, task=RLBENCH_TASK, variation=0, episode_index=i,
                              rate_hz=cfg.camera_rate_hz)
            else:
                write_episode(episode, tmp / rel, fmt, depth_encoding=depth_encoding)
            gt_path = ground_truth_of(episode).save(gt_dir / f"{cfg.name}.json")
            items.append(
                SynthItem(cfg.name, out / rel, out / "ground_truth" / gt_path.name,
                          len(episode.frame_slots), time.perf_counter() - t0)
            )
    return SynthReport(out=out, ground_truth_dir=out / "ground_truth", episodes=tuple(items))
