"""The language-encoder protocol: a batch of instructions -> token features and a mask of the real tokens."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch


@runtime_checkable
class LanguageEncoder(Protocol):
    """Encodes instructions into token features for the trainer's language conditioning.

    Attributes:
        name: the registry name (``hashing``, ``clip``, ...).
        dim: the token width C.
        max_tokens: the token count L of every output (texts are padded or truncated to it).
    """

    name: str
    dim: int
    max_tokens: int

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """Encode ``B`` texts: ``(B, L, dim) float32`` token features and a ``(B, L) bool`` mask (True = real)."""
        ...
