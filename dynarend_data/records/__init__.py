"""The records stage: a dataset (episodes, keyframes, augment views) -> sharded WebDataset training samples.

* :mod:`dynarend_data.records.config`: :class:`~dynarend_data.records.config.RecordsConfig`, what a build makes.
* :mod:`dynarend_data.records.layout`: the sample layout (member keys, dtypes, shapes), its JSON Schema and a checker.
* :mod:`dynarend_data.records.build`: :func:`~dynarend_data.records.build.build_records`, the stage:
  deterministic, atomic and resumable shard writing with ``index.json`` written last.
* :mod:`dynarend_data.records.samples`: the sample plan and each sample's arrays (views, points, action).
* :mod:`dynarend_data.records.shards`: tar member encoding and :class:`~dynarend_data.records.shards.ShardWriter`.
* :mod:`dynarend_data.records.merge`: :func:`~dynarend_data.records.merge.merge_records`.
* :mod:`dynarend_data.records.reader`: :class:`~dynarend_data.records.reader.RecordsDataset`, a torch
  ``IterableDataset`` over the shards (shuffling, worker/rank splitting, resuming, safe decoding).

Nothing heavy is imported here: ``import dynarend_data.records`` imports neither torch nor cv2 nor zarr.
"""
