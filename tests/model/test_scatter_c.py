"""The C scatter-max of the triplane (``dynarend_data/model/_scatter_c.c``) against torch's ``scatter_reduce``:
the same forward values and the same gradients, bit for bit (ties, zero maxima, signed zeros, NaN, empty cells),
and the same training step of the whole model."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from dynarend_data.model import triplane
from dynarend_data.model.triplane import SCATTER_KERNEL_ENV

LO = torch.tensor([-0.3, -0.5, 0.6])
HI = torch.tensor([0.7, 0.5, 1.6])


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The float32 values as int32 bit patterns (torch.equal calls -0 == 0 and NaN != NaN)."""
    return t.detach().contiguous().view(torch.int32)


def _run(kernel: str, feats: torch.Tensor, cell: torch.Tensor, valid: torch.Tensor, cells: int,
         grad: torch.Tensor, monkeypatch: pytest.MonkeyPatch) -> tuple[torch.Tensor, torch.Tensor]:
    monkeypatch.setenv(SCATTER_KERNEL_ENV, kernel)
    x = feats.clone().requires_grad_(True)
    out = triplane._scatter_max(x, cell, valid, cells)
    out.backward(grad)
    assert x.grad is not None
    return out.detach(), x.grad


def test_the_extension_is_built_and_chosen_for_training(monkeypatch: pytest.MonkeyPatch) -> None:
    from dynarend_data.model import _scatter_c  # type: ignore[attr-defined]  # fails when the build is missing

    assert _scatter_c.VERSION == 1
    src = Path(triplane.__file__).with_name("_scatter_c.c")
    if (Path(triplane.__file__).parents[2] / ".git").exists():  # a source checkout (an editable install)
        assert Path(_scatter_c.__file__).stat().st_mtime >= src.stat().st_mtime, (
            f"{_scatter_c.__file__} is older than {src}: rebuild it with `.venv/bin/pip install -e . --no-deps`"
        )
    monkeypatch.delenv(SCATTER_KERNEL_ENV, raising=False)
    x = torch.zeros(2, 3, requires_grad=True)
    assert triplane._scatter_kernel(x) is _scatter_c
    assert triplane._scatter_kernel(x.detach()) is None  # a forward alone stays in torch
    with torch.no_grad():
        assert triplane._scatter_kernel(x) is None
    assert triplane._scatter_kernel(x.double()) is None  # float32 only
    monkeypatch.setenv(SCATTER_KERNEL_ENV, "c")
    assert triplane._scatter_kernel(x.detach()) is _scatter_c
    monkeypatch.setenv(SCATTER_KERNEL_ENV, "torch")
    assert triplane._scatter_kernel(x) is None
    monkeypatch.setenv(SCATTER_KERNEL_ENV, "fast")
    with pytest.raises(ValueError, match=f"{SCATTER_KERNEL_ENV}: expected 'auto', 'c' or 'torch', found 'fast'"):
        triplane._scatter_kernel(x)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_c_equals_torch_bit_for_bit_with_ties_zeros_and_empty_cells(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(seed)
    B, N, C, cells = 3, 700, 9, 40
    feats = torch.randn(B, N, C, generator=g)
    # ties: values from a small set, duplicated points, exact zeros and negative zeros
    feats[:, :200] = torch.randint(-2, 3, (B, 200, C), generator=g).float()
    feats[:, 200:260] = feats[:, 140:200]
    feats[:, 260:300] = -0.0
    feats[:, 300:320] = -torch.rand(B, 20, C, generator=g)  # negative maxima next to zeros
    cell = torch.randint(0, cells - 5, (B, N), generator=g)  # the last 5 cells stay empty
    valid = torch.rand(B, N, generator=g) > 0.2
    grad = torch.randn(B, cells, C, generator=g)
    grad[0, :3] = 0.0
    o_t, g_t = _run("torch", feats, cell, valid, cells, grad, monkeypatch)
    o_c, g_c = _run("c", feats, cell, valid, cells, grad, monkeypatch)
    assert torch.equal(_bits(o_c), _bits(o_t))
    assert torch.equal(_bits(g_c), _bits(g_t))
    tied = (g_t != 0) & (g_t.abs() < grad.abs().max())
    assert tied.any() and (o_t[:, -5:] == 0).all()  # the cases under test occur


def test_c_equals_torch_with_nan_features(monkeypatch: pytest.MonkeyPatch) -> None:
    feats = torch.tensor([[[1.0, 2.0], [float("nan"), 3.0], [0.5, float("nan")], [4.0, 1.0]]])
    cell = torch.tensor([[0, 0, 1, 1]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    grad = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    o_t, g_t = _run("torch", feats, cell, valid, 2, grad, monkeypatch)
    o_c, g_c = _run("c", feats, cell, valid, 2, grad, monkeypatch)
    assert torch.equal(_bits(o_c), _bits(o_t)) and torch.equal(_bits(g_c), _bits(g_t))


def test_a_training_step_of_the_model_is_the_same_with_either_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    from dynarend_data.model.config import model_config
    from dynarend_data.model.dynarend import DynaRend

    cfg = model_config("tiny", coarse_samples=8, fine_depth_samples=4, fine_uniform_samples=4)
    g = torch.Generator().manual_seed(0)
    B, N, R = 2, 500, 8
    pts = LO + torch.rand(B, N, 3, generator=g) * (HI - LO)
    origin = torch.tensor([1.2, 0.0, 1.5])
    dirs = LO + torch.rand(B, R, 3, generator=g) * (HI - LO) * 0.3 - origin
    batch = dict(points=pts, colors=torch.rand(B, N, 3, generator=g), point_valid=torch.rand(B, N, generator=g) > 0.1,
                 lang=torch.randn(B, 4, cfg.language_dim, generator=g), lang_valid=torch.ones(B, 4, dtype=torch.bool),
                 t_origins=origin.expand(B, R, 3), t_dirs=dirs, k_origins=origin.expand(B, R, 3), k_dirs=dirs,
                 proprio=torch.tensor([[1.0], [-1.0]]))
    grads = {}
    for kernel in ("torch", "c"):
        monkeypatch.setenv(SCATTER_KERNEL_ENV, kernel)
        torch.manual_seed(0)
        model = DynaRend(cfg)
        out = model(batch, mode="pretrain", generator=torch.Generator().manual_seed(1))
        loss = torch.stack([o.rgb.square().sum() + o.depth.sum() for br in ("t", "k") for o in out[br]
                            if o is not None]).sum()
        loss.backward()
        grads[kernel] = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    assert grads["c"].keys() == grads["torch"].keys() and "point_encoder.mlp.0.weight" in grads["c"]
    for name, gt in grads["torch"].items():
        assert torch.equal(_bits(grads["c"][name]), _bits(gt)), name


def test_bad_buffers_are_refused() -> None:
    import numpy as np

    from dynarend_data.model import _scatter_c  # type: ignore[attr-defined]

    src, out, cnt = np.zeros((4, 3), np.float32), np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32)
    with pytest.raises(IndexError, match=r"index\[2\]: expected 0 <= index < 2, found 5"):
        _scatter_c.amax_forward(src, np.array([0, 1, 5, 0], np.int64), out, cnt, 3)
    with pytest.raises(ValueError, match="src: expected 48 bytes, found 36"):
        _scatter_c.amax_forward(src[:3], np.array([0, 1, 1, 0], np.int64), out, cnt, 3)
    with pytest.raises(ValueError, match="channels: expected > 0, found 0"):
        _scatter_c.amax_forward(src, np.array([0, 1, 1, 0], np.int64), out, cnt, 0)
    with pytest.raises(ValueError, match="grad: expected 24 bytes, found 12"):
        _scatter_c.amax_backward(src, np.array([0, 1, 1, 0], np.int64), out, cnt, out[:1], src.copy(), 3)
