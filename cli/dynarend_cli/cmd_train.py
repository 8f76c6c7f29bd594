"""``dynarend train`` and ``dynarend eval``: arguments and dispatch only (logic: ``dynarend_data.train``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["add_eval", "add_train", "default_job", "run_eval", "run_train"]


def default_job() -> Any:
    """The job ``dynarend train`` runs without ``--config``: ``configs/train_tiny.yaml``'s (tested equal).

    The ``TrainConfig`` defaults are the paper's (batch 32, 60000 steps), far too slow without a GPU cluster.
    """
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.config import LossWeights, TrainConfig

    model = {"coarse_samples": 16, "fine_depth_samples": 8, "fine_uniform_samples": 8}
    return TrainJob(preset="tiny", model=model, train=TrainConfig(
        phase="pretrain", steps=600, batch_size=4, lr=0.002, warmup_steps=20, rays_per_view=64,
        losses=LossWeights(termination=0.01), log_every=25, eval_every=100, eval_samples=8, checkpoint_every=100,
        device="auto"))


def add_train(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend train``."""
    p.add_argument("records", type=Path, metavar="RECORDS", help="records folder (dynarend records)")
    p.add_argument("--config", type=Path, default=None, metavar="CONFIG.yaml",
                   help="training config (configs/train_tiny.yaml, configs/train_paper.yaml); default: "
                   "configs/train_tiny.yaml's settings")
    p.add_argument("--out", type=Path, required=True, metavar="RUN", help="run folder (checkpoints, metrics)")
    p.add_argument("--steps", type=int, default=None, metavar="N", help="override train.steps")
    p.add_argument("--phase", choices=("pretrain", "finetune"), default=None, help="override train.phase")
    p.add_argument("--init", type=Path, default=None, metavar="CKPT",
                   help="start from this checkpoint or run (train.init_from; finetune from a pretraining run)")
    p.add_argument("--resume", action="store_true", help="continue the newest checkpoint in RUN exactly")
    p.add_argument("--overwrite", action="store_true", help="start afresh in a RUN that has checkpoints")
    p.add_argument("--no-verify", dest="verify", action="store_false",
                   help="do not check the shards' sha256 against index.json before training (default: check)")


def run_train(args: argparse.Namespace) -> int:
    """``dynarend train``: load the config, train, print the final metrics."""
    from pydantic import ValidationError

    from dynarend_data.errors import ConfigError
    from dynarend_data.formats.base import describe_validation_error
    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.loop import train

    if args.config is not None and args.config.is_file() and not args.config.read_bytes().strip():
        raise ConfigError(f"{args.config}: empty (expected a dynarend.train config such as configs/train_tiny.yaml)")
    job = TrainJob.load(args.config) if args.config is not None else default_job()
    upd = {k: v for k, v in (("phase", args.phase), ("init_from", str(args.init) if args.init else None)) if v}
    if upd:
        try:
            job = job.model_copy(update={"train": type(job.train)(**{**job.train.model_dump(), **upd})})
        except ValidationError as err:
            raise ConfigError(f"train options: {describe_validation_error(err)}") from err
    if args.steps is not None and args.steps < 1:
        raise ConfigError(f"--steps: expected a positive step count, found {args.steps}")
    report = train(job, args.records, args.out, steps=args.steps, resume=args.resume, overwrite=args.overwrite,
                   verify=args.verify)
    print(f"run: {report.run} ({report.steps} steps, {report.seconds:.1f} s)")
    if report.eval:
        print("eval: " + json.dumps({k: round(v, 4) for k, v in report.eval.items()}))
    return 0


def add_eval(p: argparse.ArgumentParser) -> None:
    """Arguments of ``dynarend eval``."""
    p.add_argument("run", type=Path, metavar="RUN", help="run folder or checkpoint folder")
    p.add_argument("--records", type=Path, required=True, metavar="RECORDS",
                   help="records to evaluate on (the run's own records: only its held-out samples)")
    p.add_argument("--max-samples", type=int, default=None, metavar="N", help="evaluate at most N samples")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")


def run_eval(args: argparse.Namespace) -> int:
    """``dynarend eval``: rendering and action metrics of a run on records."""
    from dynarend_data.train.run import evaluate_run

    metrics = evaluate_run(args.run, args.records, max_samples=args.max_samples)
    if args.json:
        print(json.dumps(metrics, indent=2, sort_keys=True))
    else:
        for k, v in metrics.items():
            print(f"{k}: {v:.4f}" if isinstance(v, float) else f"{k}: {v}")
    return 0
