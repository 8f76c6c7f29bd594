"""Layering (issue 18): ``geometry/`` and ``formats/`` sit below the stages.

Both are read by every stage, so neither may import one (that would make a circle or let a stage's change break
another), and geometry raises only its own errors (``GeometryError``, or ``ConfigError`` for a bad setting): the
stage that calls it wraps them once at its boundary.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dynarend_data"
STAGES = ("augment", "ingest", "keyframes", "records", "train", "validate", "export", "pipeline", "inspection")
#: Imports still to invert, each with who moves it; the test fails when one is gone (so the list only shrinks).
#: (empty: the schema generator, which needs the records sample layout, moved up to dynarend_data/schemas.py)
KNOWN: set[tuple[str, str]] = set()
STAGE_ERRORS = {"IngestError", "KeyframeError", "AugmentError", "RecordsError", "ValidationError", "TrainError",
                "PipelineError", "ExportError"}


def _modules(layer: str) -> list[Path]:
    files = sorted((PACKAGE / layer).rglob("*.py"))
    assert files, f"no modules under {PACKAGE / layer}"
    return files


def _imported(tree: ast.AST) -> list[tuple[int, str]]:
    """Every absolute module an ``import`` or ``from ... import`` names (also inside functions), with its line."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "__import__"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            out.append((node.lineno, node.args[0].value))
    return out


@pytest.mark.parametrize("layer", ["geometry", "formats"])
def test_layer_imports_no_stage(layer):
    bad, known = [], set()
    for path in _modules(layer):
        rel = path.relative_to(PACKAGE.parent).as_posix()
        for line, module in _imported(ast.parse(path.read_text(encoding="utf-8"))):
            parts = module.split(".")
            if parts[0] == "dynarend_data" and len(parts) > 1 and parts[1] in STAGES:
                if (rel, module) in KNOWN:
                    known.add((rel, module))
                else:
                    bad.append(f"{rel}:{line} imports {module}")
    assert bad == []
    assert known == {k for k in KNOWN if k[0].startswith(f"dynarend_data/{layer}/")}, "a KNOWN import is gone: drop it"


def test_geometry_raises_no_stage_error():
    bad = []
    for path in _modules("geometry"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module == "dynarend_data.errors":
                names = [(node.lineno, a.name) for a in node.names]
            elif isinstance(node, ast.Name):
                names = [(node.lineno, node.id)]
            bad += [f"{path.relative_to(PACKAGE.parent)}:{line} uses {name}" for line, name in names
                    if name in STAGE_ERRORS]
    assert bad == []
