"""The training loop: ``train(job, records, run)`` for both phases, single process or DDP under ``torchrun``.

Per step: a batch from :class:`~dynarend_data.train.data.BatchStream`, language tokens from the language encoder
plugin (cached per instruction), the forward pass of the phase (bf16 autocast on CUDA), the weighted losses,
backward, gradient clipping, AdamW, the cosine schedule. Model randomness (mask, ray samples) comes from a generator
seeded by ``(seed, step, rank)``, data randomness from ``(seed, epoch, sample)``: a resumed run repeats the
uninterrupted one exactly on CPU.

:func:`train` is the loop; it delegates: ``_open_session`` (run folder, records, model, optimiser, resume or
``init_from``), :func:`train_step` (one step), ``_StepLog`` (metrics lines), ``_evaluate`` (held-out metrics) and
``_checkpoint``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 - the usual name

from dynarend_data.errors import DynarendError, RecordsError, TrainError
from dynarend_data.formats.train import TrainJob
from dynarend_data.io import atomic_write_text, is_owned, mark_owned, writer_lock
from dynarend_data.model.action import heatmap_targets, translation_ce
from dynarend_data.model.config import ModelConfig, workspace_from_index
from dynarend_data.model.dynarend import DynaRend, parameter_counts
from dynarend_data.model.losses import abs_rel, masked_mse, psnr, silog, termination
from dynarend_data.progress import StepProgress, note
from dynarend_data.records.reader import RecordsDataset
from dynarend_data.train.checkpoint import (
    find_checkpoint,
    load_model_weights,
    load_optimizer,
    read_state,
    save_checkpoint,
)
from dynarend_data.train.data import FIELDS, BatchStream, PrepConfig, SampleCache
from dynarend_data.train.eval import EvalResult, evaluate

__all__ = ["ENCODER_FIELDS", "Language", "MetricsLog", "TrainReport", "action_positions", "build_model",
           "compute_losses", "gripper_ce", "lr_at", "open_records", "split_positions", "split_samples", "train",
           "train_step"]

#: Model fields that define the encoder's weights: a finetune's ``init_from`` must agree on them.
ENCODER_FIELDS = ("workspace_min", "workspace_max", "grid", "point_hidden", "width", "heads", "recon_layers",
                  "pred_layers", "mlp_ratio", "qk_norm", "language", "language_model", "language_dim",
                  "language_max_tokens")


@dataclass
class TrainReport:
    """What a run did: steps, time, the last logged metrics, the final evaluation, parameter counts."""

    run: Path
    steps: int
    seconds: float
    final: dict[str, float] = field(default_factory=dict)
    eval: dict[str, float] = field(default_factory=dict)
    parameters: dict[str, int] = field(default_factory=dict)
    checkpoint: Path | None = None


class Language:
    """The language encoder plugin with a per-instruction cache; ``__call__(texts) -> (tokens, valid)`` on device."""

    def __init__(self, cfg: ModelConfig, device: torch.device) -> None:
        from dynarend_data.plugins import get_language_encoder

        kw: dict[str, Any] = {"max_tokens": cfg.language_max_tokens}
        if cfg.language == "hashing":
            kw["dim"] = cfg.language_dim
        elif cfg.language_model is not None:
            kw["model"] = cfg.language_model
        self.encoder = get_language_encoder(cfg.language, **kw)
        self.dim = int(self.encoder.dim)
        self.device = device
        self._cache: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def __call__(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Tokens ``(B, L, dim)`` and mask ``(B, L)`` of ``texts``."""
        new = sorted({t for t in texts if t not in self._cache})
        if new:
            tok, valid = self.encoder.encode(new)
            for i, t in enumerate(new):
                self._cache[t] = (tok[i].float().cpu(), valid[i].bool().cpu())
        tok = torch.stack([self._cache[t][0] for t in texts]).to(self.device)
        valid = torch.stack([self._cache[t][1] for t in texts]).to(self.device)
        return tok, valid


class MetricsLog:
    """Append metric lines to ``metrics.jsonl`` (and TensorBoard scalars when ``tensorboard`` is installed)."""

    def __init__(self, run: Path, *, enabled: bool = True) -> None:
        self.path = Path(run) / "metrics.jsonl"
        self.enabled = enabled
        self.tb: Any = None
        if enabled:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(str(Path(run) / "tb"))
            except ImportError:
                self.tb = None

    def truncate_after(self, step: int) -> None:
        """Drop lines past ``step`` (a resumed run rewrites them)."""
        if not self.enabled or not self.path.is_file():
            return
        keep = [json.dumps(r, sort_keys=True) for r in read_metrics(self.path) if r.get("step", 0) <= step]
        atomic_write_text(self.path, "".join(ln + "\n" for ln in keep))

    def write(self, record: dict[str, Any]) -> None:
        """Append one line: ``step``, ``split`` (train | eval) and the metrics."""
        if not self.enabled:
            return
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps(record, sort_keys=True) + "\n")
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k not in ("step", "epoch"):
                    self.tb.add_scalar(f"{record.get('split', 'train')}/{k}", v, record["step"])

    def close(self) -> None:
        """Flush TensorBoard."""
        if self.tb is not None:
            self.tb.close()


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl`` (TrainError naming the file and line when one is not a JSON object)."""
    from dynarend_data.formats.base import cut

    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise TrainError(f"{path}: no such file (not a training run folder)") from err
    except (OSError, ValueError) as err:
        raise TrainError(f"{path}: not readable as UTF-8 text: {cut(str(err), 200)}") from err
    rows: list[dict[str, Any]] = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError as err:
            raise TrainError(f"{path}: line {n}: not JSON: {cut(str(err), 200)}") from err
        if not isinstance(row, dict):
            raise TrainError(f"{path}: line {n}: expected a JSON object (step, split, metrics), found "
                             f"{type(row).__name__}")
        if not isinstance(row.get("step", 0), int):
            raise TrainError(f"{path}: line {n}: field 'step': expected an integer, found {cut(repr(row['step']), 80)}")
        rows.append(row)
    return rows


def read_run_info(run: Path) -> dict[str, Any]:
    """``RUN/run.json`` ({} when there is none; TrainError naming the file and field when it is unusable)."""
    from dynarend_data.formats.base import cut

    path = Path(run) / "run.json"
    if not path.exists():
        return {}
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise TrainError(f"{path}: not a readable run description (UTF-8 JSON): {cut(str(err), 200)}") from err
    if not isinstance(info, dict):
        raise TrainError(f"{path}: expected a JSON object, found {type(info).__name__}")
    if "records" in info and not isinstance(info["records"], str):
        raise TrainError(f"{path}: field 'records': expected the records folder's path, found "
                         f"{cut(repr(info['records']), 80)}")
    return info


def lr_at(step: int, *, lr: float, min_lr: float, warmup: int, total: int) -> float:
    """Learning rate of (1-based) ``step``: linear warm-up to ``lr``, then cosine decay to ``min_lr`` at ``total``."""
    if warmup and step <= warmup:
        return lr * step / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return min_lr + 0.5 * (lr - min_lr) * (1.0 + math.cos(math.pi * min(1.0, progress)))


def open_records(records: Path, *, verify: bool = True) -> RecordsDataset:
    """The records reader for training (numpy, depth in metres), with errors as TrainError naming the folder.

    With ``verify`` (the default) every shard's size and sha256 are checked against ``index.json`` here, once,
    before anything is trained on it (:meth:`RecordsDataset.verify_all`); ``verify=False`` trusts the bytes.
    """
    try:
        ds = RecordsDataset(records, shuffle=True, decode="numpy", depth="metres", fields=None, verify=verify)
        if verify:
            ds.verify_all()
        return ds
    except RecordsError as err:
        raise TrainError(f"records {records}: {err}") from err


def split_positions(n: int, holdout_every: int) -> tuple[np.ndarray, np.ndarray]:
    """``(train, held_out)`` records indices: ``g % holdout_every == holdout_every - 1`` is held out."""
    g = np.arange(n)
    if holdout_every <= 0:
        return g, g[:0]
    held = g % holdout_every == holdout_every - 1
    return g[~held], g[held]


def split_samples(index: Any, holdout_every: int) -> tuple[np.ndarray, np.ndarray, str]:
    """``(train, held_out, how)`` records indices of a records folder's ``index`` (a ``RecordsIndex``).

    Records built from a dataset with an episode-level split (``dynarend dataset split``) hold out the samples of
    its held-out episodes (each shard's ``episode_samples`` says whose samples it holds). Without one, or when a
    shard does not say (records built before the field existed), every ``holdout_every``-th sample is held out
    (:func:`split_positions`), and ``how`` starts with ``warning:`` where that is not what the dataset asked for.
    """
    n = int(index.total_samples)
    split = index.split
    runs = [s.episode_samples for s in index.shards]
    if split is not None and all(r is not None for r in runs):
        held_eps = set(split.held_out)
        held = np.concatenate([np.full(c, e in held_eps, bool) for r in runs for e, c in r] or [np.zeros(0, bool)])
        if len(held) == n:
            g = np.arange(n)
            return g[~held], g[held], (f"held out: the {len(held_eps)} held-out episode(s) of the dataset's split "
                                       f"({int(held.sum())} samples)")
    train_pos, held_pos = split_positions(n, holdout_every)
    rule = f"every {holdout_every}th sample" if holdout_every else "no sample"
    if split is not None:
        return train_pos, held_pos, (f"warning: the records name an episode-level split, but their shards do not "
                                     f"say which samples are whose (rebuild the records): held out {rule}")
    if not holdout_every:
        return train_pos, held_pos, ("no episode-level split in the records and holdout_every 0: every sample "
                                     "trains, none is held out")
    return train_pos, held_pos, (f"warning: no episode-level split in the records (`dynarend dataset split`, then "
                                 f"rebuild them): held out {rule} of the same episodes, neighbours of training "
                                 f"frames")


def action_positions(ds: RecordsDataset, positions: np.ndarray, what: str, log: Callable[[str], None], *,
                     required: bool = True) -> np.ndarray:
    """The ``positions`` whose samples have an action (fine-tuning); one line says how many were left out.

    Samples of camera-only episodes have no ``action.*`` members (``meta.has_action`` false).

    Raises:
        TrainError: ``required`` and none of the ``positions`` has an action while some were given.
    """
    has = ds.has_member("action.position")
    keep = positions[has[positions]]
    left = len(positions) - len(keep)
    if left:
        log(f"finetune: {left} of {len(positions)} {what} sample(s) have no action (camera-only episodes, "
            f"meta.has_action false): left out")
    if required and len(positions) and not len(keep):
        raise TrainError(f"{ds.root}: none of the {len(positions)} {what} sample(s) has an action (the records "
                         f"come from camera-only episodes, without an end-effector pose): fine-tuning needs "
                         f"actions; use them for pretraining")
    return keep


def _first_sample(ds: RecordsDataset) -> dict[str, Any]:
    for s in ds.iter_positions([0]):
        return s
    raise TrainError(f"{ds.root}: the records hold no sample")


def build_model(job: TrainJob, ds: RecordsDataset | None, device: torch.device,
                update: dict[str, Any] | None = None) -> tuple[DynaRend, Language]:
    """The model of ``job`` (semantic head sized from the records' teacher features) and its language encoder.

    ``update``: model fields set over the job's (a resumed run saved before a field existed keeps its old value).
    """
    cfg = job.model_cfg()
    if ds is not None and not {"workspace_min", "workspace_max"} & set(job.model):
        cfg = cfg.model_copy(update=workspace_from_index(ds.index))  # the records' crop box is the voxel grid
    if update:
        cfg = cfg.model_copy(update=update)
    if ds is not None and job.train.phase == "pretrain":
        s = _first_sample(ds)
        feats = sorted(k for k in s if k.startswith("k.features."))
        if feats and cfg.semantic_dim == 0:
            cfg = cfg.model_copy(update={"semantic_dim": int(np.asarray(s[feats[0]]).shape[-1])})
    lang = Language(cfg, device)
    return DynaRend(cfg, language_dim=lang.dim).to(device), lang


def compute_losses(model: DynaRend, out: dict[str, Any], batch: dict[str, Any], job: TrainJob,
                   phase: str) -> tuple[torch.Tensor, dict[str, float]]:
    """The weighted loss of a phase and its terms (floats, for logging)."""
    tc = job.train
    w = tc.losses
    terms: dict[str, float] = {}
    if phase == "pretrain":
        total = torch.zeros((), device=batch["points"].device)
        for branch, name, lam in (("t", "recon", w.recon), ("k", "pred", w.pred)):
            valid = batch[f"{branch}_valid"]
            branch_loss = torch.zeros_like(total)
            coarse, fine = out[branch]
            for pname, o, lp in (("coarse", coarse, w.coarse), ("fine", fine, 1.0)):
                if o is None:
                    continue
                l_rgb = masked_mse(o.rgb, batch[f"{branch}_rgb"], valid)
                l_depth = silog(o.depth, batch[f"{branch}_depth"], valid, variance_focus=tc.silog_variance_focus,
                                scale=tc.silog_scale)
                loss = w.rgb * l_rgb + w.depth * l_depth
                if w.termination > 0:
                    l_term = termination(o.weights, o.t, batch[f"{branch}_depth"], valid)
                    loss = loss + w.termination * l_term
                    terms[f"{name}_term_{pname}"] = float(l_term.detach())
                if o.semantic is not None and f"{branch}_sem" in batch:
                    l_sem = masked_mse(o.semantic, batch[f"{branch}_sem"].float(), batch[f"{branch}_sem_valid"])
                    loss = loss + w.sem * l_sem
                    terms[f"{name}_sem_{pname}"] = float(l_sem.detach())
                branch_loss = branch_loss + lp * loss
                terms[f"{name}_rgb_{pname}"] = float(l_rgb.detach())
                terms[f"{name}_depth_{pname}"] = float(l_depth.detach())
            last = fine if fine is not None else coarse
            terms[f"psnr_{branch}"] = psnr(last.rgb.detach(), batch[f"{branch}_rgb"], valid)
            terms[f"absrel_{branch}"] = abs_rel(last.depth.detach(), batch[f"{branch}_depth"], valid)
            terms[name] = float(branch_loss.detach())
            total = total + lam * branch_loss
        return total, terms
    cfg = model.cfg
    tgt = heatmap_targets(batch["action_pos"], model.lo, model.hi, cfg.heatmap_res, cfg.heatmap_sigma)
    l_trans = translation_ce(out["heatmaps"], tgt)
    rot = out["rot"].float()
    l_rot = F.cross_entropy(rot.reshape(-1, rot.shape[-1]), batch["rot_bins"].reshape(-1))
    l_grip = gripper_ce(out["grip"], batch["gripper"], batch.get("gripper_known"))
    total = w.trans * l_trans + w.rot * l_rot + w.gripper * l_grip
    with torch.no_grad():
        from dynarend_data.model.action import ActionDecoder

        pos = ActionDecoder.decode_position(out["heatmaps"].detach(), model.lo, model.hi)
        terms["trans_err_m"] = float((pos - batch["action_pos"]).norm(dim=-1).mean())
        terms["rot_acc"] = float((rot.argmax(-1) == batch["rot_bins"]).all(dim=-1).float().mean())
        known = batch.get("gripper_known")
        hit = (out["grip"].argmax(-1) == batch["gripper"]).float()
        if known is None:
            terms["gripper_acc"] = float(hit.mean())
        elif bool(known.any()):  # no accuracy of a batch whose gripper states are all unknown
            terms["gripper_acc"] = float(hit[known].mean())
    terms |= {"trans_ce": float(l_trans.detach()), "rot_ce": float(l_rot.detach()),
              "gripper_ce": float(l_grip.detach())}
    return total, terms


def gripper_ce(logits: torch.Tensor, target: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
    """Gripper cross-entropy ``(B, 2)`` logits vs ``(B,)`` targets, over the samples whose gripper is ``known``.

    A sample whose gripper state is unknown (``-1`` in the records: a robot without a gripper signal) adds nothing
    to the loss and no gradient; a batch with none known gives 0 (with a zero gradient). ``known`` None: all known.
    """
    ce = F.cross_entropy(logits.float(), target, reduction="none")
    if known is None:
        return ce.mean()
    m = known.to(ce.dtype)
    return (ce * m).sum() / m.sum().clamp_min(1.0)


def _optimizer(model: DynaRend, phase: str, tc: Any) -> torch.optim.Optimizer:
    params = model.phase_parameters(phase)
    for n, p in model.named_parameters():
        p.requires_grad_(n in params)
    if phase == "pretrain" and model.cfg.mask_ratio == 0:
        model.masker.mask_token.requires_grad_(False)
    decay: list[torch.nn.Parameter] = []
    no_decay: list[torch.nn.Parameter] = []
    for n, p in params.items():
        if not p.requires_grad:
            continue
        (no_decay if p.ndim < 2 or "embed" in n or "mask_token" in n else decay).append(p)
    groups = [{"params": decay, "weight_decay": tc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=tc.lr, betas=tc.betas)


def _device(tc: Any, local_rank: int) -> torch.device:
    if tc.device == "cuda" or (tc.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise TrainError("train.device: 'cuda' asked for, but torch sees no CUDA device")
        return torch.device("cuda", local_rank)
    return torch.device("cpu")


def _to(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _prep(job: TrainJob, cfg: ModelConfig, semantic: bool) -> PrepConfig:
    tc = job.train
    return PrepConfig(lo=cfg.workspace_min, hi=cfg.workspace_max, phase=tc.phase, rays_per_view=tc.rays_per_view,
                      augment=tc.augment, aug_translation=tc.aug_translation, aug_rotation_deg=tc.aug_rotation_deg,
                      rotation_bin_deg=cfg.rotation_bin_deg, seed=tc.seed, semantic=semantic)


def _check_init(src: dict[str, Any], cfg: ModelConfig, where: Path) -> None:
    theirs = src.get("model_config", {})
    mine = cfg.model_dump(mode="json")
    for f in ENCODER_FIELDS:
        if f in theirs and theirs[f] != mine[f]:
            raise TrainError(f"{where}: incompatible checkpoint: field 'model.{f}' is {theirs[f]!r} there, "
                             f"{mine[f]!r} in this config")
    # none -> gripper is fine (the projection starts at zero); gripper -> none would drop an input the encoder uses
    if theirs.get("proprio", "none") != "none" and mine["proprio"] == "none":
        raise TrainError(f"{where}: incompatible checkpoint: field 'model.proprio' is {theirs['proprio']!r} there, "
                         f"'none' in this config (its encoder was trained with that input)")


@dataclass
class _Session:
    """What the steps of one ``train`` call share (built by :func:`_open_session`)."""

    job: TrainJob
    records: Path
    run: Path
    ds: RecordsDataset
    model: DynaRend
    net: torch.nn.Module
    lang: Language
    optimizer: torch.optim.Optimizer
    device: torch.device
    amp: bool
    world: int
    rank: int
    say: Callable[[str], None]
    counts: dict[str, int]
    prep: PrepConfig
    train_pos: np.ndarray
    eval_positions: np.ndarray
    batches_per_epoch: int
    start_step: int
    epoch: int
    batch0: int
    cache: SampleCache | None
    held_out: int

    @property
    def main(self) -> bool:
        """Rank 0 (writes the run folder, logs, evaluates)."""
        return self.rank == 0

    @property
    def ddp(self) -> bool:
        """More than one process."""
        return self.world > 1


def _is_run(folder: Path) -> bool:
    """Whether ``folder`` is a run folder dynarend's trainer wrote (its marker, or an older run's config.json)."""
    if is_owned(folder):
        return True
    try:
        doc = json.loads((folder / TrainJob.FILENAME).read_text(encoding="utf-8"))
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return isinstance(doc, dict) and doc.get("format") == TrainJob.FORMAT and (folder / "run.json").is_file()


def _check_run_folder(run: Path, records: Path) -> None:
    """The run folder may be written: not a file, not a folder of the user's, not inside or around an input.

    Raises:
        TrainError: naming what is in the way. ``--overwrite`` removes a run folder, so a folder that is not one
            (user files, a dataset) is refused even when it has no checkpoints yet: a later ``--overwrite`` would
            delete everything in it.
    """
    if run.exists() and not run.is_dir():
        raise TrainError(f"{run}: exists and is not a folder (expected a run folder for --out)")
    if run.is_dir() and not _is_run(run):
        try:
            shown = sorted(p.name for p in run.iterdir())[:5]
        except OSError:
            shown = ["(unreadable)"]
        if shown:
            raise TrainError(f"{run}: this folder is not a dynarend training run (no run.json; it holds "
                             f"{', '.join(shown)}); training will not write into it: choose another --out")
    out, src = run.resolve(), Path(records).resolve()
    if src == out or out.is_relative_to(src) or src.is_relative_to(out):
        raise TrainError(f"{run}: the run folder and the records {records} overlap (one holds the other): "
                         f"choose an --out outside the records")


def _open_session(job: TrainJob, records: Path, run: Path, *, resume: bool, overwrite: bool, verify: bool,
                  world: int, rank: int, local_rank: int, device: torch.device,
                  say: Callable[[str], None]) -> _Session:
    """Check the run folder and records, build (or restore) model and optimiser, write the run's description."""
    import shutil

    tc = job.train
    main = rank == 0
    ckpt_root = run / "checkpoints"
    has_ckpt = ckpt_root.is_dir() and any(ckpt_root.glob("step_*/state.json"))
    if resume and not has_ckpt:
        raise TrainError(f"{run}: --resume, but the run has no checkpoint")
    replace_old = has_ckpt and not resume
    if replace_old and not overwrite:
        raise TrainError(f"{run}: a run with checkpoints exists: pass --resume to continue it or "
                         f"--overwrite to start again")
    _check_run_folder(run, records)  # an --init checkpoint inside the run is read before --overwrite removes it
    if main:
        note(f"opening records {records}" + (" and verifying the shard checksums" if verify else ""))
    ds = open_records(records, verify=verify)
    if not verify:
        say(f"records {records}: shard checksums not verified (--no-verify)")
    first = _first_sample(ds)
    missing = [f for f in FIELDS if f not in first]
    if missing:
        raise TrainError(f"{records}: samples lack {missing} (records built with input = 'points' needed)")
    # a resumed run keeps the proprioceptive input its checkpoints were trained with (runs saved before
    # ``model.proprio`` existed have none)
    from_ckpt: dict[str, Any] = {}
    state: dict[str, Any] = {}
    if resume:
        ck = find_checkpoint(run)
        state = read_state(ck)
        from_ckpt = {"proprio": state.get("model_config", {}).get("proprio", "none")}
    if from_ckpt.get("proprio", job.model_cfg().proprio) == "gripper" and "state.gripper_open" not in first \
            and "action.position" in first:  # a camera-only sample's proprio is 0 (unknown)
        raise TrainError(f"{records}: samples lack 'state.gripper_open' (model.proprio = 'gripper' needs the "
                         f"current gripper state; rebuild the records, or set model.proprio: none)")
    torch.manual_seed(tc.seed)
    if main:
        note("building the model")
    model, lang = build_model(job, ds, device, from_ckpt)
    cfg = model.cfg
    counts = parameter_counts(model)
    enc_parts = ("point_encoder", "recon", "pred", "mask_token", "plane_embed", "proprio")
    n_enc = sum(counts.get(k, 0) for k in enc_parts)
    say(f"model: preset {job.preset}, {counts['total']:,} parameters (encoder {n_enc:,}, render head "
        f"{counts['render_head']:,}, action decoder {counts['action']:,})")
    start_step, epoch, batch0 = 0, 0, 0
    optimizer = _optimizer(model, tc.phase, tc)
    if resume:
        saved = TrainJob.from_dict(state.get("job", {}), source=str(ck / "state.json"))
        if saved.model_copy(update={"train": saved.train.model_copy(update={"steps": tc.steps})}) != job:
            raise TrainError(f"{ck / 'state.json'}: the run's config differs from this one (only steps may "
                             f"change on --resume)")
        load_model_weights(ck, model)
        load_optimizer(ck, model, optimizer, state)
        start_step = int(state["step"])
        epoch, batch0 = int(state["data"]["epoch"]), int(state["data"]["batch"])
        say(f"resumed from {ck} at step {start_step}")
    elif tc.init_from:
        ck = find_checkpoint(Path(tc.init_from))
        src = read_state(ck)
        _check_init(src, cfg, ck)
        skip: tuple[str, ...] = ("action.",) if tc.phase == "finetune" and src.get("phase") == "pretrain" else ()
        if cfg.semantic_dim != src.get("model_config", {}).get("semantic_dim", 0):
            skip = (*skip, "render_head.semantic.")
        left = load_model_weights(ck, model, skip_prefixes=skip, strict=False)
        say(f"initialised from {ck} ({len(left)} tensors left at their initial values)")
    if main:
        if replace_old:  # only now that the records, the config and any --init checkpoint have checked out
            note(f"--overwrite: removing the earlier run {run}")
            shutil.rmtree(run)
        run.mkdir(parents=True, exist_ok=True)
        if not is_owned(run):
            mark_owned(run, "train run")
        job.save(run / TrainJob.FILENAME)
        atomic_write_text(run / "run.json", json.dumps({
            "records": str(records.resolve()), "parameters": counts, "model_config": cfg.model_dump(mode="json"),
            "language_dim": lang.dim, "world_size": world, "holdout_every": tc.holdout_every,
            "phase": tc.phase}, indent=2) + "\n")
    if world > 1:
        torch.distributed.barrier()
    train_pos, held_pos, how = split_samples(ds.index, tc.holdout_every)
    say(how)
    if tc.phase == "finetune":
        train_pos = action_positions(ds, train_pos, "training", say)
        held_pos = action_positions(ds, held_pos, "held-out", say, required=False)
    prep = _prep(job, cfg, cfg.semantic_dim > 0)
    nb = BatchStream(ds, train_pos, prep, batch_size=tc.batch_size, epoch=0, world=world,
                     rank=rank).batches_per_epoch()
    if nb == 0:
        raise TrainError(f"{records}: {len(train_pos)} training samples, fewer than one batch of "
                         f"{tc.batch_size} x {world} process(es): lower train.batch_size")
    if batch0 >= nb:
        epoch, batch0 = epoch + 1, 0
    net: torch.nn.Module = model
    if tc.compile:
        net = torch.compile(net)  # type: ignore[assignment]
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[local_rank] if device.type == "cuda"
                                                        else None)
    # each training sample is read and decoded once when they all fit in memory (the records of a CPU run do)
    cache = SampleCache() if tc.num_workers == 0 and SampleCache.fits(first, len(train_pos)) else None
    return _Session(job=job, records=records, run=run, ds=ds, model=model, net=net, lang=lang, optimizer=optimizer,
                    device=device, amp=tc.amp == "bf16" or (tc.amp == "auto" and device.type == "cuda"),
                    world=world, rank=rank, say=say, counts=counts, prep=prep, train_pos=train_pos,
                    eval_positions=held_pos[: tc.eval_samples] if tc.eval_samples else held_pos,
                    batches_per_epoch=nb, start_step=start_step, epoch=epoch, batch0=batch0, cache=cache,
                    held_out=len(held_pos))


def _batches(s: _Session) -> Iterator[tuple[int, int, dict[str, Any]]]:
    """``(epoch, batch_index, batch)`` from the session's data position on, epoch after epoch."""
    tc = s.job.train
    epoch, batch0 = s.epoch, s.batch0
    while True:
        stream = BatchStream(s.ds, s.train_pos, s.prep, batch_size=tc.batch_size, epoch=epoch, start_batch=batch0,
                             world=s.world, rank=s.rank, cache=s.cache)
        yield from torch.utils.data.DataLoader(stream, batch_size=None, num_workers=tc.num_workers)
        epoch, batch0 = epoch + 1, 0


def train_step(s: _Session, batch: dict[str, Any], step: int) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
    """One optimisation step (1-based ``step``): lr, forward, losses, backward, clipping, AdamW.

    Returns:
        ``(loss, terms, grad_norm)``: the loss (a tensor: reading it syncs a GPU), its terms, the gradient norm.

    Raises:
        TrainError: the loss is not finite.
    """
    tc = s.job.train
    for g in s.optimizer.param_groups:
        g["lr"] = lr_at(step, lr=tc.lr, min_lr=tc.min_lr, warmup=tc.warmup_steps, total=tc.steps)
    batch = _to(batch, s.device)
    batch["lang"], batch["lang_valid"] = s.lang(batch["instruction"])
    gen = torch.Generator(device=s.device)
    gen.manual_seed((tc.seed * 1_000_003 + step * 7919 + s.rank) % (2**63))
    with torch.autocast(s.device.type, dtype=torch.bfloat16, enabled=s.amp):
        out = s.net(batch, mode=tc.phase, generator=gen)
    loss, terms = compute_losses(s.model, out, batch, s.job, tc.phase)
    if not torch.isfinite(loss):
        raise TrainError(f"step {step}: the loss is {float(loss.detach())} (lower train.lr?)")
    s.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_([p for p in s.model.parameters() if p.requires_grad],
                                           tc.grad_clip if tc.grad_clip > 0 else float("inf"))
    s.optimizer.step()
    return loss, terms, gnorm


def _evaluate(s: _Session) -> EvalResult:
    """Held-out metrics: rendering in both phases, actions in finetuning.

    A finetuned encoder's planes through the head it was pretrained with show how far finetuning moved them.
    """
    return evaluate(s.model, s.ds, s.eval_positions, s.prep, s.lang, s.device, render=True,
                    actions=s.job.train.phase == "finetune")


def _checkpoint(s: _Session, step: int, epoch_next: int, batch_next: int) -> Path | None:
    """Save step ``step`` (rank 0; every rank waits for it); the data position is where the next step starts."""
    tc = s.job.train
    path = None
    if s.main:
        path = save_checkpoint(s.run, step, s.model, s.optimizer, {
            "phase": tc.phase, "job": s.job.model_dump(mode="json"),
            "model_config": s.model.cfg.model_dump(mode="json"), "language_dim": s.lang.dim,
            "data": {"epoch": epoch_next, "batch": batch_next, "samples": step * tc.batch_size * s.world}},
            keep=tc.keep_checkpoints)
    if s.ddp:
        torch.distributed.barrier()
    return path


class _StepLog:
    """Every ``log_every`` steps: a ``train`` line in ``metrics.jsonl`` and a progress line (samples/s since)."""

    SHOWN = ("psnr_t", "psnr_k", "absrel_k", "trans_err_m", "rot_acc")

    def __init__(self, s: _Session, metrics: MetricsLog) -> None:
        self.s, self.metrics = s, metrics
        self.t, self.samples = time.perf_counter(), 0
        self.last: dict[str, float] = {}

    def __call__(self, step: int, epoch: int, loss: torch.Tensor, terms: dict[str, float],
                 gnorm: torch.Tensor) -> None:
        tc = self.s.job.train
        self.samples += tc.batch_size * self.s.world
        if step % tc.log_every and step != tc.steps:
            return
        dt = time.perf_counter() - self.t
        self.last = {"loss": float(loss.detach()), "grad_norm": float(gnorm), **terms}
        self.metrics.write({"step": step, "epoch": epoch, "split": "train",
                            "lr": self.s.optimizer.param_groups[0]["lr"],
                            "samples_per_s": self.samples / max(dt, 1e-9), **self.last})
        self.s.say(f"step {step}/{tc.steps} loss {self.last['loss']:.4f} " + " ".join(
            f"{k} {v:.4g}" for k, v in terms.items() if k in self.SHOWN))
        self.t, self.samples = time.perf_counter(), 0


def train(job: TrainJob, records: Path, run: Path, *, steps: int | None = None, resume: bool = False,
          overwrite: bool = False, stop_after: int | None = None,
          log: Callable[[str], None] = print, verify: bool = True) -> TrainReport:
    """Train ``job`` on ``records`` into the run folder ``run`` (see the module docstring).

    Args:
        job: the configuration.
        records: a records folder (``dynarend records``; ``input = points``).
        run: the run folder: ``config.json``, ``run.json``, ``metrics.jsonl``, ``checkpoints/``, ``tb/``.
        steps: override ``job.train.steps``.
        stop_after: stop (with a checkpoint) after this many steps of this call, as an interrupted run would;
            the schedule still runs to ``steps``.
        resume: continue from the newest checkpoint in ``run`` (the config must match but for ``steps``).
        overwrite: start afresh in a run folder that has checkpoints.
        log: progress lines (rank 0).
        verify: check every shard's sha256 against ``index.json`` once before training (``--no-verify``: False).

    Raises:
        TrainError: missing or unsuitable records, an incompatible checkpoint, a run folder in the way.
    """
    t_start = time.perf_counter()
    if steps is not None:
        job = job.model_copy(update={"train": job.train.model_copy(update={"steps": int(steps)})})
    tc = job.train
    records, run = Path(records), Path(run)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = _device(tc, local_rank)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    say = log if rank == 0 else (lambda _m: None)
    bar = StepProgress("training", tc.steps, enabled=None if rank == 0 else False)  # step, loss, steps/s, ETA
    # one writer per run folder (rank 0 holds it for the job): two trainings into one --out both "succeeded",
    # interleaving metrics.jsonl and checkpoints of two histories
    held = contextlib.ExitStack()
    try:
        if rank == 0:
            held.enter_context(writer_lock(run, "dynarend train"))
        s = _open_session(job, records, run, resume=resume, overwrite=overwrite, verify=verify, world=world,
                          rank=rank, local_rank=local_rank, device=device, say=say)
        metrics = MetricsLog(run, enabled=s.main)
        metrics.truncate_after(s.start_step)
        step_log = _StepLog(s, metrics)
        say(f"training: phase {tc.phase}, steps {s.start_step + 1}..{tc.steps}, batch {tc.batch_size} x {world}, "
            f"{len(s.train_pos)} training / {s.held_out} held-out samples, device {device}")
        s.model.train()
        step, stopping, ckpt_path = s.start_step, False, None
        bar.start = s.start_step
        bar.__enter__()
        batches = _batches(s)
        try:
            for epoch, b, batch in batches if step < tc.steps else ():
                step += 1
                loss, terms, gnorm = train_step(s, batch, step)
                if bar.enabled:  # the loss read syncs a GPU: only for a bar that shows
                    bar.update(step, loss=float(loss.detach()))
                step_log(step, epoch, loss, terms, gnorm)
                if tc.eval_every and step % tc.eval_every == 0 and step != tc.steps and s.main \
                        and len(s.eval_positions):
                    metrics.write({"step": step, "split": "eval", **_evaluate(s).metrics})
                stopping = stop_after is not None and step - s.start_step >= stop_after
                if step % tc.checkpoint_every == 0 or step == tc.steps or stopping:
                    nxt = (epoch, b + 1) if b + 1 < s.batches_per_epoch else (epoch + 1, 0)
                    ckpt_path = _checkpoint(s, step, *nxt) or ckpt_path
                if step >= tc.steps or stopping:
                    break
        finally:
            batches.close()  # type: ignore[attr-defined]
        bar.__exit__()
        final_eval: dict[str, float] = {}
        if s.main and len(s.eval_positions) and not stopping:
            note(f"evaluating {len(s.eval_positions)} held-out sample(s)")
            final_eval = _evaluate(s).metrics
            metrics.write({"step": step, "split": "eval", **final_eval})
            say("eval: " + " ".join(f"{k} {v:.4g}" for k, v in final_eval.items()))
        metrics.close()
        return TrainReport(run=run, steps=step, seconds=time.perf_counter() - t_start, final=step_log.last,
                           eval=final_eval, parameters=s.counts, checkpoint=ckpt_path)
    except DynarendError:
        raise
    except (OSError, ValueError) as err:
        raise TrainError(f"training in {run}: {err}") from err
    finally:
        bar.__exit__()
        held.close()
        if world > 1 and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
