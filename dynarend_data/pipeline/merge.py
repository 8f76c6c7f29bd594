"""Merge the per-recording outputs of a job into one dataset folder and one records folder.

* ``<output>/dataset/``: ``episodes/<id>/`` and ``augment/<id>/`` of every recording that finished, as hard links
  of the files in its work folder (copies where the file system has no hard links: no data is duplicated on disk,
  and deleting ``work/`` later keeps the dataset whole), then ``dataset.json`` last: the episodes sorted by id, the
  cameras in order of first appearance, and per stage a record with the job's config hash and the sha256 over the
  recordings' own input hashes.
* ``<output>/records/``: the recordings' shards, renumbered in episode-id order, and one ``index.json``
  (:func:`~dynarend_data.records.merge.merge_records`), whose ``dataset_hash`` is that of the merged dataset.

Both are deterministic functions of the recordings' outputs, so every executor and every resumed run gives the
same bytes; both are skipped when what they would write is already there.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import os
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dynarend_data import __version__
from dynarend_data.dataset.layout import EPISODE_FILE, EPISODES_DIR, episode_augment_dir, episode_dir
from dynarend_data.errors import ConfigError, DynarendError, PipelineError
from dynarend_data.formats.common import StageRecord
from dynarend_data.formats.dataset import DatasetManifest
from dynarend_data.geometry.workspace import union_workspace
from dynarend_data.io import atomic_output
from dynarend_data.pipeline.job import Job

__all__ = ["link_tree", "merge_dataset", "merge_records"]


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def link_tree(src: Path, dst: Path) -> None:
    """Mirror ``src`` into ``dst`` with hard links (copies where links fail); dot-names (temporaries) are left out."""
    shutil.copytree(src, dst, copy_function=_link_or_copy,
                    ignore=lambda _d, names: [n for n in names if n.startswith(".")])


def _strip_times(man: DatasetManifest) -> dict[str, Any]:
    doc = man.model_dump(mode="json")
    for rec in doc["stages"].values():
        rec.pop("finished_at", None)
    return doc


def merged_manifest(job: Job, ids: Sequence[str]) -> DatasetManifest:
    """The ``dataset.json`` of the merged dataset of the recordings ``ids`` (their work datasets must be done)."""
    episodes = []
    cameras: list[str] = []
    workspaces = []
    stages: dict[str, list[tuple[str, StageRecord]]] = {}
    for eid in sorted(ids):
        path = job.work / eid / "dataset" / DatasetManifest.FILENAME
        try:
            man = DatasetManifest.load(path)
        except DynarendError as err:
            raise PipelineError(f"merging the dataset: {err}") from err
        episodes += man.episodes
        cameras += [c for c in man.cameras if c not in cameras]
        workspaces.append(man.workspace)
        for name, rec in man.stages.items():
            stages.setdefault(name, []).append((eid, rec))
    records = {}
    for name, recs in stages.items():
        if len(recs) != len(ids) or len({r.config_hash for _, r in recs}) != 1:
            continue  # not every recording has run it with one config (e.g. a stage that is off): leave it out
        inputs = hashlib.sha256("\n".join(f"{eid}:{r.input_hash}" for eid, r in recs).encode()).hexdigest()
        records[name] = StageRecord(config_hash=recs[0][1].config_hash, input_hash=inputs,
                                    finished_at=max(r.finished_at for _, r in recs), version=__version__)
    try:  # each recording resolved `auto` on its own: the merged dataset names their union (the records' box)
        workspace = union_workspace(workspaces)
    except ConfigError as err:
        raise PipelineError(f"merging the dataset: {err}") from err
    return DatasetManifest(created_by=__version__, episodes=episodes, cameras=cameras, stages=records,
                           workspace=workspace)


def merge_dataset(job: Job, ids: Sequence[str], *, changed: bool) -> tuple[Path, bool]:
    """Write ``<output>/dataset`` from the recordings ``ids``; return ``(folder, whether it was written)``.

    Args:
        job: the job.
        ids: the recordings whose outputs are done.
        changed: whether any stage ran in this run (then the dataset is rebuilt even when its manifest matches).
    """
    out = job.dataset
    manifest = merged_manifest(job, ids)
    current = None
    with contextlib.suppress(DynarendError):
        current = DatasetManifest.load(out / DatasetManifest.FILENAME)
    complete = all((episode_dir(out, e) / EPISODE_FILE).is_file() for e in ids)
    if not changed and current is not None and complete and _strip_times(current) == _strip_times(manifest):
        return out, False
    with contextlib.suppress(OSError):  # temporaries of a merge that was killed
        for p in out.parent.iterdir():
            if p.name.startswith(f".{out.name}.") and p.name.endswith(".partial"):
                shutil.rmtree(p, ignore_errors=True)
    with atomic_output(out, overwrite=True, is_dir=True) as tmp:
        (tmp / EPISODES_DIR).mkdir(parents=True)
        for eid in sorted(ids):
            ds = job.work / eid / "dataset"
            link_tree(episode_dir(ds, eid), episode_dir(tmp, eid))
            if episode_augment_dir(ds, eid).is_dir():
                link_tree(episode_augment_dir(ds, eid), episode_augment_dir(tmp, eid))
        manifest.save(tmp / DatasetManifest.FILENAME)
    return out, True


def merge_records(job: Job, ids: Sequence[str]) -> Any:
    """Write ``<output>/records`` from the recordings' records (a RecordsReport; nothing written when up to date)."""
    from dynarend_data.errors import RecordsError
    from dynarend_data.records.build import dataset_hash
    from dynarend_data.records.merge import merge_records as merge

    try:
        return merge([job.work / eid / "records" for eid in sorted(ids)], job.records,
                     dataset_hash=dataset_hash(job.dataset), overwrite=True)
    except RecordsError as err:
        raise PipelineError(f"merging the records: {err}") from err


def now() -> str:
    """ISO 8601 UTC, seconds."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
