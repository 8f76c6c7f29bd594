r"""A deterministic hashing language encoder that needs no weights (a baseline and the test default).

Text is lower-cased and split into words and punctuation (``\w+|[^\w\s]``); each token becomes a fixed random
unit vector seeded by the BLAKE2b hash of ``(seed, token)``, the same on every machine and process (Python's
``hash()`` is salted per process and is not used). A start token ``<s>`` opens every text, so an empty
instruction still has one real token (an all-False mask would make attention over it undefined). Positions are
not encoded: the model adds its own. Like the hashing trick of feature hashing, distinct words collide only with
probability ~0 at these widths, and equal words always map to equal vectors.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from dynarend_data.errors import ConfigError

if TYPE_CHECKING:
    import torch

_TOKEN_RE = re.compile(r"\w+|[^\w\s]", re.UNICODE)
START_TOKEN = "<s>"


def tokenize(text: str) -> list[str]:
    """The tokens of ``text``: the start token, then lower-cased words and punctuation marks."""
    return [START_TOKEN, *_TOKEN_RE.findall(text.lower())]


@lru_cache(maxsize=65536)
def _token_vector(token: str, dim: int, seed: int) -> np.ndarray:
    digest = hashlib.blake2b(f"{seed}\x00{token}".encode(), digest_size=16).digest()
    rng = np.random.default_rng(np.frombuffer(digest, dtype=np.uint32).tolist())
    v = rng.standard_normal(dim)
    v /= np.linalg.norm(v)
    out = v.astype(np.float32)
    out.setflags(write=False)
    return out


class HashingEncoder:
    """Words -> fixed pseudo-random unit vectors; deterministic, no weights, no dependencies beyond numpy/torch.

    Args:
        dim: token width (default 512, CLIP ViT-B's).
        max_tokens: tokens per text, start token included (default 77, CLIP's); longer texts are truncated.
        seed: changes every vector (two encoders with the same seed agree exactly).
        device: torch device of the returned tensors.
    """

    name = "hashing"

    def __init__(self, *, dim: int = 512, max_tokens: int = 77, seed: int = 0, device: str = "cpu") -> None:
        if not isinstance(dim, int) or dim < 1:
            raise ConfigError(f"language encoder 'hashing': dim must be a positive integer, found {dim!r}")
        if not isinstance(max_tokens, int) or max_tokens < 1:
            raise ConfigError(f"language encoder 'hashing': max_tokens must be a positive integer, found "
                              f"{max_tokens!r}")
        self.dim = dim
        self.max_tokens = max_tokens
        self.seed = int(seed)
        self.device = device

    def encode(self, texts: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """``(B, max_tokens, dim) float32`` token vectors (0 at padding) and the ``(B, max_tokens) bool`` mask."""
        import torch

        if isinstance(texts, str):
            raise ConfigError("language encoder 'hashing': encode() takes a sequence of texts, found one str")
        feats = np.zeros((len(texts), self.max_tokens, self.dim), np.float32)
        mask = np.zeros((len(texts), self.max_tokens), bool)
        for b, text in enumerate(texts):
            toks = tokenize(str(text))[: self.max_tokens]
            for i, tok in enumerate(toks):
                feats[b, i] = _token_vector(tok, self.dim, self.seed)
            mask[b, : len(toks)] = True
        return torch.from_numpy(feats).to(self.device), torch.from_numpy(mask).to(self.device)
