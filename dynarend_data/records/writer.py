"""Re-exports of the records stage, kept for code that imports ``dynarend_data.records.writer``.

The stage lives in :mod:`dynarend_data.records.build` (:func:`build_records`, resuming),
:mod:`dynarend_data.records.samples` (the plan and the sample arrays), :mod:`dynarend_data.records.shards` (tar
encoding, :class:`ShardWriter`) and :mod:`dynarend_data.records.merge` (:func:`merge_records`); import from those.
"""

from __future__ import annotations

from dynarend_data.records.build import PROGRESS_FILENAME, RecordsReport, build_records, dataset_hash
from dynarend_data.records.merge import merge_records
from dynarend_data.records.samples import SampleSource, plan_samples
from dynarend_data.records.shards import CONFIG_FILENAME, EncodedSample, ShardWriter, encode_sample, shard_name

__all__ = [
    "CONFIG_FILENAME",
    "PROGRESS_FILENAME",
    "EncodedSample",
    "RecordsReport",
    "SampleSource",
    "ShardWriter",
    "build_records",
    "dataset_hash",
    "encode_sample",
    "merge_records",
    "plan_samples",
    "shard_name",
]
