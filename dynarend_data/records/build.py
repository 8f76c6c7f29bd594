"""The records stage: deterministic, atomic, resumable WebDataset tar shards + ``index.json`` of a dataset.

:func:`build_records` turns every selected (episode, frame t) of a dataset into one sample (see
:mod:`dynarend_data.records.layout`; the plan and the arrays: :mod:`dynarend_data.records.samples`) and writes the
samples in order (episodes sorted by id, frames ascending) into ``RECORDS/shard-000000.tar``, ``shard-000001.tar``,
... each cut before it would exceed ``shard_size`` bytes (:class:`~dynarend_data.records.shards.ShardWriter`).

* **Atomic**: a shard is written under a temporary name, fsynced and renamed; ``index.json`` (a
  :class:`~dynarend_data.formats.records.RecordsIndex`) is written last, so a folder with an index is complete. A
  build holds the folder's lock (:func:`dynarend_data.io.writer_lock`): a second build into the same folder fails at
  once naming the first; temporaries of a killed build are removed by the next one.
* **Deterministic**: tar headers carry no machine information, arrays are written with ``numpy.lib.format`` (no
  pickles), JSON with sorted keys, and every random choice is seeded from ``RecordsConfig.seed`` and the sample's
  key: the same dataset and config give byte-identical shards, whatever ``workers`` is.
* **Resumable**: after each shard, ``.progress.json`` records the shards so far (bytes, sha256, where in the sample
  plan they end). A rerun keeps the recorded shards whose size and sha256 still match and rebuilds from there on;
  the result equals an uninterrupted build.

Heavy libraries (zarr, cv2) are imported inside the functions that need them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import time
from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dynarend_data.dataset.layout import episode_augment_dir, episode_dir
from dynarend_data.errors import DynarendError, FormatError, RecordsError
from dynarend_data.formats.base import config_hash
from dynarend_data.formats.dataset import DatasetManifest
from dynarend_data.formats.episode import EpisodeManifest
from dynarend_data.formats.keyframes import KeyframesManifest
from dynarend_data.formats.records import RecordsIndex, ShardEntry
from dynarend_data.io import atomic_output, atomic_write_text, locked_output
from dynarend_data.progress import track
from dynarend_data.records.config import RecordsConfig, resolve_records_workspace
from dynarend_data.records.layout import LAYOUT_FORMAT, LAYOUT_VERSION, member_prefix
from dynarend_data.records.samples import SampleSource, _augment_manifests, _EpisodeSamples, plan_samples
from dynarend_data.records.shards import (
    EncodedSample,
    ShardWriter,
    encode_sample,
    fsync_dir,
    prepare_out,
    remove_leftovers,
    sha256_file,
    shard_name,
    write_config_doc,
)

__all__ = ["PROGRESS_FILENAME", "RecordsReport", "build_records", "dataset_hash"]

PROGRESS_FILENAME = ".progress.json"
PROGRESS_FORMAT = "dynarend.records_progress"


# ------------------------------------------------------------------------------------------------ report


@dataclass
class RecordsReport:
    """What :func:`build_records` wrote.

    Attributes:
        out: the records folder.
        index: the index written last.
        resumed_shards: shards kept from an interrupted earlier build (verified by size and sha256).
        skipped: one line per selected frame left out (no action known at its next keyframe, ...).
        augment_views: views from the augment folder (generated or warped) written, over all samples.
        seconds: wall time of the build.
        notes: one line per episode whose samples have no action (no end-effector pose: camera-only) or an unknown
            gripper state, saying how they are encoded.
    """

    out: Path
    index: RecordsIndex
    resumed_shards: int = 0
    skipped: list[str] = field(default_factory=list)
    augment_views: int = 0
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)

    @property
    def samples(self) -> int:
        """Samples written."""
        return self.index.total_samples

    @property
    def shards(self) -> int:
        """Shards written."""
        return len(self.index.shards)

    @property
    def total_bytes(self) -> int:
        """Bytes of all shards."""
        return sum(s.bytes for s in self.index.shards)

    @property
    def bytes_per_sample(self) -> float:
        """Mean shard bytes per sample (tar headers and padding included)."""
        return self.index.bytes_per_sample


def _load_dataset(dataset: Path) -> tuple[DatasetManifest, dict[str, KeyframesManifest]]:
    """Load ``dataset.json`` and every episode's ``keyframes.json`` (RecordsError naming what is missing)."""
    try:
        manifest = DatasetManifest.load(dataset / DatasetManifest.FILENAME)
    except FormatError as err:
        raise RecordsError(f"{dataset}: not a dataset: {err}") from err
    if not manifest.episodes:
        raise RecordsError(f"{dataset / DatasetManifest.FILENAME}: the dataset has no episodes")
    keyframes: dict[str, KeyframesManifest] = {}
    for ep in sorted(manifest.episodes, key=lambda e: e.id):
        ep_dir = episode_dir(dataset, ep.id)
        if not (ep_dir / EpisodeManifest.FILENAME).is_file():
            raise RecordsError(f"episode {ep.id!r}: {ep_dir / EpisodeManifest.FILENAME} not found (listed in "
                               f"{dataset / DatasetManifest.FILENAME})")
        path = ep_dir / KeyframesManifest.FILENAME
        if not path.is_file():
            raise RecordsError(f"episode {ep.id!r}: {path} not found: run `dynarend keyframe {dataset}` first")
        try:
            kf = KeyframesManifest.load(path)
        except FormatError as err:
            raise RecordsError(f"episode {ep.id!r}: {err}") from err
        if kf.frame_count != ep.frame_count:
            raise RecordsError(f"episode {ep.id!r}: {path} has frame_count {kf.frame_count}, the dataset lists "
                               f"{ep.frame_count} frames: rerun `dynarend keyframe {dataset}`")
        from dynarend_data.dataset.episodes import EpisodeReader

        try:  # every chunk file there (one stat each) before anything is written; contents are checked on reading
            EpisodeReader(ep_dir).verify_chunks(checksums=False)
        except FormatError as err:
            raise RecordsError(f"episode {ep.id!r}: {err}") from err
        keyframes[ep.id] = kf
    return manifest, keyframes


def _robot_notes(dataset: Path, plan: Sequence[SampleSource]) -> list[str]:
    """One line per episode of ``plan`` whose samples lack an action or a known gripper state (RecordsReport.notes)."""
    from dynarend_data.dataset.episodes import EpisodeReader

    notes: list[str] = []
    by_episode: dict[str, list[SampleSource]] = {}
    for src in plan:
        by_episode.setdefault(src.episode, []).append(src)
    for ep, srcs in by_episode.items():
        try:
            st = EpisodeReader(episode_dir(dataset, ep)).state()
        except (FormatError, OSError):
            continue  # the build itself reported it
        if not np.isfinite(st["ee_pose"]).all(axis=1).any():
            notes.append(f"episode {ep!r}: no end-effector pose in any frame: its {len(srcs)} sample(s) have no "
                         f"action (meta.has_action false): pretraining only")
            continue
        g = st["gripper_open"]
        unknown = sum(int(g[s.keyframe]) not in (0, 1) for s in srcs)
        if unknown:
            notes.append(f"episode {ep!r}: gripper state unknown at the next keyframe of {unknown} of {len(srcs)} "
                         f"sample(s): action.gripper_open = -1 (meta.gripper_known false), left out of the gripper "
                         f"loss")
    return notes


def dataset_hash(dataset: Path) -> str:
    """Return the sha256 over the manifests a build reads (its ``dataset_hash``).

    That is ``dataset.json`` (without the stages' ``finished_at`` times, so rerunning a stage that writes the same
    output keeps the hash), each ``episode.json``, ``keyframes.json`` and augment ``poses.json`` (canonical JSON,
    so formatting does not matter), and teacher feature files by name and size.

    Args:
        dataset: the dataset folder.

    Returns:
        The hex digest.
    """
    dataset = Path(dataset)
    manifest, keyframes = _load_dataset(dataset)
    return _dataset_hash(dataset, manifest, keyframes)


def _dataset_hash(dataset: Path, manifest: DatasetManifest, keyframes: dict[str, KeyframesManifest]) -> str:
    doc = manifest.model_dump(mode="json")
    if doc.get("split") is None:  # datasets without a split hash as they did before the field existed
        doc.pop("split", None)
    for record in doc.get("stages", {}).values():  # when a stage ran is not what the dataset holds
        record.pop("finished_at", None)
    canon = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    parts: list[str] = [f"dataset:{hashlib.sha256(canon.encode()).hexdigest()}"]
    for ep in sorted(keyframes):
        ep_dir = episode_dir(dataset, ep)
        try:
            parts.append(f"episode:{ep}:{EpisodeManifest.load(ep_dir / EpisodeManifest.FILENAME).content_hash()}")
        except FormatError as err:
            raise RecordsError(f"episode {ep!r}: {err}") from err
        parts.append(f"keyframes:{ep}:{keyframes[ep].content_hash()}")
        for folder, traj in _augment_manifests(dataset, ep):
            parts.append(f"augment:{ep}:{folder.parent.name}/{folder.name}:{traj.content_hash()}")
        for feat in sorted(episode_augment_dir(dataset, ep).glob("*/features/*.npy")):
            parts.append(f"features:{ep}:{feat.parent.parent.name}/{feat.name}:{feat.stat().st_size}")
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


# ------------------------------------------------------------------------------------------------ resuming


def _resume_point(out: Path, cfg_hash: str, ds_hash: str) -> tuple[list[ShardEntry], list[int]]:
    """The shards of an interrupted build that still match (size and sha256), with their plan end positions."""
    path = out / PROGRESS_FILENAME
    if not path.is_file():
        return [], []
    try:
        prog = json.loads(path.read_text(encoding="utf-8"))
        if prog.get("format") != PROGRESS_FORMAT or prog.get("config_hash") != cfg_hash or \
                prog.get("dataset_hash") != ds_hash:
            return [], []
        rows = [(ShardEntry.model_validate(r["shard"]), int(r["plan_end"])) for r in prog["shards"]]
    except (ValueError, KeyError, TypeError, OSError):
        return [], []
    kept: list[ShardEntry] = []
    ends: list[int] = []
    for i, (entry, end) in enumerate(rows):
        f = out / entry.name
        if entry.name != shard_name(i) or not f.is_file() or f.stat().st_size != entry.bytes:
            break
        if sha256_file(f) != entry.sha256:
            break
        kept.append(entry)
        ends.append(end)
    return kept, ends


def _write_progress(out: Path, cfg_hash: str, ds_hash: str, entries: list[ShardEntry], ends: list[int]) -> None:
    doc = {
        "format": PROGRESS_FORMAT,
        "format_version": 1,
        "config_hash": cfg_hash,
        "dataset_hash": ds_hash,
        "shards": [{"shard": e.model_dump(mode="json"), "plan_end": n} for e, n in zip(entries, ends)],
    }
    atomic_write_text(out / PROGRESS_FILENAME, json.dumps(doc, indent=1, sort_keys=True) + "\n")


# ------------------------------------------------------------------------------------------------ the stage


def _samples(
    cfg: RecordsConfig,
    dataset: Path,
    keyframes: dict[str, KeyframesManifest],
    plan: list[SampleSource],
    start: int,
    workers: int,
) -> Generator[tuple[int, EncodedSample | str, int], None, None]:
    """Yield ``(plan position, encoded sample or skip reason, augment views)`` for ``plan[start:]``, in order.

    With ``workers > 1`` samples are built by a thread pool a few samples ahead (zarr, OpenCV and numpy release
    the GIL); every sample depends only on its own key, so the output does not depend on the scheduling.
    """
    from collections import deque
    from concurrent.futures import Future, ThreadPoolExecutor

    contexts: dict[str, _EpisodeSamples] = {}

    def context(ep: str) -> _EpisodeSamples:
        ctx = contexts.get(ep)
        if ctx is None:
            ctx = contexts[ep] = _EpisodeSamples(cfg, dataset, ep, keyframes[ep])
            while len(contexts) > 2:  # at most the episodes of the samples in flight
                contexts.pop(next(iter(contexts)))
        return ctx

    def job(ctx: _EpisodeSamples, pos: int) -> tuple[int, EncodedSample | str, int]:
        src = plan[pos]
        built = ctx.sample(src)
        if isinstance(built, str):
            return pos, built, 0
        fields, n_aug = built
        key = f"{src.episode}/{src.frame:06d}"
        return pos, encode_sample(member_prefix(src.episode, src.frame), fields, key, rgb_codec=cfg.rgb_codec,
                                  depth_codec=cfg.depth_codec_used, quality=cfg.quality), n_aug

    if workers <= 1:
        for pos in range(start, len(plan)):
            yield job(context(plan[pos].episode), pos)
        return
    pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="records-sample")
    pending: deque[Future[tuple[int, EncodedSample | str, int]]] = deque()
    try:
        for pos in range(start, len(plan)):
            pending.append(pool.submit(job, context(plan[pos].episode), pos))
            if len(pending) > 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@locked_output("out", "dynarend records", inputs=("dataset",))
def build_records(
    cfg: RecordsConfig, dataset: Path, out: Path, *, overwrite: bool = False, workers: int | None = None
) -> RecordsReport:
    """Write the records of ``dataset`` into ``out``: shards, ``records_config.json``, then ``index.json``.

    Args:
        cfg: what to write.
        dataset: the dataset folder (``dataset.json``, ``episodes/<id>/`` with ``keyframes.json``, optional
            ``augment/``).
        out: the records folder (created; an interrupted build there is resumed).
        overwrite: rebuild complete records in ``out``.
        workers: threads building samples (default: 2, or 1 on a single core); the output does not depend on it.

    Returns:
        The report (index, resumed shards, skipped frames, seconds).

    Raises:
        RecordsError: an episode has no ``keyframes.json`` (run ``dynarend keyframe``), ``out`` holds complete
            records and ``overwrite`` is false, ``out`` holds other files, a source is unreadable, nothing to write.
    """
    t0 = time.perf_counter()
    dataset, out = Path(dataset), Path(out)
    manifest, keyframes = _load_dataset(dataset)
    ds_hash = _dataset_hash(dataset, manifest, keyframes)
    cfg_hash = config_hash(cfg)  # of the setting (the pipeline compares it); the box is resolved once, here
    cfg, ws_record = resolve_records_workspace(cfg, dataset)
    plan = plan_samples(cfg, keyframes)
    if not plan:
        raise RecordsError(f"{dataset}: no frames selected (frames={cfg.frames_spec!r})")
    args = (cfg, dataset, plan, keyframes, cfg_hash, ds_hash, ws_record, workers, t0)
    if overwrite and (out / RecordsIndex.FILENAME).is_file():
        # complete records are replaced whole: the new build is made beside them and swapped in when complete, so a
        # failure (a damaged source, a full disk) or a kill leaves the old records as they were
        prepare_out(out, overwrite=False, check_only=True)
        try:
            with atomic_output(out, overwrite=True, is_dir=True, owned=False) as work:  # index.json marks it
                report = _build(*args, work)
        except OSError as err:
            raise RecordsError(f"{out}: writing records failed: {err}") from err
        return dataclasses.replace(report, out=out)
    created = not out.exists()
    try:
        return _build(*args, out)
    except (DynarendError, OSError):
        if created:  # made by this run and not complete: nothing half-written stays (a kill keeps it to resume)
            shutil.rmtree(out, ignore_errors=True)
        raise


def _build(
    cfg: RecordsConfig,
    dataset: Path,
    plan: list[SampleSource],
    keyframes: dict[str, KeyframesManifest],
    cfg_hash: str,
    ds_hash: str,
    ws_record: Any,
    workers: int | None,
    t0: float,
    out: Path,
) -> RecordsReport:
    """Build (or resume) the records of ``plan`` in the folder ``out``: the body of :func:`build_records`."""
    try:
        prepare_out(out, overwrite=False)
        entries, ends = _resume_point(out, cfg_hash, ds_hash)
        resumed = len(entries)
        start = ends[-1] if ends else 0
        skipped: list[str] = []
        generated = 0

        def on_shard(entry: ShardEntry, plan_end: int) -> None:
            entries.append(entry)
            ends.append(plan_end)
            _write_progress(out, cfg_hash, ds_hash, entries, ends)

        with ShardWriter(out, cfg.shard_size, start=len(entries), on_shard=on_shard) as writer:
            if resumed == 0:
                _write_progress(out, cfg_hash, ds_hash, [], [])
            n_workers = workers if workers is not None else min(2, os.cpu_count() or 1)
            stream = _samples(cfg, dataset, keyframes, plan, start, n_workers)
            with contextlib.closing(stream):
                for pos, enc, n_gen in track(stream, "records", total=len(plan) - start):
                    if isinstance(enc, str):
                        skipped.append(enc)
                        continue
                    writer.add(enc, pos)
                    generated += n_gen
        total = sum(e.samples for e in entries)
        if total == 0:
            raise RecordsError(f"{dataset}: every selected frame was skipped: {skipped[:3]}")
        remove_leftovers(out, len(entries))
        write_config_doc(out, cfg.model_dump(mode="json"), cfg_hash, ds_hash, LAYOUT_FORMAT, LAYOUT_VERSION)
        from dynarend_data.dataset_tools import compute_stats

        split = DatasetManifest.load(dataset / DatasetManifest.FILENAME).split
        index = RecordsIndex(
            dataset_hash=ds_hash,
            config_hash=cfg_hash,
            sample_layout_version=LAYOUT_VERSION,
            shards=entries,
            total_samples=total,
            bytes_per_sample=sum(e.bytes for e in entries) / total,
            config=cfg.model_dump(mode="json"),
            sample_layout=LAYOUT_FORMAT,
            workspace=ws_record,
            split=split,
            stats=compute_stats(dataset, sorted(keyframes), keyframes)[0],
        )
        index.save(out / RecordsIndex.FILENAME)
        fsync_dir(out)
        with contextlib.suppress(FileNotFoundError):
            (out / PROGRESS_FILENAME).unlink()
    except RecordsError:
        raise
    except DynarendError as err:  # a source that cannot be read (FormatError, GeometryError, ...): wrapped once
        raise RecordsError(f"{dataset}: {err}") from err
    except OSError as err:
        raise RecordsError(f"{out}: writing records failed: {err}") from err
    notes = _robot_notes(dataset, plan)
    if cfg.generated_views > 0 and generated == 0 and resumed == 0:  # before, only validate said so
        notes.insert(0, f"no generated or warped views in any sample: {dataset} has no augment output for the "
                        f"selected keyframes (run `dynarend augment {dataset}` first, or pass --generated-views 0 "
                        f"to build records of the recorded views only)")
    return RecordsReport(out=out, index=index, resumed_shards=resumed, skipped=skipped, augment_views=generated,
                         seconds=time.perf_counter() - t0, notes=notes)
