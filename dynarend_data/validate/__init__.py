"""The validate stage: is a dataset or a records folder sound? Schema, files, frame counts, geometry, timing, shards.

* :func:`dynarend_data.validate.run.validate`: detect the kind of folder and run its checks; returns a report.
* :mod:`dynarend_data.validate.config`: :class:`~dynarend_data.validate.config.ValidateConfig`, the thresholds.
* :mod:`dynarend_data.validate.dataset_checks`: the dataset checks (manifests, files, frame counts, timing, ...).
* :mod:`dynarend_data.validate.geometry_checks`: rigid-transform errors and the cross-camera depth consistency
  that names a camera whose extrinsic is off.
* :mod:`dynarend_data.validate.records_checks`: the records checks (index, shards, members, samples); member
  names by :mod:`dynarend_data.records.members`, the rules the training reader applies.
* :mod:`dynarend_data.validate.report`: :class:`~dynarend_data.validate.report.ValidationReport`, findings with a
  severity (error / warning / info), a summary, readable (``to_text``) and JSON (``to_json``) forms.

Validation never writes into the folder it checks. Nothing heavy is imported here.
"""
