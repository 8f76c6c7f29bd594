"""Tiny randomly initialised models of the real architectures, saved into a temporary folder (no downloads)."""

from __future__ import annotations

import pytest


def byte_vocab() -> dict[str, int]:
    """A byte-level CLIP vocabulary without merges: every byte character, each also with ``</w>``, + specials."""
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    chars = list(bytes_to_unicode().values())
    vocab = {c: i for i, c in enumerate(chars)}
    vocab.update({c + "</w>": len(chars) + i for i, c in enumerate(chars)})
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    return vocab


def tiny_clip_text(hidden: int = 32, max_pos: int = 77):
    """(tokenizer, text model) of a tiny CLIP."""
    import torch
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    vocab = byte_vocab()
    tok = CLIPTokenizer(vocab=vocab, merges=[])
    torch.manual_seed(0)
    cfg = CLIPTextConfig(vocab_size=len(vocab), hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=2,
                         num_attention_heads=2, max_position_embeddings=max_pos,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=vocab["<|endoftext|>"],
                         pad_token_id=vocab["<|endoftext|>"])
    return tok, CLIPTextModel(cfg).eval()


@pytest.fixture(scope="session")
def tiny_clip_dir(tmp_path_factory):
    """A tiny CLIP text model + tokenizer saved with ``save_pretrained``."""
    d = tmp_path_factory.mktemp("clip")
    tok, model = tiny_clip_text()
    tok.save_pretrained(d)
    model.save_pretrained(d)
    return d
