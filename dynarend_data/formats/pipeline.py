"""``pipelines/<job>.yaml``: a declarative batch job (YAML on disk, validated as this model)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field

from dynarend_data.formats.base import Frozen, Manifest, read_yaml


class ExecutorConfig(Frozen):
    """Where the job's tasks run."""

    kind: Literal["local", "ray"] = "local"
    workers: int = Field(1, ge=1)
    address: str | None = Field(None, description="Ray cluster address, e.g. 'auto'; None starts a local Ray")
    num_gpus_per_generator: float = Field(0.0, ge=0.0)


class PipelineStages(Frozen):
    """Per-stage configuration (keyword arguments of each stage's config model)."""

    ingest: dict[str, Any] = Field(default_factory=dict)
    keyframe: dict[str, Any] = Field(default_factory=dict)
    augment: dict[str, Any] | None = None
    records: dict[str, Any] | None = None


class PipelineJob(Manifest):
    """Sources (paths and globs), topic map, per-stage config, output location and executor."""

    FORMAT = "dynarend.pipeline"
    VERSION = 1

    name: str
    sources: list[str] = Field(min_length=1, description="paths or globs of recordings; kinds are auto-detected")
    topics: dict[str, str] = Field(default_factory=dict, description="role -> topic, e.g. front.rgb -> /cam/image")
    stages: PipelineStages = PipelineStages()
    output: str = Field(description="dataset folder; records go to <output>/records unless set in stages.records")
    executor: ExecutorConfig = ExecutorConfig()

    @classmethod
    def load(cls, path: Path) -> PipelineJob:
        """Read a YAML (or JSON) job file."""
        return cls.from_dict(read_yaml(path, "a pipeline job YAML"), source=str(path))
