"""The C kernels of the triplane (``dynarend_data/model/_triplane_c.c``) against torch.

Scatter-max: the same forward values and gradients as ``scatter_reduce``, bit for bit (ties, zero maxima, signed
zeros, NaN, empty cells), with 1 and 2 threads. Bilinear sampling: within float32 rounding of ``grid_sample``
(border padding, points outside the planes, plane edges), gradients included. A training step of the whole model
with torch's sampling and the C one."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from c_extensions import assert_built_and_fresh

from dynarend_data.model import kernels, triplane
from dynarend_data.model.kernels import TRIPLANE_KERNEL_ENV


def _bits(t: torch.Tensor) -> torch.Tensor:
    """The float32 values as int32 bit patterns (torch.equal calls -0 == 0 and NaN != NaN)."""
    return t.detach().contiguous().view(torch.int32)


def _run(kernel: str, feats: torch.Tensor, cell: torch.Tensor, valid: torch.Tensor, cells: int,
         grad: torch.Tensor, monkeypatch: pytest.MonkeyPatch) -> tuple[torch.Tensor, torch.Tensor]:
    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, kernel)
    x = feats.clone().requires_grad_(True)
    out = triplane._scatter_max(x, cell, valid, cells)
    out.backward(grad)
    assert x.grad is not None
    return out.detach(), x.grad


def test_the_extension_is_built_and_chosen_for_training(monkeypatch: pytest.MonkeyPatch) -> None:
    from dynarend_data.model import _triplane_c  # type: ignore[attr-defined]  # fails when the build is missing

    assert_built_and_fresh(_triplane_c, Path(kernels.__file__).with_name("_triplane_c.c"))
    monkeypatch.delenv(TRIPLANE_KERNEL_ENV, raising=False)
    x = torch.zeros(2, 3, requires_grad=True)
    assert kernels._scatter_wanted(x) is _triplane_c
    assert kernels._scatter_wanted(x.detach()) is None  # a forward alone stays in torch
    with torch.no_grad():
        assert kernels._scatter_wanted(x) is None
    assert kernels._scatter_wanted(x.double()) is None  # float32 only
    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, "c")
    assert kernels._scatter_wanted(x.detach()) is _triplane_c
    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, "torch")
    assert kernels._scatter_wanted(x) is None
    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, "fast")
    with pytest.raises(ValueError, match=f"{TRIPLANE_KERNEL_ENV}: expected 'auto', 'c' or 'torch', found 'fast'"):
        kernels._scatter_wanted(x)


@pytest.mark.parametrize(("seed", "threads"), [(0, 1), (1, 2), (2, 2)])
def test_c_equals_torch_bit_for_bit_with_ties_zeros_and_empty_cells(seed: int, threads: int,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)  # what the kernel is handed
    g = torch.Generator().manual_seed(seed)
    B, N, C, cells = 3, 700, 9, 40
    feats = torch.randn(B, N, C, generator=g)
    # ties: values from a small set, duplicated points, exact zeros and negative zeros
    feats[:, :200] = torch.randint(-2, 3, (B, 200, C), generator=g).float()
    feats[:, 200:260] = feats[:, 140:200]
    feats[:, 260:300] = -0.0
    feats[:, 300:320] = -torch.rand(B, 20, C, generator=g)  # negative maxima next to zeros
    cell = torch.randint(0, cells - 6, (B, N), generator=g)  # the last 5 cells stay empty
    cell[:, 260:320] = cells - 6  # a cell of zeros, negative zeros and negatives only: its maximum is a zero
    valid = torch.rand(B, N, generator=g) > 0.2
    grad = torch.randn(B, cells, C, generator=g)
    grad[0, :3] = 0.0
    o_t, g_t = _run("torch", feats, cell, valid, cells, grad, monkeypatch)
    o_c, g_c = _run("c", feats, cell, valid, cells, grad, monkeypatch)
    assert torch.equal(_bits(o_c), _bits(o_t))
    assert torch.equal(_bits(g_c), _bits(g_t))
    # the cases under test occur: maxima shared by several points (each gets a fraction of its cell's gradient),
    # maxima of exactly 0 (torch also counts the zero it scatters into) and empty cells
    idx = cell.unsqueeze(-1).expand(-1, -1, C)
    shared = valid.unsqueeze(-1) & (g_t != 0) & (g_t != grad.gather(1, idx))
    assert shared.sum() > 100, int(shared.sum())
    assert (valid.unsqueeze(-1) & (feats == 0) & (o_t.gather(1, idx) == 0)).any()
    assert (o_t[:, -5:] == 0).all()


def test_c_equals_torch_with_nan_features(monkeypatch: pytest.MonkeyPatch) -> None:
    feats = torch.tensor([[[1.0, 2.0], [float("nan"), 3.0], [0.5, float("nan")], [4.0, 1.0]]])
    cell = torch.tensor([[0, 0, 1, 1]])
    valid = torch.ones(1, 4, dtype=torch.bool)
    grad = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    o_t, g_t = _run("torch", feats, cell, valid, 2, grad, monkeypatch)
    o_c, g_c = _run("c", feats, cell, valid, 2, grad, monkeypatch)
    assert torch.equal(_bits(o_c), _bits(o_t)) and torch.equal(_bits(g_c), _bits(g_t))


def test_a_training_step_of_the_model_with_either_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    from .test_model import assert_one_step_close_with_either_kernel

    assert_one_step_close_with_either_kernel(TRIPLANE_KERNEL_ENV, monkeypatch)


def test_bad_buffers_are_refused() -> None:
    import numpy as np

    from dynarend_data.model import _triplane_c  # type: ignore[attr-defined]

    src, out, cnt = np.zeros((4, 3), np.float32), np.zeros((2, 3), np.float32), np.zeros((2, 3), np.float32)
    with pytest.raises(IndexError, match=r"index\[2\]: expected 0 <= index < 2, found 5"):
        _triplane_c.amax_forward(src, np.array([0, 1, 5, 0], np.int64), out, cnt, 3, 1)
    with pytest.raises(ValueError, match="src: expected 48 bytes, found 36"):
        _triplane_c.amax_forward(src[:3], np.array([0, 1, 1, 0], np.int64), out, cnt, 3, 1)
    with pytest.raises(ValueError, match="expected channels > 0 and threads >= 1, found 0 and 1"):
        _triplane_c.amax_forward(src, np.array([0, 1, 1, 0], np.int64), out, cnt, 0, 1)
    with pytest.raises(ValueError, match="grad: expected 24 bytes, found 12"):
        _triplane_c.amax_backward(src, np.array([0, 1, 1, 0], np.int64), out, cnt, out[:1], src.copy(), 3, 2)
    pts, planes = np.zeros((2, 5, 3), np.float32), np.zeros((2, 4, 4, 3), np.float32)
    with pytest.raises(ValueError, match="out: expected 120 bytes, found 60"):
        _triplane_c.sample(planes, planes, planes, pts, np.zeros((1, 5, 3), np.float32), 2, 4, 3, 1)
    with pytest.raises(ValueError, match="g_yz: expected 384 bytes, found 192"):
        g = np.zeros((2, 5, 3), np.float32)
        _triplane_c.sample_backward(pts, g, planes.copy(), planes.copy(), planes[:1].copy(), 2, 4, 3, 1)


def _planes(B: int, n: int, C: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three planes (B, C, n, n) that are views of channel-last tokens, as the model's are."""
    from dynarend_data.model.triplane import tokens_to_planes

    tok = torch.randn(B, 3 * n * n, C, generator=torch.Generator().manual_seed(seed))
    return tokens_to_planes(tok, n)


def _sample(kernel: str, planes: tuple[torch.Tensor, ...], pts: torch.Tensor, grad: torch.Tensor,
            monkeypatch: pytest.MonkeyPatch) -> list[torch.Tensor]:
    from dynarend_data.model.render import sample_triplane

    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, kernel)
    x = [p.detach().clone().requires_grad_(True) for p in planes]
    out = sample_triplane((x[0], x[1], x[2]), pts)
    out.backward(grad)
    return [out.detach()] + [p.grad for p in x if p.grad is not None]


@pytest.mark.parametrize(("n", "C", "threads"), [(16, 48, 2), (5, 7, 1), (2, 16, 2)])
def test_sampling_equals_grid_sample(n: int, C: int, threads: int, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    g = torch.Generator().manual_seed(n * C)
    B, P = 3, 400
    pts = torch.rand(B, P, 3, generator=g) * 2.4 - 1.2  # some outside [-1, 1]: border padding
    pts[0, :6] = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [0.0, 0.0, 0.0],
                               [1 - 1 / n, 1 / n, -1 / n], [2.0, -3.0, 1.0]])  # corners, cell edges, far outside
    planes = _planes(B, n, C, seed=1)
    grad = torch.randn(B, P, C, generator=g)
    got_t = _sample("torch", planes, pts, grad, monkeypatch)
    got_c = _sample("c", planes, pts, grad, monkeypatch)
    for name, t, c in zip(("features", "g_xy", "g_xz", "g_yz"), got_t, got_c):
        assert c.shape == t.shape, name
        torch.testing.assert_close(c, t, rtol=1e-5, atol=1e-5 * float(t.abs().max()), msg=name)


def test_sampling_falls_back_to_torch_where_it_does_not_apply(monkeypatch: pytest.MonkeyPatch) -> None:
    from dynarend_data.model.kernels import sample_planes

    monkeypatch.delenv(TRIPLANE_KERNEL_ENV, raising=False)
    planes = _planes(1, 4, 6, seed=0)
    pts = torch.zeros(1, 3, 3)
    assert sample_planes(planes, pts) is not None
    assert sample_planes(planes, pts.requires_grad_(True)) is None  # a gradient to the points: torch's
    assert sample_planes(tuple(p.double() for p in planes), pts.detach().double()) is None  # type: ignore[arg-type]
    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, "torch")
    assert sample_planes(planes, pts.detach()) is None


def test_nan_points_and_empty_batches_as_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    planes = _planes(1, 3, 4, seed=2)
    pts = torch.tensor([[[float("nan"), 0.2, -0.4], [0.1, float("nan"), float("inf")], [float("-inf"), 0.0, 0.5]]])
    from dynarend_data.model.render import sample_triplane

    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, "torch")
    ref = sample_triplane(planes, pts)  # forward only: torch 2.13's CPU grid_sample backward crashes on a NaN point
    got_c = _sample("c", planes, pts, torch.ones(1, 3, 4), monkeypatch)
    torch.testing.assert_close(got_c[0], ref, rtol=1e-6, atol=1e-6)  # a NaN clips to 0 as in torch
    for g in got_c[1:]:  # each point spreads weight 1 per channel over each plane
        assert torch.isfinite(g).all() and abs(float(g.sum()) - 3 * 4) < 1e-5
    from dynarend_data.model.kernels import sample_planes

    monkeypatch.setenv(TRIPLANE_KERNEL_ENV, "c")
    assert sample_planes(_planes(1, 3, 4, seed=0), torch.zeros(1, 0, 3)) is None  # empty: torch's op
