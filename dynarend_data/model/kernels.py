"""The model's CPU kernels in C: the triplane's scatter-max and bilinear sampling, and the Transformer's attention.

Two C extensions (optional setuptools ext-modules, built by ``pip install``) replace torch ops where torch's CPU
code is slow for the tiny preset's shapes (profiles in BENCHMARKS.md, Trainer speed); together they make a tiny
training step about 0.6x as long on 2 cores:

* ``_triplane_c``
    * ``scatter_amax``: ``zeros(rows, C).scatter_reduce(0, index, src, "amax", include_self=False)``. torch's
      backward of it runs eight passes over the points; the C one gives the same values and gradients bit for bit
      (ties are shared as torch shares them), in a sixth of the time. Used for float32 CPU tensors that need a
      gradient.
    * ``sample_planes``: the bilinear sampling of the three planes at the ray samples, summed (``grid_sample``,
      border padding, ``align_corners=False``), on the tokens' channel-last layout; torch's CPU backward of
      ``grid_sample`` scatters one channel at a time. Not bit for bit (another summation order).
* ``_attention_c``: ``scaled_dot_product_attention(q, k, v, key_mask)`` at head widths up to
  :data:`ATTENTION_MAX_HEAD_DIM`, where torch's flash kernel spends its time in GEMM calls whose inner dimension is
  the head width. Not bit for bit: another summation order and exp.

``tests/model/test_triplane_c.py`` and ``test_attention_c.py`` check each against torch (and float64). The kernels
run on ``torch.get_num_threads()`` threads of torch's own OpenMP runtime: built with ``-fopenmp`` but not linked to
a runtime, the extensions bind to the one torch has loaded (this module imports torch first), with the GIL
released. Python threads were tried first: torch's OpenMP workers, spinning after each op, took their core, and a
2-thread training step got no faster at all.

Each extension has an environment variable, ``auto`` (the default: C where it applies and is built), ``c`` (C where
it applies; an error if it is not built) or ``torch``: :data:`TRIPLANE_KERNEL_ENV`, :data:`ATTENTION_KERNEL_ENV`.
CUDA tensors, other dtypes and an install without the extensions always take torch's ops.
"""

from __future__ import annotations

import importlib
import os
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from torch import Tensor

__all__ = ["ATTENTION_KERNEL_ENV", "ATTENTION_MAX_HEAD_DIM", "TRIPLANE_KERNEL_ENV", "attention", "c_kernel",
           "sample_planes", "scatter_amax"]

#: Environment variable choosing the triplane kernels, scatter-max and sampling (``auto``, ``c`` or ``torch``).
TRIPLANE_KERNEL_ENV = "DYNAREND_TRIPLANE_KERNEL"
#: Environment variable choosing the attention kernel (``auto``, ``c`` or ``torch``).
ATTENTION_KERNEL_ENV = "DYNAREND_ATTENTION_KERNEL"
#: Widest head the C attention takes; wider heads (the paper preset's 64) run torch's flash kernel, whose GEMMs are
#: efficient there.
ATTENTION_MAX_HEAD_DIM = 32


def _choice(env: str) -> str:
    """The word in ``env``: ``auto`` (also when unset or empty), ``c`` or ``torch``; ValueError for another."""
    choice = os.environ.get(env, "auto").strip().lower() or "auto"
    if choice not in ("auto", "c", "torch"):
        raise ValueError(f"{env}: expected 'auto', 'c' or 'torch', found {choice!r}")
    return choice


def c_kernel(env: str, module: str, *, applies: bool = True) -> Any:
    """The C extension ``dynarend_data.model.<module>``, or None for torch's op.

    None when ``env`` says ``torch``, when the op's inputs are not ones the kernel takes (``applies`` False: CUDA,
    another dtype), or (under ``auto``) when the extension is not built.

    Raises:
        ValueError: ``env`` holds another word.
        ImportError: ``env`` says ``c``, the kernel applies, and the extension is not built.
    """
    choice = _choice(env)
    if choice == "torch" or not applies:
        return None
    try:
        return importlib.import_module(f"dynarend_data.model.{module}")
    except ImportError as err:
        if choice == "c":
            raise ImportError(f"{env}=c: the C extension dynarend_data.model.{module} is not built ({err}); "
                              "reinstall with `pip install -e .` (needs a C compiler)") from err
        return None


# ------------------------------------------------------------------------------------------------ scatter-max
class _ScatterAmaxC(torch.autograd.Function):
    """``zeros(rows, C).scatter_reduce(0, index, src, "amax", include_self=False)`` and its gradient, in C."""

    @staticmethod
    def forward(ctx: Any, src: Tensor, index: Tensor, rows: int, kernel: Any) -> Tensor:
        src, index = src.detach().contiguous(), index.contiguous()
        C = src.shape[1]
        out, cnt = src.new_empty(rows, C), src.new_empty(rows, C)
        kernel.amax_forward(src.numpy(), index.numpy(), out.numpy(), cnt.numpy(), C, torch.get_num_threads())
        ctx.save_for_backward(src, index, out, cnt)
        ctx.kernel = kernel
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, None, None, None]:
        src, index, out, cnt = ctx.saved_tensors
        g_src = torch.empty_like(src)
        ctx.kernel.amax_backward(src.numpy(), index.numpy(), out.numpy(), cnt.numpy(),
                                 grad.detach().contiguous().numpy(), g_src.numpy(), src.shape[1],
                                 torch.get_num_threads())
        return g_src, None, None, None


def _scatter_wanted(src: Tensor) -> Any:
    """The C scatter module for ``src`` (float32 on the CPU; under ``auto`` only when a gradient is needed)."""
    applies = src.device.type == "cpu" and src.dtype == torch.float32
    if applies and _choice(TRIPLANE_KERNEL_ENV) == "auto" and not (src.requires_grad and torch.is_grad_enabled()):
        applies = False  # a forward alone: torch's single pass is as fast
    return c_kernel(TRIPLANE_KERNEL_ENV, "_triplane_c", applies=applies)


def scatter_amax(src: Tensor, index: Tensor, rows: int) -> Tensor:
    """Row-wise scatter-max: ``out[m] = max(src[n] for index[n] == m)``; rows no index reaches are 0.

    Args:
        src: ``(N, C)`` values.
        index: ``(N,) int64`` rows in ``[0, rows)``.
        rows: rows of the output.

    Returns:
        ``(rows, C)``; the same values and gradient as ``torch.Tensor.scatter_reduce(..., "amax",
        include_self=False)`` on zeros, which runs where the C kernel does not.
    """
    kernel = _scatter_wanted(src)
    if kernel is not None:
        out: Tensor = _ScatterAmaxC.apply(src, index, rows, kernel)
        return out
    C = src.shape[1]
    return src.new_zeros(rows, C).scatter_reduce(0, index.reshape(-1, 1).expand(-1, C), src, reduce="amax",
                                                 include_self=False)


# ------------------------------------------------------------------------------------------- plane sampling
class _SamplePlanesC(torch.autograd.Function):
    """The three channel-last planes ``(B, n, n, C)`` sampled at points ``(B, P, 3)``, summed, in C."""

    @staticmethod
    def forward(ctx: Any, f_xy: Tensor, f_xz: Tensor, f_yz: Tensor, points: Tensor, kernel: Any) -> Tensor:
        planes = [p.detach().contiguous() for p in (f_xy, f_xz, f_yz)]
        pts = points.detach().contiguous()
        B, n, _, C = planes[0].shape
        out = pts.new_empty(B, pts.shape[1], C)
        kernel.sample(*(p.numpy() for p in planes), pts.numpy(), out.numpy(), B, n, C, torch.get_num_threads())
        ctx.save_for_backward(pts)
        ctx.kernel, ctx.shape = kernel, (B, n, C)
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, Tensor, None, None]:
        (pts,) = ctx.saved_tensors
        B, n, C = ctx.shape
        g = [pts.new_empty(B, n, n, C) for _ in range(3)]
        ctx.kernel.sample_backward(pts.numpy(), grad.detach().contiguous().numpy(), *(x.numpy() for x in g), B, n, C,
                                   torch.get_num_threads())
        return g[0], g[1], g[2], None, None


def sample_planes(planes: tuple[Tensor, Tensor, Tensor], xyz_norm: Tensor) -> Tensor | None:
    """The C sampling of :func:`~dynarend_data.model.render.sample_triplane`, or None where it does not apply.

    Args:
        planes: ``(B, C, n, n)`` x 3 (xy, xz, yz), float32 on the CPU; views of the tokens (channel-last) are read
            without a copy.
        xyz_norm: ``(B, P, 3)`` points in ``[-1, 1]^3``; no gradient flows to them.
    """
    f_xy = planes[0]
    applies = f_xy.device.type == "cpu" and all(p.dtype == torch.float32 and p.shape == f_xy.shape for p in planes) \
        and xyz_norm.dtype == torch.float32 and not xyz_norm.requires_grad and f_xy.shape[2] == f_xy.shape[3] \
        and f_xy.numel() > 0 and xyz_norm.numel() > 0 and xyz_norm.shape[0] == f_xy.shape[0]
    kernel = c_kernel(TRIPLANE_KERNEL_ENV, "_triplane_c", applies=applies)
    if kernel is None:
        return None
    cl = [p.permute(0, 2, 3, 1) for p in planes]  # (B, n, n, C): the tokens' layout
    out: Tensor = _SamplePlanesC.apply(cl[0], cl[1], cl[2], xyz_norm, kernel)
    return out


# -------------------------------------------------------------------------------------------------- attention
class _AttentionC(torch.autograd.Function):
    """``softmax(q k^T / sqrt(D) + mask) v`` with a key mask, and its gradient, in C (``_attention_c.c``)."""

    @staticmethod
    def forward(ctx: Any, q: Tensor, k: Tensor, v: Tensor, key_mask: Tensor, kernel: Any) -> Tensor:
        q, k, v = (t.detach().contiguous() for t in (q, k, v))
        B, H, T, D = q.shape
        km = key_mask.to(torch.uint8).contiguous()
        out, lse = torch.empty_like(q), q.new_empty(B, H, T)
        scale = D**-0.5
        arrays = (q.numpy(), k.numpy(), v.numpy(), km.numpy(), out.numpy(), lse.numpy())
        kernel.forward(*arrays, B, H, T, D, scale, 0, B * H, torch.get_num_threads())
        ctx.save_for_backward(q, k, v, km, out, lse)
        ctx.kernel, ctx.scale = kernel, scale
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, Tensor, None, None]:
        q, k, v, km, out, lse = ctx.saved_tensors
        B, H, T, D = q.shape
        dq, dk, dv = torch.empty_like(q), torch.empty_like(k), torch.empty_like(v)
        g = grad.detach().contiguous()
        arrays = (q.numpy(), k.numpy(), v.numpy(), km.numpy(), out.numpy(), lse.numpy(), g.numpy(), dq.numpy(),
                  dk.numpy(), dv.numpy())
        ctx.kernel.backward(*arrays, B, H, T, D, ctx.scale, 0, B * H, torch.get_num_threads())
        return dq, dk, dv, None, None


def attention(q: Tensor, k: Tensor, v: Tensor, key_mask: Tensor | None) -> Tensor:
    """Self-attention ``(B, H, T, D)`` with an optional key mask ``(B, T) bool`` (True = attend).

    The C kernel for float32 CPU tensors with ``D <= ATTENTION_MAX_HEAD_DIM`` (see the module docstring), else
    ``torch.nn.functional.scaled_dot_product_attention``.
    """
    B, _, T, D = q.shape
    applies = q.device.type == "cpu" and q.dtype == k.dtype == v.dtype == torch.float32 \
        and D <= ATTENTION_MAX_HEAD_DIM and q.numel() > 0 and q.shape == k.shape == v.shape
    kernel = c_kernel(ATTENTION_KERNEL_ENV, "_attention_c", applies=applies)
    if kernel is not None:
        km = key_mask if key_mask is not None else torch.ones(B, T, dtype=torch.bool)
        out: Tensor = _AttentionC.apply(q, k, v, km, kernel)
        return out
    mask = None if key_mask is None else key_mask[:, None, None, :]
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
