"""CLIP's text transformer as a language encoder (``transformers``: ``CLIPTextModel`` + its tokenizer).

The weights load from a local directory (``save_pretrained`` output, or a diffusers pipeline folder with
``tokenizer/`` and ``text_encoder/``) or a hub id; nothing is downloaded unless the hub id is not cached and the
hub is reachable. The output is the last hidden state of every token (start and end tokens included, as the
diffusion models that condition on CLIP use it), padded to ``max_tokens`` with the mask False at the padding.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dynarend_data.errors import ConfigError
from dynarend_data.plugins import require

if TYPE_CHECKING:
    import torch


def resolve_subfolders(model: str, subfolder: str | None, names: tuple[str, ...]) -> tuple[str | None, ...]:
    """Subfolder of ``model`` for each of ``names`` (``tokenizer``, ``text_encoder``, ...).

    ``subfolder`` for all when given, else the named subfolder when ``model`` is a local diffusers-layout folder
    (no ``config.json`` at its top), else None.
    """
    root = Path(model)
    if subfolder is not None:
        return tuple(subfolder for _ in names)
    if root.is_dir() and not (root / "config.json").exists():
        return tuple(n if (root / n).is_dir() else None for n in names)
    return tuple(None for _ in names)


class CLIPEncoder:
    """Token features from a CLIP text encoder.

    Args:
        model: local directory or hub id of a CLIP text model (e.g. ``openai/clip-vit-base-patch32``).
        max_tokens: tokens per text (default 77); at most the model's position embeddings.
        device: torch device the model runs on (and of the returned tensors).
        dtype: ``float32`` (default) or ``float16`` / ``bfloat16`` for the model; outputs are float32.
        subfolder: subfolder of ``model`` holding both the tokenizer and the text model (auto-detected for a
            diffusers pipeline folder).
        local_files_only: never contact the hub.
    """

    name = "clip"

    def __init__(self, *, model: str, max_tokens: int = 77, device: str = "cpu", dtype: str = "float32",
                 subfolder: str | None = None, local_files_only: bool = False) -> None:
        tr = require("transformers", what="language encoder 'clip'")
        import torch

        if dtype not in ("float32", "float16", "bfloat16"):
            raise ConfigError(f"language encoder 'clip': dtype must be float32, float16 or bfloat16, found {dtype!r}")
        tok_sub, text_sub = resolve_subfolders(str(model), subfolder, ("tokenizer", "text_encoder"))
        try:
            self.tokenizer: Any = tr.AutoTokenizer.from_pretrained(
                str(model), subfolder=tok_sub or "", local_files_only=local_files_only)
            self.model: Any = tr.CLIPTextModel.from_pretrained(
                str(model), subfolder=text_sub or "", local_files_only=local_files_only,
                dtype=getattr(torch, dtype))
        except (OSError, ValueError) as err:
            raise ConfigError(f"language encoder 'clip': cannot load a CLIP text model and tokenizer from "
                              f"{model!r} (a local directory or a hub id): {err}") from err
        self.model.eval().to(device)
        limit = int(self.model.config.max_position_embeddings)
        if not isinstance(max_tokens, int) or not 2 <= max_tokens <= limit:
            raise ConfigError(f"language encoder 'clip': max_tokens must be in 2..{limit} (the model's position "
                              f"embeddings), found {max_tokens!r}")
        self.dim = int(self.model.config.hidden_size)
        self.max_tokens = max_tokens
        self.device = device

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, max_tokens, dim) float32`` last hidden states and the ``(B, max_tokens) bool`` token mask."""
        import torch

        if isinstance(texts, str):
            raise ConfigError("language encoder 'clip': encode() takes a sequence of texts, found one str")
        batch = self.tokenizer([str(t) for t in texts], padding="max_length", max_length=self.max_tokens,
                               truncation=True, return_tensors="pt")
        ids = batch["input_ids"].to(self.device)
        attn = batch["attention_mask"].to(self.device)
        with torch.inference_mode():
            hidden = self.model(input_ids=ids, attention_mask=attn).last_hidden_state
        mask = attn.bool()
        feats = hidden.float() * mask[..., None]
        return feats, mask
