"""``pipelines/<job>.yaml``: a declarative batch job, and ``<output>/report.json``: what a run of it did.

A job names its recordings (paths and globs; kinds auto-detected), the topic map, each stage's options (the keyword
arguments of that stage's config model, checked by :mod:`dynarend_data.pipeline.job` when the job is loaded), the
output folder and the executor. Relative paths are relative to the job file's folder. Hand-written job files may
leave out ``format`` and ``format_version``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from dynarend_data.formats.base import Frozen, Manifest

SYNTH_FORMATS = ("ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench")
STAGE_NAMES = ("ingest", "keyframe", "augment", "records")


class ExecutorConfig(Frozen):
    """Where the job's tasks run: a local process pool (default) or Ray."""

    kind: Literal["local", "ray"] = Field("local", description="local process pool, or Ray (one machine or a cluster)")
    workers: int | None = Field(
        None, ge=1, description="local: worker processes (default: CPU cores); ray: CPUs of a local Ray it starts"
    )
    address: str | None = Field(None, description="Ray cluster address, e.g. 'auto'; None starts a local Ray")
    num_gpus_per_generator: float = Field(
        0.0, ge=0.0, description="ray: GPUs of each augment actor when a generator other than 'none' runs"
    )
    generator_actors: int = Field(1, ge=1, description="ray: size of the augment actor pool (GPU generators)")
    max_retries: int = Field(
        2, ge=0, description="reruns of a task whose worker process died (not of a task that raised an error)"
    )


class PipelineStages(Frozen):
    """Per-stage options: the keyword arguments of each stage's config model; null turns a stage off."""

    ingest: dict[str, Any] = Field(default_factory=dict, description="IngestConfig (topic_map: use 'topics')")
    keyframe: dict[str, Any] = Field(default_factory=dict, description="KeyframeConfig")
    augment: dict[str, Any] | None = Field(None, description="AugmentConfig; null (default) = no augment stage")
    records: dict[str, Any] | None = Field(default_factory=dict, description="RecordsConfig; null = no records")


class SyntheticSources(Frozen):
    """Synthetic recordings the job writes before it starts, when ``out`` does not exist (for demos and tests)."""

    out: str = Field(description="folder to write them into (list it, or globs inside it, under 'sources')")
    formats: list[Literal["ros1", "ros2-sqlite", "ros2-mcap", "mcap", "rlbench"]] = Field(
        min_length=1, description="one recording per entry, in this format"
    )
    seed: int = Field(0, description="recording i uses seed + i")
    scene: dict[str, Any] = Field(
        default_factory=dict, description="SynthConfig options, e.g. duration_s, width, height, camera_rate_hz"
    )


class PipelineJob(Manifest):
    """Sources (paths and globs), topic map, per-stage config, output location and executor."""

    FORMAT = "dynarend.pipeline"
    VERSION = 1

    name: str = Field(min_length=1)
    sources: list[str] = Field(min_length=1, description="paths or globs of recordings; kinds are auto-detected")
    topics: str | dict[str, Any] | None = Field(
        None, description="topic map: a YAML file (schemas/topic_map.schema.json) or the map inline; "
                          "None = proposed per recording"
    )
    stages: PipelineStages = PipelineStages()
    output: str = Field(description="job folder: dataset/ (all episodes), records/ (one index), work/, report.json")
    executor: ExecutorConfig = ExecutorConfig()
    synthetic: SyntheticSources | None = Field(None, description="synthetic recordings to write first (demos)")

    @classmethod
    def load(cls, path: Path) -> PipelineJob:
        """Read a YAML (or JSON) job file; errors name the file and the field."""
        return cls.load_yaml(path, "a pipeline job YAML")


class StageRun(Frozen):
    """One stage of one recording in a run."""

    stage: str
    status: Literal["ran", "up-to-date", "failed", "not-run", "off"]
    seconds: float = Field(0.0, ge=0)
    reason: str = Field("", description="why it ran (no output, config changed, forced, ...) or did not")
    error: str | None = None


class RecordingRun(Frozen):
    """One recording in a run: its episode id, source, kind, outcome and stages."""

    id: str
    source: str
    kind: str
    status: Literal["done", "failed"]
    seconds: float = Field(0.0, ge=0)
    attempts: int = Field(1, ge=0, description="tasks started (more than 1 when a worker process died)")
    stages: list[StageRun]
    error: str | None = None
    warnings: list[str] = Field(default_factory=list)


class PipelineReport(Manifest):
    """``<output>/report.json``: per recording, per stage: status, time, error; then the merged outputs."""

    FORMAT = "dynarend.pipeline_report"
    VERSION = 1
    FILENAME = "report.json"

    job: str = Field(description="job name")
    job_file: str
    executor: str
    workers: int = Field(ge=1)
    started_at: str = Field(description="ISO 8601 UTC")
    seconds: float = Field(ge=0)
    recordings: list[RecordingRun]
    dataset: str | None = Field(None, description="merged dataset folder (None when no recording succeeded)")
    records: str | None = Field(None, description="merged records folder")
    episodes: int = Field(0, ge=0)
    samples: int = Field(0, ge=0)
    shards: int = Field(0, ge=0)
    failed: int = Field(0, ge=0, description="recordings that failed")
    errors: list[str] = Field(default_factory=list, description="errors of the job itself (e.g. merging)")
    exit_code: int


class AugmentStarted(Manifest):
    """``<work>/<id>/augment.started.json``: written before a pipeline task's augment stage runs, removed after.

    While it exists the planner counts the stage as interrupted; when its hashes equal the stage's current config
    and input, the rerun resumes the finished trajectories instead of starting over.
    """

    FORMAT = "dynarend.augment_started"
    VERSION = 1
    FILENAME = "augment.started.json"

    config_hash: str = Field(description="sha256 of the augment config the interrupted run used")
    input_hash: str = Field(description="the augment stage's input hash (dynarend_data.dataset.hashes)")
    started_at: str = Field(description="ISO 8601 UTC")


class HashCacheFile(Manifest):
    """``<output>/.pipeline/hashes.json``: each recording's sha256, keyed by path, with the stat signature it had.

    A cache: a missing, old or damaged file only costs a re-hash.
    """

    FORMAT = "dynarend.hash_cache"
    VERSION = 1
    FILENAME = "hashes.json"

    hashes: dict[str, tuple[str, str]] = Field(
        default_factory=dict, description="recording path -> (stat signature of its files, sha256 of its bytes)")
