"""``dynarend keyframe DATASET``: arguments and dispatch only (the logic is in ``dynarend_data.keyframes``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

__all__ = ["add_keyframe", "run_keyframe"]


def add_keyframe(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend keyframe``; defaults (None) leave the config's defaults, PerAct's values, in place."""
    p.add_argument("dataset", type=Path, metavar="DATASET", help="dataset folder written by dynarend ingest")
    p.add_argument("--rule", choices=("dwell", "peract"), default=None,
                   help="dwell (default): one stop per stationary interval, for real recordings at 30-100 Hz; "
                        "peract: PerAct's reference rule (re-triggers every stop-buffer+1 frames while at rest)")
    p.add_argument("--mode", choices=("heuristic", "markers", "merge"), default=None,
                   help="heuristic (default), markers (manual markers + last frame) or merge (both)")
    p.add_argument("--criterion", choices=("joint", "ee"), default=None,
                   help="joint (default): every |joint velocity| within the threshold; ee: end-effector speed")
    p.add_argument("--velocity-threshold", type=float, default=None, metavar="V",
                   help="joint-velocity threshold in rad/s (default 0.1, PerAct's)")
    p.add_argument("--ee-speed-threshold", type=float, default=None, metavar="V",
                   help="end-effector speed threshold in m/s for --criterion ee (default 0.02)")
    p.add_argument("--stop-buffer", type=int, default=None, metavar="N",
                   help="frames after a stop without a new stop (default 4, PerAct's)")
    p.add_argument("--filter-window", type=int, default=None, metavar="N",
                   help="centred moving average of the velocities over N frames, odd (default off)")
    p.add_argument("--min-dwell", type=float, default=None, metavar="S",
                   help="a stationary interval must last S seconds to count as a stop (default off)")
    p.add_argument("--plots", type=Path, default=None, metavar="DIR",
                   help="draw each episode's keyframe timeline as DIR/<episode>.png")
    p.add_argument("--overwrite", action="store_true", help="replace existing keyframes")


def run_keyframe(args: argparse.Namespace) -> int:
    """``dynarend keyframe``: build the config from the flags, run the stage, print the summary and warnings."""
    from pydantic import ValidationError

    from dynarend_data.errors import ConfigError
    from dynarend_data.formats.base import describe_validation_error
    from dynarend_data.keyframes.heuristics import KeyframeConfig
    from dynarend_data.keyframes.stage import run_keyframes

    flags = {
        "rule": args.rule, "mode": args.mode, "criterion": args.criterion,
        "velocity_threshold": args.velocity_threshold, "ee_speed_threshold": args.ee_speed_threshold,
        "stop_buffer": args.stop_buffer, "filter_window": args.filter_window, "min_dwell_s": args.min_dwell,
    }
    values: dict[str, Any] = {k: v for k, v in flags.items() if v is not None}
    try:
        cfg = KeyframeConfig(**values)
    except ValidationError as err:
        raise ConfigError(f"keyframe options: {describe_validation_error(err)}") from err
    report = run_keyframes(cfg, args.dataset, overwrite=args.overwrite, plots=args.plots,
                           log=lambda m: print(m, file=sys.stderr))
    for line in report.summary_lines():
        print(line)
    if report.warnings:
        print(f"{len(report.warnings)} warning(s), see above")
    print(f"keyframes: {args.dataset}/episodes/<id>/keyframes.json ({cfg.method})")
    return 0
