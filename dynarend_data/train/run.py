"""Whole-run helpers: evaluation, inspection and the demo's short run.

``evaluate_run`` (``dynarend eval``), ``inspect_run`` (``dynarend inspect RUN``) and ``demo_train`` (the demo's
short tiny-preset run).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any, cast

import numpy as np

from dynarend_data.errors import TrainError
from dynarend_data.progress import note, track

__all__ = ["DEMO_CHECKPOINT", "demo_train", "evaluate_checkpoint", "evaluate_run", "inspect_run", "load_run_model"]


def load_run_model(run: Path, device: str = "cpu") -> tuple[Any, Any, Any, dict[str, Any], Path]:
    """``(model, language, job, state, checkpoint)`` of the newest checkpoint of ``run`` (or a checkpoint folder)."""
    import torch

    from dynarend_data.formats.train import TrainJob
    from dynarend_data.model.config import ModelConfig
    from dynarend_data.model.dynarend import DynaRend
    from dynarend_data.train.checkpoint import find_checkpoint, load_model_weights, read_state
    from dynarend_data.train.loop import Language

    ck = find_checkpoint(Path(run))
    state = read_state(ck)
    try:
        job = TrainJob.from_dict(state["job"], source=str(ck / "state.json"))
        # a run saved before the ``proprio`` field existed has no proprioceptive input
        cfg = ModelConfig(**{"proprio": "none", **state["model_config"]})
    except (KeyError, TypeError, ValueError) as err:
        raise TrainError(f"{ck / 'state.json'}: field 'job' / 'model_config': not a usable config: {err}") from err
    dev = torch.device(device)
    lang = Language(cfg, dev)
    model = DynaRend(cfg, language_dim=int(state.get("language_dim", lang.dim))).to(dev)
    load_model_weights(ck, model)
    model.eval()
    return model, lang, job, state, ck


def _positions(run: Path, records: Path, ds: Any, holdout_every: int, max_samples: int | None) -> np.ndarray:
    from dynarend_data.train.loop import read_run_info, split_samples

    info = read_run_info(Path(run))
    same = info.get("records") == str(Path(records).resolve())
    held_out = same and (holdout_every or ds.index.split is not None)  # a run trained on every sample: all
    pos = split_samples(ds.index, holdout_every)[1] if held_out else np.arange(ds.total_samples)
    return pos[:max_samples] if max_samples else pos


def _training_positions(run: Path, records: Path, ds: Any, holdout_every: int) -> np.ndarray | None:
    """The run's training samples when ``records`` are its own records with samples held out, else ``None``."""
    from dynarend_data.train.loop import read_run_info, split_samples

    if read_run_info(Path(run)).get("records") != str(Path(records).resolve()):
        return None
    train_pos, held_pos, _ = split_samples(ds.index, holdout_every)
    return train_pos if len(held_pos) else None


def evaluate_run(run: Path, records: Path, *, max_samples: int | None = None, device: str = "cpu",
                 keep_images: int = 0) -> dict[str, float]:
    """Rendering and action metrics of ``run``'s newest checkpoint on ``records``.

    Only the held-out samples are used when ``records`` are the run's own training records.
    """
    return _evaluate(run, records, max_samples=max_samples, device=device, keep_images=keep_images)[0]


class _Tracked:
    """A records dataset whose ``iter_positions`` draws a progress bar (:func:`~dynarend_data.progress.track`)."""

    def __init__(self, ds: Any, description: str) -> None:
        self._ds, self._description = ds, description

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ds, name)

    def iter_positions(self, positions: Any) -> Any:
        return track(self._ds.iter_positions(positions), self._description, total=len(positions))


def _evaluate(run: Path, records: Path, *, max_samples: int | None, device: str, keep_images: int) -> Any:
    import torch

    from dynarend_data.train.eval import evaluate
    from dynarend_data.train.loop import _prep, open_records

    note(f"loading the model of {run}")
    model, lang, job, _state, _ck = load_run_model(run, device)
    note(f"opening records {records} and verifying the shard checksums")
    ds = open_records(Path(records))
    if model.cfg.proprio == "gripper" and "state.gripper_open" not in next(iter(ds.iter_positions(np.arange(1)))):
        raise TrainError(f"{records}: samples lack 'state.gripper_open' (the run's model takes the current gripper "
                         f"state: model.proprio = 'gripper')")
    pos = _positions(run, records, ds, job.train.holdout_every, max_samples)
    if len(pos) == 0:
        raise TrainError(f"{records}: no samples to evaluate")
    base = _training_positions(run, records, ds, job.train.holdout_every)  # for the action baselines
    res = evaluate(model, cast(Any, _Tracked(ds, "evaluating")), pos, _prep(job, model.cfg, False), lang,
                   torch.device(device), keep_images=keep_images, baseline_positions=base)
    return res.metrics, res.images


def inspect_run(run_dir: Path, out_dir: Path, *, views: int = 4) -> list[Path]:
    """Plot a run's curves and render held-out views next to their targets; return the PNGs written.

    ``curves.png``: every logged training term and the evaluation metrics against the step. ``views.png`` (when the
    run's records are still where they were): per held-out view, target RGB, rendered RGB, target depth, rendered
    depth, the pixels scored.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dynarend_data.viz import colorize_depth, grid, label, save_png

    run_dir, out_dir = Path(run_dir), Path(out_dir)
    from dynarend_data.train.loop import read_metrics, read_run_info

    rows = read_metrics(run_dir / "metrics.jsonl")
    info = read_run_info(run_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    train_rows = [r for r in rows if r.get("split") == "train"]
    eval_rows = [r for r in rows if r.get("split") == "eval"]
    keys = sorted({k for r in train_rows for k, v in r.items() if isinstance(v, (int, float))} -
                  {"step", "epoch", "samples_per_s"})
    ekeys = sorted({k for r in eval_rows for k, v in r.items() if isinstance(v, (int, float))} - {"step", "samples"})
    n = len(keys) + len(ekeys)
    if n:
        note(f"plotting {n} curve(s)")
        cols = 4
        nrows = -(-n // cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.6 * nrows), squeeze=False)
        for ax, (k, src) in zip(axes.flat, [(k, train_rows) for k in keys] + [(k, eval_rows) for k in ekeys]):
            pts = [(r["step"], r[k]) for r in src if isinstance(r.get(k), (int, float))]
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o" if src is eval_rows else None, ms=3)
            ax.set_title(f"{'eval ' if src is eval_rows else ''}{k}", fontsize=9)
            ax.tick_params(labelsize=7)
        for ax in list(axes.flat)[n:]:
            ax.axis("off")
        fig.tight_layout()
        p = out_dir / "curves.png"
        fig.savefig(p, dpi=80)
        plt.close(fig)
        written.append(p)
    records = Path(info.get("records", ""))
    if views and info.get("records") and (records / "index.json").is_file():
        note(f"rendering {views} held-out view(s) with the run's newest checkpoint")
        _, images = _evaluate(run_dir, records, max_samples=max(1, -(-views // 2)), device="cpu", keep_images=views)
        grid_rows = []
        for im in images:
            near, far = float(im.target_depth[im.valid].min()) if im.valid.any() else 0.0, \
                float(im.target_depth[im.valid].max()) if im.valid.any() else 1.0
            u8 = [(np.clip(x, 0, 1) * 255).astype(np.uint8) for x in (im.target_rgb, im.rgb)]
            scale = max(1, 128 // im.rgb.shape[0])
            cells = [label(u8[0], f"{im.key} {im.which} target"), label(u8[1], "rendered"),
                     label(colorize_depth(im.target_depth, near, far), "target depth"),
                     label(colorize_depth(im.depth, near, far), "rendered depth"),
                     label(np.repeat(im.valid[..., None] * 255, 3, axis=2).astype(np.uint8), "scored")]
            grid_rows.append([np.kron(c, np.ones((scale, scale, 1), np.uint8)) if c.shape[0] < 128 else c
                              for c in cells])
        if grid_rows:
            p = out_dir / "views.png"
            save_png(p, grid(grid_rows))
            written.append(p)
    return written


#: The shipped ``tiny`` checkpoint the demo starts from (package data; built by ``scripts/build_demo_checkpoint.py``
#: from synthetic episodes of the demo's kind, seeds 1..6: the demo's own episode, seed 0, is not among them).
DEMO_CHECKPOINT = Path(__file__).resolve().parent.parent / "assets" / "demo_tiny"


def evaluate_checkpoint(checkpoint: Path, records: Path, *, samples: int = 8, device: str = "cpu") -> dict[str, float]:
    """Rendering metrics of a checkpoint on ``samples`` samples of ``records`` spread evenly over all of them.

    Every sample counts as held out: meant for records of episodes the checkpoint was not trained on (the demo's
    episode for :data:`DEMO_CHECKPOINT`). Returns :func:`~dynarend_data.train.eval.evaluate`'s rendering metrics
    (``psnr``, ``psnr_constant``, ``depth_absrel``, the diagnostics) and ``samples``.
    """
    import torch

    from dynarend_data.train.eval import evaluate
    from dynarend_data.train.loop import _prep, open_records

    model, lang, job, _state, _ck = load_run_model(checkpoint, device)
    ds = open_records(Path(records))
    n = int(ds.total_samples)
    if n == 0:
        raise TrainError(f"{records}: no samples to evaluate")
    pos = np.unique(np.linspace(0, n - 1, min(samples, n)).round().astype(np.int64))
    res = evaluate(model, ds, pos, _prep(job, model.cfg, False), lang, torch.device(device), actions=False)
    return {**res.metrics, "samples": float(len(pos))}


def demo_train(records: Path, out: Path, *, steps: int = 20, checkpoint: Path | None = None, eval_samples: int = 6,
               log: Callable[[str], None] = print) -> dict[str, float]:
    """The demo's run: the shipped checkpoint on the demo's (held-out) episode, then a short run from it.

    First the checkpoint (:data:`DEMO_CHECKPOINT` unless ``checkpoint``) is evaluated on ``eval_samples`` samples
    spread over ``records``, an episode it never saw (``heldout_*`` metrics). Then ``steps`` steps of ``tiny``
    pretraining continue from it on ``records`` into ``out`` (batch 4, lr 5e-4, ``configs/train_tiny.yaml``'s
    termination loss, 16 + 8 + 8 samples per ray: the demo's budget; every 10th sample held out, 4 evaluated). CPU,
    one thread (the demo shares the machine). Returns ``heldout_*``, ``train_*`` and ``eval_*`` metrics.

    Raises:
        TrainError: the checkpoint is missing or unreadable (the message names the path).
    """
    import torch

    from dynarend_data.formats.train import TrainJob
    from dynarend_data.train.config import LossWeights, TrainConfig
    from dynarend_data.train.loop import train

    ck = Path(checkpoint) if checkpoint is not None else DEMO_CHECKPOINT
    if not (ck / "model.safetensors").is_file():
        raise TrainError(f"{ck}: the demo's checkpoint is missing (expected model.safetensors and state.json; "
                         f"build it with scripts/build_demo_checkpoint.py)")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        held = evaluate_checkpoint(ck, records, samples=eval_samples)
        log(f"shipped checkpoint {ck.name} on this episode (never trained on): PSNR {held['psnr']:.2f} dB vs "
            f"{held['psnr_constant']:.2f} dB constant colour, depth AbsRel {held['depth_absrel']:.3f} "
            f"({int(held['samples'])} samples)")
        job = TrainJob(preset="tiny", model={"coarse_samples": 16, "fine_depth_samples": 8, "fine_uniform_samples": 8},
                       train=TrainConfig(phase="pretrain", init_from=str(ck), steps=steps, batch_size=4, lr=5e-4,
                                         warmup_steps=max(1, steps // 10), log_every=max(1, steps // 4),
                                         eval_samples=4, checkpoint_every=steps, device="cpu",
                                         losses=LossWeights(termination=0.01)))  # as configs/train_tiny.yaml
        report = train(job, records, out, overwrite=True, log=log)
    finally:
        torch.set_num_threads(threads)
    return {**{f"heldout_{k}": v for k, v in held.items()}, **{f"train_{k}": v for k, v in report.final.items()},
            **{f"eval_{k}": v for k, v in report.eval.items()}}
