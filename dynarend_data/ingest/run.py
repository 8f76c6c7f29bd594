"""The ingest stage: recordings -> ``DATASET/`` (episodes with Zarr stores, ``dataset.json`` written last).

``run_ingest(cfg, sources, out)`` finds the recordings among ``sources`` (files, bag folders, RLBench episode
folders, or folders holding any of those), reads each into a :class:`~dynarend_data.ingest.types.SourceEpisode`
and writes it with :func:`~dynarend_data.ingest.store_writer.write_episode`. The whole dataset is built under a
temporary name beside ``out`` and renamed at the end, so a failed run leaves nothing half-written.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import Field

from dynarend_data import __version__
from dynarend_data.dataset.hashes import sha256_of
from dynarend_data.errors import DynarendError, IngestError
from dynarend_data.formats import DatasetEpisode, DatasetManifest, StageRecord, config_hash
from dynarend_data.formats.base import Frozen
from dynarend_data.ingest.topics import TopicMap
from dynarend_data.ingest.types import SourceEpisode
from dynarend_data.io import atomic_output, locked_output
from dynarend_data.progress import track


class IngestConfig(Frozen):
    """Options of ``dynarend ingest`` (frozen; touches no disk)."""

    topic_map: TopicMap | None = Field(None, description="topics to read; proposed from the recording when None")
    rate_hz: float | None = Field(None, gt=0, description="resample onto a fixed rate instead of the reference")
    tolerance_ms: float | None = Field(
        None, gt=0, description="largest image stamp offset when matching streams (None: half a frame period)")
    clock_offsets: Literal["report", "correct"] | None = Field(
        None, description="report (None, the default) or subtract a detected constant clock offset between streams")
    calibration_files: tuple[str, ...] = Field(
        (), description="calibration files (kalibr camchain, easy_handeye, 4x4 matrix, COLMAP model) over the bag's")
    instruction: str | None = Field(None, description="language instruction; overrides the recording's own")
    undistort: bool = Field(False, description="undistort images; the stored intrinsics then have no distortion")
    markers_s: tuple[float, ...] = Field((), description="manual keyframe markers, seconds after the first frame")
    cameras: tuple[str, ...] | None = Field(None, description="RLBench: cameras to keep (default all present)")
    depth_scale: float = Field(0.001, gt=0, description="metres per uint16 depth unit on disk")
    overwrite: bool = Field(False, description="replace an output dynarend wrote before (never a foreign one)")


@dataclass(frozen=True)
class Recording:
    """A recording found among the sources."""

    path: Path
    kind: str  # ros1 | ros2 | mcap | rlbench | lerobot
    part: int | None = None  # lerobot: the episode_index within the dataset folder


@dataclass
class IngestReport:
    """What ingest wrote."""

    out: Path
    episodes: list[DatasetEpisode] = field(default_factory=list)
    topic_maps: dict[str, TopicMap] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def detect(path: Path) -> str | None:
    """The kind of recording at ``path`` (``ros1``, ``ros2``, ``mcap``, ``rlbench``, ``lerobot``), or None."""
    from dynarend_data.ingest.lerobot import is_lerobot_dataset
    from dynarend_data.ingest.rlbench import is_rlbench_episode
    from dynarend_data.ingest.rosbag import detect_kind

    kind = detect_kind(path)
    if kind is None and path.is_dir() and is_rlbench_episode(path):
        return "rlbench"
    if kind is None and path.is_dir() and is_lerobot_dataset(path):
        return "lerobot"
    return kind


def _recordings_at(path: Path, kind: str) -> list[Recording]:
    """The recordings of one detected path: a LeRobot dataset folder holds one per episode."""
    if kind == "lerobot":
        from dynarend_data.ingest.lerobot import lerobot_episodes

        return [Recording(path, kind, part=i) for i in lerobot_episodes(path)]
    return [Recording(path, kind)]


def find_recordings(sources: Sequence[Path]) -> list[Recording]:
    """Expand ``sources`` into recordings; a folder that is not itself a recording is searched (sorted)."""
    found: list[Recording] = []
    for src in sources:
        src = Path(src)
        if not src.exists():
            raise IngestError(f"{src}: no such file or folder (expected a recording or a folder of recordings)")
        kind = detect(src)
        if kind:
            found += _recordings_at(src, kind)
            continue
        if src.is_file():
            active = ("; a .bag.active file is a ROS1 recording that was not closed: `rosbag reindex` it and rename "
                      "it to .bag" if src.name.endswith(".bag.active") else "")
            raise IngestError(f"{src}: not a recognised recording (expected .bag, .mcap, a ROS2 bag folder with "
                              f"metadata.yaml, or an RLBench episode folder){active}")
        before = len(found)
        for root, dirs, files in os.walk(src):
            dirs.sort(key=_natural)
            here = Path(root)
            if here != src and detect(here):
                found += _recordings_at(here, detect(here) or "")
                dirs.clear()
                continue
            for name in sorted(files, key=_natural):
                kind = detect(here / name)
                if kind in ("ros1", "mcap"):
                    found.append(Recording(here / name, kind))
        if len(found) == before:
            raise IngestError(f"{src}: no recording found inside (looked for .bag, .mcap, ROS2 bag folders, "
                              f"RLBench episode folders and LeRobot dataset folders with meta/info.json)")
    return found


def _natural(name: str) -> list[object]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def episode_id_of(rec: Recording) -> str:
    """A dataset-safe id from the recording's name (RLBench: ``<task>_var<N>_ep<M>``)."""
    if rec.kind == "rlbench":
        parts = rec.path.parts
        task, var, ep = parts[-4], parts[-3], parts[-1]
        raw = f"{task}_{var.replace('variation', 'var')}_{ep.replace('episode', 'ep')}"
    elif rec.kind == "lerobot":
        raw = f"{rec.path.name}_ep{rec.part or 0:06d}"
    else:
        raw = rec.path.stem if rec.path.is_file() else rec.path.name
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", raw).lstrip(".") or "episode"


@locked_output("out", "dynarend ingest", inputs=("sources",))
def run_ingest(
    cfg: IngestConfig,
    sources: Sequence[Path],
    out: Path,
    *,
    log: Callable[[str], None] | None = None,
    episode_id: str | None = None,
) -> IngestReport:
    """Ingest every recording of ``sources`` into the dataset folder ``out``.

    ``episode_id`` names the episode when ``sources`` hold exactly one recording (the batch runner assigns ids
    across many single-recording datasets); by default ids come from the recordings' names.
    """
    from dynarend_data.ingest.store_writer import write_episode

    out = Path(out)
    recordings = find_recordings(sources)
    for rec in recordings:
        if cfg.cameras is not None and rec.kind != "rlbench":  # it was ignored: every camera was kept, exit 0
            raise IngestError(f"{rec.path}: --cameras selects the cameras of RLBench episodes; this is a {rec.kind} "
                              f"recording: choose its cameras with a topic map (--topics MAP.yaml; --print-topics "
                              f"prints the proposed one to edit)")
    if episode_id is not None and len(recordings) != 1:
        raise IngestError(f"episode_id {episode_id!r} names one episode, but the sources hold {len(recordings)} "
                          f"recordings")
    if out.exists() and not cfg.overwrite:
        raise IngestError(f"{out} exists: choose another --out or pass --overwrite")
    calibration = _load_calibration(cfg)
    report = IngestReport(out=out)
    ids: set[str] = set()
    cameras: list[str] = []
    with atomic_output(out, overwrite=True, is_dir=True) as tmp:
        episodes_dir = tmp / "episodes"
        episodes_dir.mkdir(parents=True)
        for rec in track(recordings, "ingesting recordings"):
            eid = episode_id if episode_id is not None else episode_id_of(rec)
            base, k = eid, 1
            while eid in ids:
                k += 1
                eid = f"{base}_{k}"
            ids.add(eid)
            sha = sha256_of(rec.path)
            src = _open(rec, eid, cfg, calibration, report)
            try:
                manifest = write_episode(src, episodes_dir, depth_scale=cfg.depth_scale, source_sha256=sha)
            except DynarendError as err:
                if isinstance(err, IngestError) and str(rec.path) in str(err):
                    raise
                raise IngestError(f"{rec.path}: {err}") from err
            for w in src.warnings:  # after writing: the store adds its own (e.g. depth beyond uint16)
                report.warnings.append(f"{eid}: {w}")
                if log:
                    log(f"warning: {eid}: {w}")
            cameras += [c for c in manifest.cameras if c not in cameras]
            report.episodes.append(
                DatasetEpisode(id=eid, source=str(rec.path), source_sha256=sha, frame_count=manifest.frame_count)
            )
        now = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
        input_hash = hashlib.sha256("".join(sorted(e.source_sha256 for e in report.episodes)).encode()).hexdigest()
        DatasetManifest(
            created_by=__version__,
            episodes=report.episodes,
            cameras=cameras,
            stages={"ingest": StageRecord(config_hash=config_hash(cfg), input_hash=input_hash, finished_at=now,
                                          version=__version__)},
        ).save(tmp / DatasetManifest.FILENAME)
    return report


def _load_calibration(cfg: IngestConfig) -> tuple[object, ...]:
    """The parsed ``--calib`` files (their camera poses join each recording's tf tree as static transforms)."""
    from dynarend_data.ingest.calibration import load_calibration_file

    return tuple(load_calibration_file(Path(p)) for p in cfg.calibration_files)


def _open(rec: Recording, eid: str, cfg: IngestConfig, calibration: tuple[object, ...],
          report: IngestReport) -> SourceEpisode:
    if rec.kind == "lerobot":
        from dynarend_data.ingest.lerobot import open_lerobot_episode

        return open_lerobot_episode(rec.path, rec.part or 0, episode_id=eid, calibration=calibration,
                                    instruction=cfg.instruction)
    if rec.kind == "rlbench":
        from dynarend_data.ingest.rlbench import open_rlbench_episode

        src = open_rlbench_episode(rec.path, episode_id=eid, cameras=cfg.cameras, rate_hz=cfg.rate_hz or 20.0,
                                   instruction=cfg.instruction)  # it wins: variation_descriptions.pkl is not read
        if cfg.markers_s:
            src.keyframe_markers_ns = [round(m * 1e9) for m in cfg.markers_s]  # RLBench frames start at t = 0
        return src
    from dynarend_data.ingest.rosbag import RosbagOptions, open_rosbag_episode

    opts = RosbagOptions(rate_hz=cfg.rate_hz, tolerance_ms=cfg.tolerance_ms, undistort=cfg.undistort,
                         instruction=cfg.instruction, clock_offsets=cfg.clock_offsets, markers_s=cfg.markers_s,
                         calibration=calibration)
    src, tmap = open_rosbag_episode(rec.path, episode_id=eid, kind=rec.kind, topic_map=cfg.topic_map, options=opts)
    src.episode_id = eid
    src.source_kind = rec.kind
    report.topic_maps[eid] = tmap
    return src
