"""Checkpoints: weights and optimiser state as safetensors, the rest as JSON.

``RUN/checkpoints/step_NNNNNNNN/`` holds ``model.safetensors``, ``optimizer.safetensors`` and ``state.json`` (step,
data position, job config, model config, optimiser hyper-parameters and parameter names).

Nothing is pickled and nothing is read with ``torch.load``. A checkpoint folder is written under a temporary name
and renamed, ``state.json`` last inside it; ``RUN/checkpoints/latest`` names the newest one.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dynarend_data.errors import TrainError
from dynarend_data.io import apply_umask, atomic_write_text

__all__ = ["CHECKPOINT_FORMAT", "find_checkpoint", "load_model_weights", "load_optimizer", "read_state",
           "save_checkpoint"]

CHECKPOINT_FORMAT = "dynarend.checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(run: Path, step: int, model: nn.Module, optimizer: torch.optim.Optimizer | None,
                    state: dict[str, Any], *, keep: int = 3) -> Path:
    """Write the checkpoint of ``step`` and return its folder; keep only the newest ``keep``."""
    from safetensors.torch import save_file

    root = Path(run) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:08d}"
    tmp = root / f".tmp_step_{step:08d}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    weights = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(weights, str(tmp / "model.safetensors"))
    apply_umask(tmp / "model.safetensors")  # safetensors writes 0600
    body: dict[str, Any] = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "step": step, **state}
    if optimizer is not None:
        names = {id(p): n for n, p in model.named_parameters()}
        tensors: dict[str, torch.Tensor] = {}
        groups = []
        for gi, group in enumerate(optimizer.param_groups):
            gnames = [names[id(p)] for p in group["params"]]
            groups.append({"names": gnames, **{k: v for k, v in group.items() if k != "params"}})
            for p, n in zip(group["params"], gnames):
                for key, val in optimizer.state.get(p, {}).items():
                    if isinstance(val, torch.Tensor):
                        tensors[f"{gi}/{n}/{key}"] = val.detach().cpu().contiguous()
        save_file(tensors, str(tmp / "optimizer.safetensors"))
        apply_umask(tmp / "optimizer.safetensors")
        body["optimizer"] = {"groups": groups}
    atomic_write_text(tmp / "state.json", json.dumps(body, indent=2, default=_json_default) + "\n")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    atomic_write_text(root / "latest", final.name + "\n")
    done = sorted(p for p in root.glob("step_*") if (p / "state.json").is_file())
    for old in done[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _json_default(o: Any) -> Any:
    if isinstance(o, tuple):
        return list(o)
    if isinstance(o, torch.Tensor):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def find_checkpoint(path: Path) -> Path:
    """A checkpoint folder from itself, a run folder (its newest) or a ``checkpoints`` folder.

    Raises:
        TrainError: nothing found.
    """
    path = Path(path)
    if (path / "state.json").is_file():
        return path
    root = path / "checkpoints" if (path / "checkpoints").is_dir() else path
    latest = root / "latest"
    if latest.is_file():
        try:
            name = latest.read_text(encoding="utf-8").strip()
        except (OSError, ValueError) as err:
            raise TrainError(f"{latest}: not a readable checkpoint name (one UTF-8 line, e.g. step_00000100): "
                             f"{err}") from err
        cand = root / name
        if (cand / "state.json").is_file():
            return cand
    done = sorted(p for p in root.glob("step_*") if (p / "state.json").is_file())
    if not done:
        raise TrainError(f"{path}: no checkpoint (expected a folder with state.json, or a run with checkpoints/)")
    return done[-1]


def read_state(ckpt: Path) -> dict[str, Any]:
    """``state.json`` of a checkpoint folder (TrainError when unreadable or of another format)."""
    from dynarend_data.formats.base import cut

    p = Path(ckpt) / "state.json"
    try:
        state = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise TrainError(f"{p}: no such file (expected a checkpoint's state.json)") from err
    except (OSError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise TrainError(f"{p}: not a readable checkpoint state (UTF-8 JSON): {cut(str(err), 200)}") from err
    if not isinstance(state, dict):
        raise TrainError(f"{p}: expected a JSON object, found {type(state).__name__}")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise TrainError(f"{p}: field 'format': expected {CHECKPOINT_FORMAT!r}, found "
                         f"{cut(repr(state.get('format')), 80)}")
    version = state.get("format_version", 0)
    if not _is_int(version):
        raise TrainError(f"{p}: field 'format_version': expected an integer, found {cut(repr(version), 80)}")
    if version > CHECKPOINT_VERSION:
        raise TrainError(f"{p}: field 'format_version' is {version}, newer than the {CHECKPOINT_VERSION} this "
                         "version reads")
    for key, kind, ok in (("step", "a step count", _is_int), ("job", "an object (the run's config)", _is_dict),
                          ("model_config", "an object", _is_dict)):
        if key not in state:
            raise TrainError(f"{p}: field {key!r}: missing (expected {kind})")
        if not ok(state[key]):
            raise TrainError(f"{p}: field {key!r}: expected {kind}, found {cut(repr(state[key]), 80)}")
    for key in ("data", "optimizer"):
        if key in state and not _is_dict(state[key]):
            raise TrainError(f"{p}: field {key!r}: expected an object, found {cut(repr(state[key]), 80)}")
    data = state.get("data", {})
    for key in ("epoch", "batch"):
        if key in data and not _is_int(data[key]):
            raise TrainError(f"{p}: field 'data.{key}': expected an integer, found {cut(repr(data[key]), 80)}")
    return state


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _is_dict(v: Any) -> bool:
    return isinstance(v, dict)


def load_model_weights(ckpt: Path, model: nn.Module, *, skip_prefixes: tuple[str, ...] = (),
                       strict: bool = True) -> list[str]:
    """Load ``model.safetensors`` into ``model``; return the names left at their initial values.

    Raises:
        TrainError: a missing or unreadable file, a tensor of another shape, or (``strict``) missing/unexpected
            tensors; the message names the file and the tensor.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    f = Path(ckpt) / "model.safetensors"
    try:
        weights = load_file(str(f))
    except FileNotFoundError as err:
        raise TrainError(f"{f}: no such file (expected the checkpoint's weights)") from err
    except (SafetensorError, OSError) as err:
        raise TrainError(f"{f}: not a readable safetensors file: {err}") from err
    own = model.state_dict()
    keep = {k: v for k, v in weights.items() if not k.startswith(skip_prefixes)}
    for k, v in keep.items():
        if k in own and tuple(own[k].shape) != tuple(v.shape):
            raise TrainError(f"{f}: tensor {k!r} has shape {tuple(v.shape)}, the model expects {tuple(own[k].shape)} "
                             f"(a checkpoint of another architecture)")
    unexpected = sorted(set(keep) - set(own))
    missing = sorted(k for k in own if k not in keep and not k.startswith(skip_prefixes))
    if strict and (unexpected or missing):
        raise TrainError(f"{f}: incompatible checkpoint: missing tensors {missing[:5]}, unexpected {unexpected[:5]}")
    model.load_state_dict({k: v for k, v in keep.items() if k in own}, strict=False)
    return missing


def load_optimizer(ckpt: Path, model: nn.Module, optimizer: torch.optim.Optimizer, state: dict[str, Any]) -> None:
    """Restore optimiser state saved by :func:`save_checkpoint` into an optimiser over the same parameters."""
    from safetensors.torch import load_file

    f = Path(ckpt) / "optimizer.safetensors"
    groups = state.get("optimizer", {}).get("groups")
    if not f.is_file() or groups is None:
        raise TrainError(f"{f}: no optimiser state in this checkpoint (cannot resume from it)")
    from safetensors import SafetensorError

    try:
        tensors = load_file(str(f))
    except (SafetensorError, OSError) as err:
        raise TrainError(f"{f}: not a readable safetensors file: {err}") from err
    params = dict(model.named_parameters())
    if len(groups) != len(optimizer.param_groups):
        raise TrainError(f"{f}: {len(groups)} parameter groups saved, the optimiser has {len(optimizer.param_groups)}")
    for gi, (saved, group) in enumerate(zip(groups, optimizer.param_groups)):
        names = saved["names"]
        if [params[n] for n in names if n in params] != group["params"] or len(names) != len(group["params"]):
            raise TrainError(f"{f}: parameter group {gi} holds other parameters than this model's (incompatible)")
        for k, v in saved.items():
            if k != "names":
                group[k] = tuple(v) if isinstance(v, list) else v
        for n, p in zip(names, group["params"]):
            st = {key.split("/", 2)[2]: (t.to(p.device) if t.dim() else t) for key, t in tensors.items()
                  if key.startswith(f"{gi}/{n}/")}
            if st:
                optimizer.state[p] = st
