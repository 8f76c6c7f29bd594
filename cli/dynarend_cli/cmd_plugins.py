"""``dynarend plugins``: list the registered generators, depth estimators, feature teachers, language encoders."""

from __future__ import annotations

import argparse
import json

__all__ = ["add_plugins", "run_plugins"]

_KINDS = ("generator", "depth", "feature", "language")


def add_plugins(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend plugins``."""
    p.add_argument("--kind", choices=_KINDS, default=None, help="list only this kind")
    p.add_argument("--json", action="store_true", help="print a JSON list (kind, name, source, target, group)")


def run_plugins(args: argparse.Namespace) -> int:
    """``dynarend plugins``: one line per plugin with where it comes from (imports no plugin)."""
    from dataclasses import asdict

    from dynarend_data.plugins import GROUPS, KIND_NOUNS, list_plugins

    infos = list_plugins(args.kind)
    if args.json:
        print(json.dumps([asdict(i) for i in infos], indent=2))
        return 0
    for kind in (args.kind,) if args.kind else _KINDS:
        rows = [i for i in infos if i.kind == kind]
        print(f"{KIND_NOUNS[kind]}s (entry-point group {GROUPS[kind]}):")
        width = max(len(i.name) for i in rows)
        for i in rows:
            note = "  (shadowed by the built-in of this name)" if i.shadowed else ""
            print(f"  {i.name:<{width}}  {i.source:<24}  {i.target}{note}")
    return 0
