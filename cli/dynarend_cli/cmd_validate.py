"""``dynarend validate PATH``: arguments and dispatch only (the checks are in ``dynarend_data.validate``)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_validate", "run_validate"]


def add_validate(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend validate``."""
    p.add_argument("path", type=Path, metavar="PATH",
                   help="a dataset folder (with dataset.json) or a records folder (with index.json)")
    p.add_argument("--json", action="store_true", help="print the report as JSON (for machines)")
    p.add_argument("--plots", type=Path, default=None, metavar="DIR",
                   help="write report.json, report.txt and histograms (keyframes per episode, mask coverage) to DIR")
    p.add_argument("--max-samples", type=int, default=None, metavar="N",
                   help="records: decode at most N samples per shard (hashes and counts always cover every shard)")
    p.add_argument("--quiet", action="store_true", help="list errors and warnings only, not the info figures")


def run_validate(args: argparse.Namespace) -> int:
    """``dynarend validate``: run the checks, print the report; exit 0 when sound (no error), 1 when not."""
    from pydantic import ValidationError

    from dynarend_data.errors import ConfigError
    from dynarend_data.formats.base import describe_validation_error
    from dynarend_data.validate.config import ValidateConfig
    from dynarend_data.validate.run import validate

    try:
        cfg = ValidateConfig(max_samples_per_shard=getattr(args, "max_samples", None))
    except ValidationError as err:
        raise ConfigError(f"validate options: {describe_validation_error(err)}") from err
    report = validate(args.path, plots=args.plots, config=cfg)
    if args.json:
        print(report.to_json(), end="")
    else:
        print(report.to_text(infos=not getattr(args, "quiet", False)), end="")
    return 0 if report.ok else 1
