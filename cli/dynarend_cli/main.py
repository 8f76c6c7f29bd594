"""The ``dynarend`` command: parse argv once, dispatch to a stage function, map errors to exit codes.

Exit codes: 0 done, 1 an error in the input or the run (``error: ...`` on stderr), 2 wrong usage. Heavy libraries
are imported only inside the command that needs them, so ``dynarend --help`` is instant.

Every failure is one ``error:`` line without a traceback (``--debug`` shows it): a :class:`DynarendError` as its
message says; an ``OSError`` that reached the top (a read-only or full disk, a permission) as the file it names and
what the system said (``read-only file system``, ``no space left on device``); a decode error of a library
(zstd, blosc, UTF-8) as what failed, because a stage that could name the file would have. Only what is none of
these, a bug, says ``internal error``. Long options must be spelled out (``allow_abbrev=False``: ``--trajectorie``
is not ``--trajectories``).
"""

from __future__ import annotations

import argparse
import errno
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from dynarend_cli import (
    cmd_dataset,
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
    "dataset": ("dataset verbs: normalisation stats, filter, episode-level train/held-out split, merge",
                cmd_dataset.add_dataset, cmd_dataset.run_dataset),
    "validate": ("check a dataset or a records folder: schemas, files, checksums, geometry and time sanity",
                 cmd_validate.add_validate, cmd_validate.run_validate),
    "run": ("a batch job over many recordings (pipelines/*.yaml): resumable, local process pool or Ray",
            cmd_run.add_run, cmd_run.run_run),
    "inspect": ("look at a dataset (summaries, frame grids, timelines, contact sheets, index.html) or a training run",
                cmd_inspect.add_inspect, cmd_inspect.run_inspect),
    "export": ("export fused clouds (PLY), a COLMAP model, a rerun recording or a LeRobot dataset",
               cmd_export.add_export, cmd_export.run_export),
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
        allow_abbrev=False,
        description="Robot recordings -> calibrated episodes, keyframes, fused clouds, novel-view targets, records.",
    )
    parser.add_argument("--version", action="version", version=f"dynarend-data {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add, _) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, allow_abbrev=False)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        add(p)
    return parser


#: How an errno reads in an error line (the rest use ``os.strerror``, lower-cased).
_ERRNO_TEXT = {
    errno.EROFS: "read-only file system",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOENT: "no such file or folder",
    errno.EISDIR: "is a folder, expected a file",
    errno.ENOTDIR: "not a folder",
    errno.EEXIST: "already exists",
    errno.ENOTEMPTY: "folder not empty",
    errno.EMFILE: "too many open files",
    errno.EIO: "input/output error",
}
#: Most characters of an error line (the message was cut where it quotes input; this is the last guard).
_MAX_LINE = 2000


def describe_os_error(err: OSError) -> str:
    """``<file>: <what the system said>`` for an OSError (``<file> -> <file2>`` for a rename), one line."""
    what = _ERRNO_TEXT.get(err.errno or -1) or (os.strerror(err.errno) if err.errno else str(err)).lower()
    names = [str(n) for n in (err.filename, err.filename2) if n is not None]
    if err.errno == errno.ENOSPC and not names:
        return f"{what} (while writing; free space and rerun)"
    return f"{' -> '.join(names)}: {what}" if names else f"{what} ({type(err).__name__})"


def _decode_error_names() -> tuple[str, ...]:
    """Class names of the decode errors of the libraries dynarend reads through (imported lazily, matched by name)."""
    return ("ZstdError", "UnicodeDecodeError", "BloscError", "LZ4FrameError", "JSONDecodeError", "ZipError",
            "BadZipFile", "DecompressionBombError", "UnidentifiedImageError")


def _one_line(text: str) -> str:
    text = " ".join(text.split())
    return text if len(text) <= _MAX_LINE else text[: _MAX_LINE - 3] + "..."


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs (temporaries removed, locks released)."""


def _on_sigterm(signum: int, frame: Any) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``dynarend`` with ``argv`` (default ``sys.argv[1:]``) and return the exit code.

    SIGTERM (``kill``, a scheduler's time limit, ``timeout``) unwinds like Ctrl-C: the partial output and the lock
    are removed and the old output is left whole; exit code 143. Before, the process died on the spot and left
    ``.OUT.lock`` and ``.OUT.*.partial`` beside the output.
    """
    import signal
    import threading

    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.command:
        parser.print_help()
        return 2
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _dispatch(args)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _dispatch(args: argparse.Namespace) -> int:
    from dynarend_data.errors import DynarendError

    try:
        return COMMANDS[args.command][2](args)
    except _Terminated:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except DynarendError as err:
        if args.debug:
            raise
        print(f"error: {_one_line(str(err))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except OSError as err:  # a read-only or full disk, a permission: the file and what the system said
        if args.debug:
            raise
        print(f"error: {_one_line(describe_os_error(err))}", file=sys.stderr)
        return 1
    except MemoryError:
        if args.debug:
            raise
        print("error: out of memory (an input declares more than this machine holds; rerun with --debug to see "
              "where)", file=sys.stderr)
        return 1
    except Exception as err:  # a bug, not bad input: say so, keep the traceback behind --debug
        if args.debug:
            raise
        if type(err).__name__ in _decode_error_names():
            print(f"error: {args.command}: an input does not decode: {_one_line(f'{type(err).__name__}: {err}')} "
                  f"(rerun with --debug to see which file)", file=sys.stderr)
            return 1
        print(f"error: internal error {type(err).__name__}: {_one_line(str(err))} (rerun with --debug for the "
              f"traceback, and please report it)", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
