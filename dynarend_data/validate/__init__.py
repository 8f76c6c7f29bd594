"""The validate stage: is a dataset or a records folder sound? Schema, files, frame counts, geometry, timing, shards.

* :func:`dynarend_data.validate.run.validate`: detect the kind of folder and run its checks; returns a report.
* :mod:`dynarend_data.validate.checks`: the checks and their thresholds
  (:class:`~dynarend_data.validate.checks.ValidateConfig`), among them the cross-camera depth consistency that
  names a camera whose extrinsic is off.
* :mod:`dynarend_data.validate.report`: :class:`~dynarend_data.validate.report.ValidationReport`, findings with a
  severity (error / warning / info), a summary, readable (``to_text``) and JSON (``to_json``) forms.

Validation never writes into the folder it checks. Nothing heavy is imported here.
"""
