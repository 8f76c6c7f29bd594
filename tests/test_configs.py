"""Every user-facing config (issue 18): one base class (frozen, unknown keys refused) and every field documented.

A field is documented by its ``Field(description=...)`` (what ``--help`` and the JSON Schemas show) or by an
entry in the class docstring's ``Attributes:`` section (torchtitan's per-field style).
"""

from __future__ import annotations

import importlib
import re

import pytest
from pydantic import ValidationError

from dynarend_data.formats.base import Frozen

CONFIGS = [
    "dynarend_data.synthetic.config:RealismConfig",
    "dynarend_data.synthetic.config:SynthConfig",
    "dynarend_data.ingest.run:IngestConfig",
    "dynarend_data.keyframes.heuristics:KeyframeConfig",
    "dynarend_data.augment.stage:AugmentConfig",
    "dynarend_data.geometry.pointcloud:Workspace",
    "dynarend_data.records.config:RecordsConfig",
    "dynarend_data.validate.config:ValidateConfig",
    "dynarend_data.model.config:ModelConfig",
    "dynarend_data.formats.train:LossWeights",
    "dynarend_data.formats.train:TrainConfig",
    "dynarend_data.formats.pipeline:ExecutorConfig",
]


def _load(spec: str) -> type[Frozen]:
    module, name = spec.split(":")
    return getattr(importlib.import_module(module), name)  # type: ignore[no-any-return]


@pytest.mark.parametrize("spec", CONFIGS)
def test_config_is_frozen_and_strict(spec: str) -> None:
    cls = _load(spec)
    assert issubclass(cls, Frozen)
    assert cls.model_config.get("frozen") is True and cls.model_config.get("extra") == "forbid"
    with pytest.raises(ValidationError, match="not_a_field"):
        cls.model_validate({"not_a_field": 1})


@pytest.mark.parametrize("spec", CONFIGS)
def test_every_field_is_documented(spec: str) -> None:
    cls = _load(spec)
    doc = cls.__doc__ or ""
    undocumented = [f for f, info in cls.model_fields.items()
                    if not info.description and not re.search(rf"^\s+{re.escape(f)}( \(|:)", doc, re.M)]
    assert undocumented == []
    assert len(cls.model_fields) >= 4
