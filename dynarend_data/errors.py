"""Typed errors: one base class, one subclass per stage.

A stage wraps lower-level exceptions exactly once, at its boundary, into its own subclass with a message that
names the file, topic or field, what was expected and what was found. The CLI prints ``error: <message>`` and
exits 1 for any :class:`DynarendError`.
"""

from __future__ import annotations


class DynarendError(Exception):
    """Base class of every error this package raises on bad input or a failed run."""


class ConfigError(DynarendError):
    """A configuration value is invalid (a CLI flag, a YAML job file, a config model)."""


class FormatError(DynarendError):
    """An on-disk manifest is unreadable, of an unknown or newer format version, or fails validation."""


class GeometryError(DynarendError):
    """A geometric quantity is invalid (not a rotation, a singular intrinsics matrix, a bad shape)."""


class DatasetError(DynarendError):
    """A dataset folder (``dataset.json``, its episodes) is missing or not what the dataset layer expects.

    Raised by :mod:`dynarend_data.dataset`; each stage wraps it once into its own error at its boundary.
    """


class CalibrationError(DynarendError):
    """Camera calibration is missing, inconsistent or of an unsupported model."""


class ColmapError(CalibrationError):
    """A COLMAP model could not be read or written (``dynarend_data.colmap_io``; its callers wrap it)."""


class SynthError(DynarendError):
    """The synthetic generator was asked for something it cannot produce."""


class IngestError(DynarendError):
    """A recording could not be turned into an episode."""


class KeyframeError(DynarendError):
    """Keyframe discovery failed."""


class AugmentError(DynarendError):
    """Point-cloud fusion, view warping or novel-view generation failed."""


class PluginNotFoundError(DynarendError):
    """A plugin name is not registered; the message lists the available ones."""


class MissingDependencyError(DynarendError):
    """An optional dependency of a plugin is not installed; the message names the extra that installs it."""


class RecordsError(DynarendError):
    """Writing or reading training records failed."""


class ValidationError(DynarendError):
    """A dataset or records folder failed validation."""


class TrainError(DynarendError):
    """Training or evaluation failed."""


class PipelineError(DynarendError):
    """A batch job is invalid or one of its tasks failed."""


class ExportError(DynarendError):
    """Exporting to an external format failed."""


class OwnershipError(DynarendError):
    """An output path holds something dynarend did not write, so it will not replace or delete it."""
