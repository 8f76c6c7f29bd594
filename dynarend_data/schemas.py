"""Generate the JSON Schemas in ``schemas/`` from the manifest models.

``python -m dynarend_data.schemas --write schemas`` (``make schemas``) regenerates them; a test fails when a
committed schema differs from what the models generate.

It sits above ``formats/`` (which imports no stage) because one schema, the records sample's, is defined with the
sample layout in :mod:`dynarend_data.records.layout`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from dynarend_data.formats import all_manifests
from dynarend_data.formats.base import Manifest


def schema_of(model: type[Manifest]) -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of one manifest, with ``format`` fixed and ``format_version`` bounded."""
    schema = model.model_json_schema(mode="validation")
    props = schema.setdefault("properties", {})
    props["format"] = {"const": model.FORMAT, "description": "format name", "title": "Format"}
    props["format_version"] = {
        "type": "integer",
        "minimum": 1,
        "maximum": model.VERSION,
        "description": f"format version; this version of dynarend-data writes {model.VERSION}",
        "title": "Format Version",
    }
    required = [r for r in schema.get("required", []) if r not in ("format", "format_version")]
    schema["required"] = ["format", "format_version", *required]
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"dynarend-data/{model.FORMAT}/v{model.VERSION}",
        **schema,
    }


def render_all() -> dict[str, str]:
    """File name -> schema text for every manifest."""
    from dynarend_data.records.layout import sample_schema

    out = {
        f"{stem}.schema.json": json.dumps(schema_of(model), indent=2, sort_keys=True) + "\n"
        for stem, model in all_manifests().items()
    }
    out["records_sample.schema.json"] = json.dumps(sample_schema(), indent=2, sort_keys=True) + "\n"
    return out


def main(argv: list[str] | None = None) -> int:
    """Write (``--write DIR``) or check (``--check DIR``) the schemas."""
    parser = argparse.ArgumentParser(description=__doc__)
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--write", type=Path, metavar="DIR")
    group.add_argument("--check", type=Path, metavar="DIR")
    args = parser.parse_args(argv)
    target: Path = args.write or args.check
    stale = []
    for name, text in render_all().items():
        path = target / name
        if args.write:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
        elif not path.exists() or path.read_text(encoding="utf-8") != text:
            stale.append(name)
    if stale:
        print(f"out of date: {', '.join(stale)} (run `make schemas`)")
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
