"""``dynarend run PIPELINE.yaml``: arguments and dispatch only (logic: ``dynarend_data.pipeline``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dynarend_cli.commands import positive_int

__all__ = ["add_run", "run_run"]

STAGES = ("ingest", "keyframe", "augment", "records")


def add_run(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend run``; flags left out keep the job file's values."""
    p.add_argument("job", type=Path, metavar="PIPELINE.yaml",
                   help="the job file (see pipelines/ and docs/pipelines.md)")
    p.add_argument("--executor", choices=("local", "ray"), default=None,
                   help="local process pool (default) or Ray (needs the 'ray' extra)")
    p.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="worker processes (local) or CPUs of a local Ray (default: the job's, else all cores)")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster to connect to, e.g. auto (default: the job's, else start a local Ray)")
    p.add_argument("--force", action="append", choices=STAGES, default=[], metavar="STAGE",
                   help="run STAGE again for every recording (and the stages after it); repeatable")
    p.add_argument("--dry-run", action="store_true", help="print the plan (what is done, what would run) and stop")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder instead of the job's")
    p.add_argument("--report", type=Path, default=None, metavar="FILE",
                   help="also write the JSON report here (it is always written to <output>/report.json)")
    p.add_argument("--json", action="store_true", help="print the JSON report instead of the table")


def run_run(args: argparse.Namespace) -> int:
    """``dynarend run``: load the job, plan, run, merge; print the table; exit 1 when a recording failed."""
    from dynarend_data.pipeline import RunOptions, load_job, report_text, run_job

    job = load_job(args.job, output=args.out)
    options = RunOptions(executor=args.executor, workers=args.workers, address=args.address,
                         force=tuple(dict.fromkeys(args.force)), dry_run=args.dry_run, report=args.report)
    result = run_job(job, options, log=lambda line: print(line, file=sys.stderr))
    if args.dry_run:
        for note in result.notes:
            print(note)
        if result.plan is not None:
            print(result.plan.to_text())
        return 0
    report = result.report
    assert report is not None
    print(report.to_json() if args.json else report_text(report), end="" if args.json else "\n")
    failed = [r for r in report.recordings if r.status == "failed"]
    for r in failed:
        msg = (r.error or "").splitlines()[0]
        where = r.id if r.source in msg else f"{r.id} ({r.source})"  # stage errors name the file already
        print(f"error: {where}: {msg}", file=sys.stderr)
    for e in report.errors:
        print(f"error: {e}", file=sys.stderr)
    if failed:
        print(f"error: {len(failed)} of {len(report.recordings)} recording(s) failed (report: "
              f"{job.output / 'report.json'})", file=sys.stderr)
    return result.exit_code
