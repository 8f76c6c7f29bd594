"""Feature teachers: dinov2 (a tiny model) and radio (a stand-in torch.hub checkout)."""

from __future__ import annotations

import textwrap

import numpy as np
import pytest
import torch

from dynarend_data.augment.features import FeatureTeacher
from dynarend_data.errors import ConfigError
from dynarend_data.plugins import get_feature_teacher


def test_dinov2_patch_features(tiny_dinov2_dir):
    from transformers import Dinov2Model

    t = get_feature_teacher("dinov2", model=str(tiny_dinov2_dir), resolution=56, batch_size=2)
    assert isinstance(t, FeatureTeacher)
    images = np.random.default_rng(0).integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    f = t.features(images)
    assert f.shape == (3, 4, 4, 32) and f.dtype == np.float16 and np.isfinite(f).all()
    assert np.array_equal(f, t.features(images))
    # the patch tokens transformers gives, on the same normalised input
    x = torch.nn.functional.interpolate(torch.from_numpy(images).permute(0, 3, 1, 2).float() / 255, size=(56, 56),
                                        mode="bicubic", antialias=True).clamp(0, 1)
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    x = (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)
    with torch.no_grad():
        ref = Dinov2Model.from_pretrained(tiny_dinov2_dir).eval()(pixel_values=x).last_hidden_state[:, 1:]
    np.testing.assert_allclose(f.astype(np.float32), ref.reshape(3, 4, 4, 32).numpy(), atol=2e-2)
    bigger = get_feature_teacher("dinov2", model=str(tiny_dinov2_dir), resolution=112, normalize=True)
    g = bigger.features(images[:1])
    assert g.shape == (1, 8, 8, 32)
    np.testing.assert_allclose(np.linalg.norm(g.astype(np.float32), axis=-1), 1, atol=1e-2)
    with pytest.raises(ConfigError, match="multiple of the patch size 14"):
        get_feature_teacher("dinov2", model=str(tiny_dinov2_dir), resolution=60)


HUBCONF = '''
import torch
dependencies = ["torch"]


class _Radio(torch.nn.Module):
    patch_size = 16

    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.proj = torch.nn.Conv2d(3, 24, 16, stride=16)

    def forward(self, x):
        assert 0 <= float(x.min()) and float(x.max()) <= 1  # RADIO takes [0, 1] RGB
        f = self.proj(x)
        return f.mean((2, 3)), f.flatten(2).transpose(1, 2)


def radio_model(version="", progress=True, **kwargs):
    state = torch.load(version)
    m = _Radio()
    m.load_state_dict(state)
    return m
'''


def test_radio_from_local_hub_checkout(tmp_path):
    with pytest.raises(ConfigError, match=r"needs repo=DIR.*NVlabs/RADIO.*missing: repo, version"):
        get_feature_teacher("radio")
    repo = tmp_path / "RADIO"
    repo.mkdir()
    with pytest.raises(ConfigError, match=r"has no hubconf\.py"):
        get_feature_teacher("radio", repo=str(repo), version=str(tmp_path / "w.pth.tar"))
    (repo / "hubconf.py").write_text(textwrap.dedent(HUBCONF))
    with pytest.raises(ConfigError, match="does not exist"):
        get_feature_teacher("radio", repo=str(repo), version=str(tmp_path / "w.pth.tar"))
    torch.manual_seed(1)
    torch.save(torch.nn.Conv2d(3, 24, 16, stride=16).state_dict() | {}, tmp_path / "w.pth.tar")
    state = torch.load(tmp_path / "w.pth.tar")
    torch.save({f"proj.{k}": v for k, v in state.items()}, tmp_path / "w.pth.tar")
    t = get_feature_teacher("radio", repo=str(repo), version=str(tmp_path / "w.pth.tar"), resolution=64)
    assert isinstance(t, FeatureTeacher)
    f = t.features(np.zeros((2, 64, 64, 3), np.uint8) + 100)
    assert f.shape == (2, 4, 4, 24) and f.dtype == np.float16
    # constant image: every patch the same
    assert np.allclose(f, f[:, :1, :1], atol=1e-3)
