"""Import rules of dynarend_data's packages (docs/design.md, "Packages and what they may import").

Parsed with ast, nothing imported: (1) outside ``ingest/`` the dataset is read through ``dynarend_data.dataset``:
only the modules allow-listed below import ``dynarend_data.ingest``, each for a reason; (2) the module-level imports
between dynarend_data's packages have no cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "dynarend_data"

#: module (relative to dynarend_data/) -> why it may import dynarend_data.ingest
INGEST_ALLOWED = {
    "__init__.py": "exports the writer API (EpisodeWriter, CameraSpec, RobotSpec)",
    "demo.py": "runs ingest on the synthetic recording",
    "pipeline/job.py": "plans ingest: IngestConfig, TopicMap, the recordings it finds",
    "pipeline/task.py": "the pipeline's ingest task runs run_ingest",
}


#: package edges (module level) that close a cycle today, each a known debt: remove the entry when it is fixed
KNOWN_CYCLE_EDGES: dict[tuple[str, str], str] = {}


def _modules() -> dict[str, ast.Module]:
    return {str(p.relative_to(PKG)): ast.parse(p.read_text(), str(p)) for p in sorted(PKG.rglob("*.py"))}


def _imports(tree: ast.AST, module_level: bool) -> set[str]:
    """Names of the dynarend_data modules a file imports (all, or only those run when it is imported)."""
    out: set[str] = set()
    nodes = ast.walk(tree) if not module_level else _top_level(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("dynarend_data")}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("dynarend_data"):
            out.add(str(node.module))
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def _top_level(tree: ast.AST) -> list[ast.AST]:
    """Statements run at import: the module body, into if/try blocks but not ``if TYPE_CHECKING`` nor functions."""
    out: list[ast.AST] = []
    todo = list(getattr(tree, "body", []))
    while todo:
        node = todo.pop()
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            todo += node.orelse
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            for field in ("body", "orelse", "finalbody", "handlers"):
                todo += getattr(node, field, [])
        elif isinstance(node, ast.ExceptHandler):
            todo += node.body
        elif not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.append(node)
    return out


def _package(name: str) -> str | None:
    parts = name.split(".")
    if len(parts) < 2 or parts[0] != "dynarend_data":
        return None
    return parts[1] if (PKG / parts[1]).is_dir() else None


def test_only_allow_listed_modules_import_ingest() -> None:
    importers = {rel for rel, tree in _modules().items() if not rel.startswith("ingest/")
                 and any(n == "dynarend_data.ingest" or n.startswith("dynarend_data.ingest.")
                         for n in _imports(tree, module_level=False))}
    assert sorted(importers - set(INGEST_ALLOWED)) == []  # read the dataset through dynarend_data.dataset instead
    assert sorted(set(INGEST_ALLOWED) - importers) == []  # an allow-list entry no longer needed: remove it
    assert len(importers) == 4


def test_no_import_cycle_between_packages_at_module_level() -> None:
    graph: dict[str, set[str]] = {}
    for rel, tree in _modules().items():
        src = rel.split("/")[0] if "/" in rel else None
        if src is None:
            continue
        for name in _imports(tree, module_level=True):
            dst = _package(name)
            if dst is not None and dst != src and (src, dst) not in KNOWN_CYCLE_EDGES:
                graph.setdefault(src, set()).add(dst)
    cycles: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        for nxt in sorted(graph.get(node, ())):
            if nxt in path:
                cycles.append([*path[path.index(nxt):], nxt])
            elif len(path) < 12:
                visit(nxt, [*path, nxt])

    for start in sorted(graph):
        visit(start, [start])
    assert cycles == []
    assert graph["dataset"] == {"formats"}  # the dataset layer does not depend on its writer
    assert len(graph) >= 10  # the walk saw the packages
