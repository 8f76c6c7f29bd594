"""``dynarend records DATASET --out RECORDS``: arguments and dispatch only (logic: ``dynarend_data.records``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_records", "run_records"]


def _size(text: str) -> int:
    from dynarend_data.records.config import parse_size

    try:
        return parse_size(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _frames(text: str) -> str:
    from dynarend_data.records.config import parse_frames

    try:
        kind, k = parse_frames(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return f"every:{k}" if kind == "every" else kind


def _names(text: str) -> tuple[str, ...]:
    names = tuple(x.strip() for x in text.split(",") if x.strip())
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated camera names, found {text!r}")
    return names


def _human(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if abs(n) < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1000
    return f"{n:.2f} TB"  # pragma: no cover


def add_records(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend records``; flags left out keep the config's defaults."""
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder (ingested, with keyframes)")
    p.add_argument("--out", type=Path, required=True, metavar="RECORDS", help="records folder to write")
    p.add_argument("--shard-size", type=_size, default=None, metavar="SIZE",
                   help="largest shard, e.g. 256MB (default), 1GiB or a byte count")
    p.add_argument("--frames", type=_frames, default=None, metavar="all|keyframes|every:K",
                   help="frames that become samples (default all)")
    p.add_argument("--input", choices=("points", "views"), default=None,
                   help="model input per sample: fused points (default) or the RGB-D views")
    p.add_argument("--resolution", type=int, default=None, metavar="PX",
                   help="side of the square target views: short edge resized, centre crop (default 256)")
    p.add_argument("--generated-views", type=int, default=None, metavar="N",
                   help="augment views of the next keyframe per sample (default 4)")
    p.add_argument("--max-points", type=int, default=None, metavar="N", help="cap on input points (default 16384)")
    p.add_argument("--cameras", type=_names, default=None, metavar="A,B",
                   help="target cameras (default all)")
    p.add_argument("--depth", choices=("uint16", "float16"), default=None, dest="depth_encoding",
                   help="depth encoding: uint16 millimetres (default) or float16 metres")
    p.add_argument("--rgb-codec", choices=("png", "jpeg", "npy"), default=None,
                   help="RGB members: lossless PNG (default), JPEG at --quality, or raw .npy")
    p.add_argument("--quality", type=int, default=None, metavar="Q", help="JPEG quality 1-100 (default 95)")
    p.add_argument("--depth-codec", choices=("png", "npy"), default=None,
                   help="depth and mask members: 16-bit / 8-bit PNG (default for uint16 depth) or raw .npy")
    p.add_argument("--workspace", default=None, metavar="auto|peract|x0,y0,z0,x1,y1,z1",
                   help="crop box of the input points and the model's voxel grid (base frame, metres; default: the "
                        "box augment wrote into dataset.json, else auto)")
    p.add_argument("--seed", type=int, default=None, help="seed of the generated-view and point choices (default 0)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="threads building samples (default 2; the output does not depend on it)")
    p.add_argument("--overwrite", action="store_true", help="rebuild complete records in RECORDS")


def run_records(args: argparse.Namespace) -> int:
    """``dynarend records``: build the config from the flags, write the records, print their size."""
    from pydantic import ValidationError

    from dynarend_data.errors import ConfigError
    from dynarend_data.formats.base import describe_validation_error
    from dynarend_data.records.build import build_records
    from dynarend_data.records.config import RecordsConfig

    flags = {
        "shard_size": args.shard_size, "frames": args.frames, "input": args.input, "resolution": args.resolution,
        "generated_views": args.generated_views, "max_points": args.max_points, "cameras": args.cameras,
        "depth_encoding": args.depth_encoding, "seed": args.seed, "rgb_codec": args.rgb_codec,
        "quality": args.quality, "depth_codec": args.depth_codec,
    }
    values: dict[str, Any] = {k: v for k, v in flags.items() if v is not None}
    if args.workspace is not None:
        from dynarend_cli.commands import workspace_option

        values["workspace"] = workspace_option(args.workspace, "--workspace")
    try:
        cfg = RecordsConfig(**values)
    except ValidationError as err:
        raise ConfigError(f"records options: {describe_validation_error(err)}") from err
    report = build_records(cfg, args.dataset, args.out, overwrite=args.overwrite, workers=args.workers)
    for line in report.skipped:
        print(f"warning: skipped {line}", file=sys.stderr)
    for line in report.notes:
        print(f"note: {line}", file=sys.stderr)
    resumed = f" ({report.resumed_shards} kept from an interrupted build)" if report.resumed_shards else ""
    print(f"samples: {report.samples}")
    print(f"shards: {report.shards}{resumed}, {_human(report.total_bytes)}")
    print(f"bytes per sample: {report.bytes_per_sample:,.0f} ({_human(report.bytes_per_sample)})")
    if report.skipped:
        print(f"skipped frames: {len(report.skipped)} (see warnings above)")
    print(f"records: {report.out} (index.json, {report.seconds:.1f} s)")
    return 0
