"""Merging complete records folders into one: shards renumbered in order (hard-linked), one ``index.json``."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from dynarend_data.errors import FormatError, RecordsError
from dynarend_data.formats.common import ResolvedWorkspace
from dynarend_data.formats.records import RecordsIndex, ShardEntry
from dynarend_data.io import temp_name
from dynarend_data.records.build import RecordsReport
from dynarend_data.records.shards import (
    fsync_dir,
    prepare_out,
    remove_leftovers,
    shard_name,
    write_config_doc,
)

__all__ = ["merge_records"]


def _merged_workspace(
    parts: Sequence[Path], indexes: Sequence[RecordsIndex]
) -> tuple[ResolvedWorkspace | None, dict[str, Any], list[str]]:
    """The workspace, config and notes of merged records: the union of the parts' boxes (``union_workspace``)."""
    from dynarend_data.errors import ConfigError
    from dynarend_data.geometry.workspace import union_workspace

    first = indexes[0]
    boxes = [i.workspace for i in indexes if i.workspace is not None]
    try:
        ws = union_workspace(boxes)
    except ConfigError as err:
        raise RecordsError(f"{parts[0].parent}: merging {len(parts)} records: {err}") from err
    if ws is None or ws is boxes[0]:
        return first.workspace, dict(first.config), []
    config = {**first.config, "workspace_min": list(ws.lower), "workspace_max": list(ws.upper)}
    note = (f"the {len(boxes)} parts fitted {len({(b.lower, b.upper) for b in boxes})} different workspaces "
            f"(workspace: auto); the merged records name their union {[round(v, 3) for v in ws.lower]} / "
            f"{[round(v, 3) for v in ws.upper]}, the box the model grid takes")
    return ws, config, [note]


def merge_records(parts: Sequence[Path], out: Path, *, dataset_hash: str, overwrite: bool = False) -> RecordsReport:
    """Merge complete records folders into one: their shards renumbered in order, then one ``index.json``.

    The batch runner builds records per recording (independently, in parallel) and merges them with this. Shards
    keep their bytes (hard-linked when the filesystem allows, else copied): part 0's shards become
    ``shard-000000.tar``, ... followed by part 1's, so the merged folder is a deterministic function of the parts
    and their order. Merging into a folder that already holds exactly this merge writes nothing.

    Args:
        parts: complete records folders (each with ``index.json``), all built with the same config.
        out: the merged records folder.
        dataset_hash: the ``dataset_hash`` of the merged index (that of the dataset the parts together came from).
        overwrite: replace complete records in ``out`` that differ from this merge.

    Returns:
        The report (``resumed_shards`` counts the shards already in place when nothing had to be written).

    Raises:
        RecordsError: no parts, a part without ``index.json`` or with a missing or resized shard, parts built
            with different configs or sample layouts, or differing complete records in ``out`` without
            ``overwrite``.
    """
    t0 = time.perf_counter()
    out = Path(out)
    if not parts:
        raise RecordsError(f"{out}: no records to merge")
    indexes: list[RecordsIndex] = []
    for part in parts:
        try:
            indexes.append(RecordsIndex.load(Path(part) / RecordsIndex.FILENAME))
        except FormatError as err:
            raise RecordsError(f"{part}: not complete records: {err}") from err
    for part, idx in zip(parts[1:], indexes[1:]):
        first = indexes[0]
        if (idx.config_hash, idx.sample_layout_version) != (first.config_hash, first.sample_layout_version):
            raise RecordsError(f"{part}: built with config {idx.config_hash[:12]} (sample layout "
                               f"v{idx.sample_layout_version}), but {parts[0]} with {first.config_hash[:12]} "
                               f"(v{first.sample_layout_version}): records of different configs do not merge")
    workspace, config, notes = _merged_workspace(parts, indexes)
    sources: list[Path] = []
    entries: list[ShardEntry] = []
    for part, idx in zip(parts, indexes):
        for e in idx.shards:
            sources.append(Path(part) / e.name)
            entries.append(e.model_copy(update={"name": shard_name(len(entries))}))
    total = sum(e.samples for e in entries)
    first = indexes[0]
    from dynarend_data.dataset_tools import merge_stats

    stats = merge_stats([i.stats for i in indexes if i.stats is not None]) \
        if all(i.stats is not None for i in indexes) else None
    index = RecordsIndex(
        dataset_hash=dataset_hash,
        config_hash=first.config_hash,
        sample_layout_version=first.sample_layout_version,
        shards=entries,
        total_samples=total,
        bytes_per_sample=sum(e.bytes for e in entries) / total if total else 0.0,
        config=config,
        workspace=workspace,
        sample_layout=first.sample_layout,
        split=first.split if all(i.split == first.split for i in indexes) else None,
        stats=stats,
    )
    if (out / RecordsIndex.FILENAME).is_file():
        try:
            current: RecordsIndex | None = RecordsIndex.load(out / RecordsIndex.FILENAME)
        except FormatError:
            current = None
        in_place = all((out / e.name).is_file() and (out / e.name).stat().st_size == e.bytes for e in entries)
        if current == index and in_place:
            return RecordsReport(out=out, index=index, resumed_shards=len(entries), notes=notes,
                                 seconds=time.perf_counter() - t0)
        if not overwrite:
            raise RecordsError(f"{out}: complete records of another merge exist ({RecordsIndex.FILENAME} is "
                               f"present): pass overwrite=True to replace them")
    try:
        prepare_out(out, overwrite=True)
        for src, entry in zip(sources, entries):
            if not src.is_file() or src.stat().st_size != entry.bytes:
                raise RecordsError(f"{src}: missing or not {entry.bytes} bytes as its {RecordsIndex.FILENAME} says")
            tmp = out / temp_name(entry.name)
            try:
                os.link(src, tmp)
            except OSError:  # no hard links here (another filesystem, FAT, some network mounts): copy
                shutil.copyfile(src, tmp)
            os.replace(tmp, out / entry.name)
        remove_leftovers(out, len(entries))
        write_config_doc(out, config, first.config_hash, dataset_hash, first.sample_layout,
                         first.sample_layout_version)
        fsync_dir(out)
        index.save(out / RecordsIndex.FILENAME)
        fsync_dir(out)
    except OSError as err:
        raise RecordsError(f"{out}: merging records failed: {err}") from err
    return RecordsReport(out=out, index=index, seconds=time.perf_counter() - t0, notes=notes)
