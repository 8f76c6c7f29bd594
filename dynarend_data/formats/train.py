"""``CONFIG.yaml`` of ``dynarend train``: a model preset with field overrides and the trainer's config.

```yaml
format: dynarend.train          # optional in a hand-written file
format_version: 1               # optional
preset: tiny                    # paper | tiny
model: {mask_ratio: 0.5}        # ModelConfig fields (dynarend_data/model/config.py) over the preset
train: {phase: pretrain, steps: 300, batch_size: 8}
```
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field

from dynarend_data.formats.base import Manifest, read_yaml
from dynarend_data.train.config import TrainConfig

__all__ = ["TrainJob"]


class TrainJob(Manifest):
    """A training run's configuration: model preset and overrides, trainer settings."""

    FORMAT = "dynarend.train"
    VERSION = 1
    FILENAME = "config.json"

    preset: str = Field("tiny", description="model preset: 'paper' or 'tiny'")
    model: dict[str, Any] = Field(default_factory=dict,
                                  description="ModelConfig fields overriding the preset (see docs/trainer.md)")
    train: TrainConfig = TrainConfig()

    @classmethod
    def load(cls, path: Path) -> TrainJob:
        """Read a YAML (or JSON) config; ``format`` and ``format_version`` may be left out of a hand-written one."""
        data = read_yaml(path, "a training config YAML")
        if data is None:
            data = {}
        if isinstance(data, dict):
            data = {"format": cls.FORMAT, "format_version": cls.VERSION, **data}
        job = cls.from_dict(data, source=str(path))
        job.model_cfg(source=str(path))
        return job

    def model_cfg(self, *, source: str = "config") -> Any:
        """The resolved :class:`~dynarend_data.model.config.ModelConfig` (ConfigError naming ``model.<field>``)."""
        from dynarend_data.errors import ConfigError, FormatError
        from dynarend_data.model.config import model_config

        try:
            return model_config(self.preset, **self.model)
        except ConfigError as err:
            msg = str(err).replace("field '", "field 'model.")
            raise FormatError(f"{source}: {msg}") from err
        except TypeError as err:  # pragma: no cover - non-string keys
            raise FormatError(f"{source}: field 'model': {err}") from err
