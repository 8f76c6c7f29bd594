"""A check for the C extensions' tests: the module imports and, in a source checkout, is not older than its source."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType


def assert_built_and_fresh(module: ModuleType, source: Path) -> None:
    """Fail when ``module`` (an imported extension) was built before ``source`` last changed (an editable install).

    Outside a source checkout (a wheel) only the import, which the caller did, is checked.
    """
    assert module.VERSION == 1
    if (source.parents[2] / ".git").exists():
        assert Path(str(module.__file__)).stat().st_mtime >= source.stat().st_mtime, (
            f"{module.__file__} is older than {source}: rebuild it with `.venv/bin/pip install -e . --no-deps`"
        )
