"""Helpers of the validate tests: break a copy of a dataset or records folder, run the CLI."""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import tarfile
from pathlib import Path


def episode_dir(dataset: Path) -> Path:
    """The dataset's only episode folder."""
    return next(p for p in (dataset / "episodes").iterdir() if not p.name.startswith("."))


def edit_json(path: Path, edit) -> None:  # type: ignore[no-untyped-def]
    """Rewrite a JSON file through ``edit(data)`` (which changes it in place)."""
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data, indent=2))


def cli(*argv: str) -> int:
    """Run ``dynarend validate`` through its own parser (as the lead will register it)."""
    from dynarend_cli.cmd_validate import add_validate, run_validate

    parser = argparse.ArgumentParser(prog="dynarend validate")
    add_validate(parser)
    return run_validate(parser.parse_args(list(argv)))


def rewrite_shard(records: Path, name: str, edit) -> None:  # type: ignore[no-untyped-def]
    """Rewrite shard ``name`` with ``edit(members) -> members`` (a list of (name, bytes)) and fix its index entry,
    so that only the sample-level problems the edit introduces remain."""
    path = records / name
    with tarfile.open(path) as tar:
        members = [(m.name, tar.extractfile(m).read()) for m in tar.getmembers() if m.isfile()]  # type: ignore[union-attr]
    members = edit(members)
    tmp = path.with_suffix(".new")
    with tarfile.open(tmp, "w", format=tarfile.USTAR_FORMAT) as tar:
        for mname, data in members:
            info = tarfile.TarInfo(mname)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    tmp.replace(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()

    def fix(index: dict) -> None:
        for s in index["shards"]:
            if s["name"] == name:
                s["sha256"], s["bytes"] = digest, path.stat().st_size

    edit_json(records / "index.json", fix)


def tree_digest(root: Path) -> dict[str, tuple[str, int]]:
    """Relative path -> (sha256, mtime_ns) of every file under ``root`` (folders included by their mtime)."""
    out: dict[str, tuple[str, int]] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_file():
            out[rel] = (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
        else:
            out[rel] = ("dir", p.stat().st_mtime_ns)
    return out
