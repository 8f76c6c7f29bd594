"""The ``dynarend`` command: parse argv once, dispatch to a stage function, map errors to exit codes.

Exit codes: 0 done, 1 an error in the input or the run (``error: ...`` on stderr), 2 wrong usage. Heavy libraries
are imported only inside the command that needs them, so ``dynarend --help`` is instant.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from dynarend_cli import (
    cmd_export,
    cmd_inspect,
    cmd_keyframe,
    cmd_plugins,
    cmd_records,
    cmd_run,
    cmd_train,
    cmd_validate,
    commands,
)

COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {
    "demo": ("synthetic recording -> every stage that exists, and a report of what was made", commands.add_demo,
             commands.run_demo),
    "synth": ("write synthetic recordings with ground truth (ROS1, ROS2, MCAP, RLBench)", commands.add_synth,
              commands.run_synth),
    "ingest": ("recordings (ROS1/ROS2 bags, MCAP, RLBench) -> synchronised, calibrated episodes", commands.add_ingest,
               commands.run_ingest),
    "keyframe": ("find keyframes (PerAct-style) and next-keyframe targets of every episode", cmd_keyframe.add_keyframe,
                 cmd_keyframe.run_keyframe),
    "augment": ("fused point clouds and warped perturbed-pose views with masks, per keyframe", commands.add_augment,
                commands.run_augment),
    "records": ("sharded WebDataset training records (inputs, target views, next-keyframe actions) + index",
                cmd_records.add_records, cmd_records.run_records),
    "validate": ("check a dataset or a records folder: schemas, files, checksums, geometry and time sanity",
                 cmd_validate.add_validate, cmd_validate.run_validate),
    "run": ("a batch job over many recordings (pipelines/*.yaml): resumable, local process pool or Ray",
            cmd_run.add_run, cmd_run.run_run),
    "inspect": ("look at a dataset (summaries, frame grids, timelines, contact sheets, index.html) or a training run",
                cmd_inspect.add_inspect, cmd_inspect.run_inspect),
    "export": ("export fused clouds (PLY), a COLMAP model or a rerun recording", cmd_export.add_export,
               cmd_export.run_export),
    "plugins": ("list the registered novel-view generators, depth estimators, feature teachers, language encoders",
                cmd_plugins.add_plugins, cmd_plugins.run_plugins),
    "train": ("train the DynaRend triplane model on records: pretraining (masked rendering) or action finetuning",
              cmd_train.add_train, cmd_train.run_train),
    "eval": ("rendering metrics on held-out views and action metrics on held-out samples of a training run",
             cmd_train.add_eval, cmd_train.run_eval),
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every command."""
    from dynarend_data import __version__

    parser = argparse.ArgumentParser(
        prog="dynarend",
        description="Robot recordings -> calibrated episodes, keyframes, fused clouds, novel-view targets, records.",
    )
    parser.add_argument("--version", action="version", version=f"dynarend-data {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add, _) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        add(p)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dynarend`` with ``argv`` (default ``sys.argv[1:]``) and return the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    from dynarend_data.errors import DynarendError

    try:
        return COMMANDS[args.command][2](args)
    except DynarendError as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not bad input: say so, keep the traceback behind --debug
        if args.debug:
            raise
        print(f"error: internal error {type(err).__name__}: {err} (rerun with --debug for the traceback, and "
              f"please report it)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
