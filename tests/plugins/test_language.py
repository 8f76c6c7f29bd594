"""Language encoders: the built-in hashing encoder and CLIP (a tiny random model loaded through the real path)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from dynarend_data.errors import ConfigError, PluginNotFoundError
from dynarend_data.language import LanguageEncoder
from dynarend_data.plugins import get_language_encoder


def test_hashing_deterministic_shapes_and_mask():
    enc = get_language_encoder("hashing", dim=64, max_tokens=8)
    assert isinstance(enc, LanguageEncoder) and enc.name == "hashing" and enc.dim == 64 and enc.max_tokens == 8
    feats, mask = enc.encode(["Pick up the red cube.", "", "a b c d e f g h i j k"])
    assert feats.shape == (3, 8, 64) and feats.dtype == torch.float32
    assert mask.shape == (3, 8) and mask.dtype == torch.bool
    assert mask.sum(1).tolist() == [7, 1, 8]  # <s> pick up the red cube . / <s> / truncated
    assert torch.all(feats[~mask] == 0) and torch.allclose(feats[mask].norm(dim=-1), torch.ones(int(mask.sum())))
    # same word -> same vector, case-insensitive; another encoder (another process) agrees exactly
    f2, _ = get_language_encoder("hashing", dim=64, max_tokens=8).encode(["PICK"])
    assert torch.equal(f2[0, 1], feats[0, 1])
    code = ("from dynarend_data.plugins import get_language_encoder as g;"
            "print(g('hashing', dim=64, max_tokens=8).encode(['pick up the red cube.'])[0].sum().item())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert float(out) == pytest.approx(feats[0].sum().item(), abs=1e-5)
    other, _ = get_language_encoder("hashing", dim=64, max_tokens=8, seed=1).encode(["pick"])
    assert not torch.equal(other[0, 1], feats[0, 1])
    # distinct words are nearly orthogonal
    words, _ = enc.encode(["red green blue cube cylinder sphere"])
    v = words[0, 1:7]
    gram = v @ v.T
    assert (gram - torch.eye(6)).abs().max() < 0.6


def test_hashing_bad_args():
    with pytest.raises(ConfigError, match="dim must be a positive integer"):
        get_language_encoder("hashing", dim=0)
    with pytest.raises(ConfigError, match="unknown argument width; accepted: dim, max_tokens, seed, device"):
        get_language_encoder("hashing", width=3)
    with pytest.raises(ConfigError, match="sequence of texts"):
        get_language_encoder("hashing").encode("one text")
    with pytest.raises(PluginNotFoundError, match="unknown language encoder 'bert'; available: hashing, clip"):
        get_language_encoder("bert")


def test_clip_from_local_dir(tiny_clip_dir, tmp_path):
    from transformers import AutoTokenizer, CLIPTextModel

    enc = get_language_encoder("clip", model=str(tiny_clip_dir), max_tokens=16)
    assert isinstance(enc, LanguageEncoder) and enc.name == "clip" and enc.dim == 32 and enc.max_tokens == 16
    texts = ["pick up", "put the red cube in the green bowl please"]
    feats, mask = enc.encode(texts)
    assert feats.shape == (2, 16, 32) and feats.dtype == torch.float32 and mask.dtype == torch.bool
    assert mask[0].sum() < mask[1].sum() == 16 and bool(mask[:, 0].all())
    assert torch.all(feats[~mask] == 0) and torch.isfinite(feats).all()
    # the same numbers as transformers itself gives
    tok = AutoTokenizer.from_pretrained(tiny_clip_dir)
    ref_model = CLIPTextModel.from_pretrained(tiny_clip_dir).eval()
    ids = tok(texts, padding="max_length", max_length=16, truncation=True, return_tensors="pt")
    with torch.no_grad():
        ref = ref_model(**ids).last_hidden_state
    assert torch.allclose(feats[mask], ref[ids["attention_mask"].bool()], atol=1e-5)
    again, _ = enc.encode(texts)
    assert torch.equal(again, feats)
    with pytest.raises(ConfigError, match=r"max_tokens must be in 2\.\.77"):
        get_language_encoder("clip", model=str(tiny_clip_dir), max_tokens=100)
    with pytest.raises(ConfigError, match="cannot load a CLIP text model"):
        get_language_encoder("clip", model=str(tmp_path / "nothing"), local_files_only=True)
    with pytest.raises(ConfigError, match="missing required argument model"):
        get_language_encoder("clip")


def test_clip_diffusers_layout(tiny_clip_dir, tmp_path):
    import shutil

    root = tmp_path / "pipe"
    shutil.copytree(tiny_clip_dir, root / "text_encoder")
    shutil.copytree(tiny_clip_dir, root / "tokenizer")
    enc = get_language_encoder("clip", model=str(root), max_tokens=8)
    assert enc.encode(["hi"])[0].shape == (1, 8, 32)
