"""The C attention (``dynarend_data/model/_attention_c.c``) against a float64 reference and torch's SDPA: output and
gradients within torch's own float32 error, key masks, padding of the keys to 16, every key masked, thread counts,
and a training step of the whole model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from c_extensions import assert_built_and_fresh

from dynarend_data.model import kernels
from dynarend_data.model.kernels import ATTENTION_KERNEL_ENV, ATTENTION_MAX_HEAD_DIM


def _attend(kernel: str, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None,
            grad: torch.Tensor, monkeypatch: pytest.MonkeyPatch) -> list[torch.Tensor]:
    monkeypatch.setenv(ATTENTION_KERNEL_ENV, kernel)
    x = [t.clone().requires_grad_(True) for t in (q, k, v)]
    out = kernels.attention(x[0], x[1], x[2], mask)
    out.backward(grad)
    return [out.detach()] + [t.grad for t in x if t.grad is not None]


def _reference(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None,
               grad: torch.Tensor) -> list[torch.Tensor]:
    x = [t.double().requires_grad_(True) for t in (q, k, v)]
    out = F.scaled_dot_product_attention(*x, attn_mask=None if mask is None else mask[:, None, None, :])
    out.backward(grad.double())
    return [out.detach()] + [t.grad for t in x if t.grad is not None]


def _case(B: int, H: int, T: int, D: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    q, k, v, grad = (torch.randn(B, H, T, D, generator=g) for _ in range(4))
    return q * 2.0, k * 2.0, v, grad  # sharper softmax rows than unit scores


def test_the_extension_is_built_and_chosen_for_narrow_heads(monkeypatch: pytest.MonkeyPatch) -> None:
    from dynarend_data.model import _attention_c  # type: ignore[attr-defined]  # fails when the build is missing

    assert_built_and_fresh(_attention_c, Path(kernels.__file__).with_name("_attention_c.c"))
    monkeypatch.delenv(ATTENTION_KERNEL_ENV, raising=False)
    assert kernels.c_kernel(ATTENTION_KERNEL_ENV, "_attention_c") is _attention_c
    calls = []
    monkeypatch.setattr(kernels._AttentionC, "apply", lambda *a: calls.append(a) or a[0])
    x = torch.zeros(1, 2, 5, 12)
    kernels.attention(x, x, x, None)
    assert len(calls) == 1
    kernels.attention(x.double(), x.double(), x.double(), None)  # float64: torch
    w = torch.zeros(1, 1, 5, 2 * ATTENTION_MAX_HEAD_DIM)
    kernels.attention(w, w, w, None)  # the paper preset's 64-wide heads: torch's flash kernel
    assert len(calls) == 1
    monkeypatch.setenv(ATTENTION_KERNEL_ENV, "torch")
    kernels.attention(x, x, x, None)
    assert len(calls) == 1
    monkeypatch.setenv(ATTENTION_KERNEL_ENV, "fast")
    with pytest.raises(ValueError, match=f"{ATTENTION_KERNEL_ENV}: expected 'auto', 'c' or 'torch', found 'fast'"):
        kernels.attention(x, x, x, None)


@pytest.mark.parametrize(("B", "H", "T", "D"), [(2, 3, 37, 12), (1, 2, 130, 6), (2, 1, 64, 16), (1, 2, 50, 32),
                                                  (3, 4, 776, 12)])
def test_c_is_as_close_to_float64_as_torch_is(B: int, H: int, T: int, D: int, monkeypatch: pytest.MonkeyPatch) -> None:
    q, k, v, grad = _case(B, H, T, D, seed=T + D)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[0, -5:] = False  # padded language tokens
    if B > 1:
        mask[1, ::3] = False
    ref = _reference(q, k, v, mask, grad)
    got_t = _attend("torch", q, k, v, mask, grad, monkeypatch)
    got_c = _attend("c", q, k, v, mask, grad, monkeypatch)
    for name, r, t, c in zip(("out", "dq", "dk", "dv"), ref, got_t, got_c):
        scale = float(r.abs().max())
        err_t = float((t.double() - r).abs().max())
        err_c = float((c.double() - r).abs().max())
        assert err_c <= max(4 * err_t, 1e-6 * scale), (name, err_c, err_t, scale)
        assert err_c < 1e-5 * scale, (name, err_c, scale)
    # masked keys get no gradient, as in torch
    assert (got_c[2][0, :, -5:] == 0).all() and (got_c[3][0, :, -5:] == 0).all()


def test_every_key_masked_gives_zero_as_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    q, k, v, grad = _case(2, 2, 20, 12, seed=3)
    mask = torch.ones(2, 20, dtype=torch.bool)
    mask[1] = False
    got_t = _attend("torch", q, k, v, mask, grad, monkeypatch)
    got_c = _attend("c", q, k, v, mask, grad, monkeypatch)
    assert (got_t[0][1] == 0).all() and (got_c[0][1] == 0).all()
    for t, c in zip(got_t, got_c):
        assert torch.isfinite(c).all()
        torch.testing.assert_close(c, t, rtol=1e-4, atol=1e-5)


def test_threads_give_the_same_bits_and_runs_repeat(monkeypatch: pytest.MonkeyPatch) -> None:
    q, k, v, grad = _case(2, 3, 100, 12, seed=5)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _attend("c", q, k, v, None, grad, monkeypatch)
        torch.set_num_threads(2)
        two = _attend("c", q, k, v, None, grad, monkeypatch)
        again = _attend("c", q, k, v, None, grad, monkeypatch)
    finally:
        torch.set_num_threads(threads)
    for a, b, c in zip(one, two, again):
        assert torch.equal(a, b) and torch.equal(b, c)


def test_a_training_step_of_the_model_is_close_with_either_kernel(monkeypatch: pytest.MonkeyPatch) -> None:
    from .test_model import assert_one_step_close_with_either_kernel

    assert_one_step_close_with_either_kernel(ATTENTION_KERNEL_ENV, monkeypatch)


def test_bad_buffers_are_refused() -> None:
    from dynarend_data.model import _attention_c  # type: ignore[attr-defined]

    x = np.zeros((1, 1, 4, 6), np.float32)
    m, lse = np.ones((1, 4), np.uint8), np.zeros((1, 1, 4), np.float32)
    with pytest.raises(ValueError, match="q: expected 96 bytes, found 72"):
        _attention_c.forward(x[:, :, :3], x, x, m, x.copy(), lse, 1, 1, 4, 6, 0.4, 0, 1, 1)
    with pytest.raises(ValueError, match="found B 1, H 1, T 4, D 6, p0 0, p1 2, threads 1"):
        _attention_c.forward(x, x, x, m, x.copy(), lse, 1, 1, 4, 6, 0.4, 0, 2, 1)
    with pytest.raises(ValueError, match="threads 0"):
        _attention_c.backward(x, x, x, m, x, lse, x, x.copy(), x.copy(), x.copy(), 1, 1, 4, 6, 0.4, 0, 1, 0)


def test_nan_propagates_and_empty_batches_fall_back_as_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    q, k, v, grad = _case(1, 2, 5, 12, seed=7)
    k[0, 0, 3, 0] = float("nan")  # one key of one head
    got_t = _attend("torch", q, k, v, None, grad, monkeypatch)[0]
    got_c = _attend("c", q, k, v, None, grad, monkeypatch)[0]
    assert torch.equal(torch.isnan(got_c), torch.isnan(got_t)) and torch.isnan(got_c[0, 0]).all()
    torch.testing.assert_close(got_c[0, 1], got_t[0, 1], rtol=1e-5, atol=1e-6)
    e = torch.zeros(0, 2, 5, 12)
    monkeypatch.setenv(ATTENTION_KERNEL_ENV, "c")
    assert kernels.attention(e, e, e, None).shape == (0, 2, 5, 12)
