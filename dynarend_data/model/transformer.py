"""E_recon / E_pred: a pre-norm Transformer with SwiGLU, QK norm and a RoPE split in three for the x, y, z axes.

**3-axis RoPE** (M-RoPE style): the ``head_dim / 2`` rotary frequency pairs of each head are split into three
sections (as evenly as possible, x first); section ``a`` rotates by the token's voxel coordinate along axis ``a``
with its own frequency ladder ``theta^(-m / n_a)``, ``m = 0..n_a-1``. A plane token has two coordinates (its cell);
the pooled axis, which it spans entirely, is given the grid centre ``(n - 1) / 2``. Since an xy and an xz token can
then share all three coordinates, a learnable per-plane embedding is added to the tokens. Language tokens are not
rotated (position 0 on every axis). Rotation is the rotate-half form (GPT-NeoX / LLaMA) within each section.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 - the usual name
from torch import Tensor, nn

from dynarend_data.model.kernels import attention

__all__ = ["Attention", "Block", "Rope3", "SwiGLU", "TriplaneTransformer", "rope_sections", "triplane_positions"]


def rope_sections(head_dim: int) -> tuple[int, int, int]:
    """Frequency pairs per axis section: ``head_dim / 2`` split as evenly as possible, x, y, z."""
    pairs = head_dim // 2
    base, rem = divmod(pairs, 3)
    s = [base + (1 if a < rem else 0) for a in range(3)]
    return s[0], s[1], s[2]


def triplane_positions(n: int) -> Tensor:
    """Voxel coordinates ``(3 n^2, 3) float32`` of the triplane tokens (pooled axis at the centre)."""
    r = torch.arange(n, dtype=torch.float32)
    a, b = torch.meshgrid(r, r, indexing="ij")
    a, b = a.reshape(-1), b.reshape(-1)
    c = torch.full_like(a, (n - 1) / 2.0)
    return torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, b], -1), torch.stack([c, a, b], -1)])


class Rope3(nn.Module):
    """Rotary embedding with three axis sections; ``forward(x (B, H, T, hd), pos (T, 3))``."""

    inv_freq: Tensor

    def __init__(self, head_dim: int, theta: float) -> None:
        super().__init__()
        self.sections = rope_sections(head_dim)
        freqs = [theta ** (-torch.arange(n, dtype=torch.float64) / n) for n in self.sections]
        self.register_buffer("inv_freq", torch.cat(freqs).float(), persistent=False)
        self.axis = [a for a, n in enumerate(self.sections) for _ in range(n)]

    def angles(self, pos: Tensor) -> tuple[Tensor, Tensor]:
        """``cos, sin`` of shape ``(T, hd / 2)`` for positions ``(T, 3)``."""
        ang = pos[:, self.axis].to(self.inv_freq.dtype) * self.inv_freq
        return ang.cos(), ang.sin()

    @staticmethod
    def rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        """Rotate ``x (..., T, hd)`` by ``cos, sin (T, hd/2)`` (rotate-half)."""
        x1, x2 = x.chunk(2, dim=-1)
        c, s = cos.to(x.dtype), sin.to(x.dtype)
        return torch.cat([x1 * c - x2 * s, x2 * c + x1 * s], dim=-1)


class SwiGLU(nn.Module):
    """``w2(silu(w1 x) * w3 x)``, hidden width ``hidden``."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__()
        self.w1 = nn.Linear(dim, hidden)
        self.w3 = nn.Linear(dim, hidden)
        self.w2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        """Apply the gated MLP."""
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class Attention(nn.Module):
    """Multi-head self-attention with QK norm (RMSNorm per head) and 3-axis RoPE on the first ``T_rope`` tokens."""

    def __init__(self, dim: int, heads: int, *, qk_norm: bool, theta: float) -> None:
        super().__init__()
        self.heads = heads
        self.hd = dim // heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.q_norm: nn.Module = nn.RMSNorm(self.hd) if qk_norm else nn.Identity()
        self.k_norm: nn.Module = nn.RMSNorm(self.hd) if qk_norm else nn.Identity()

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor], key_mask: Tensor | None) -> Tensor:
        """``x (B, T, C)``; ``rope`` = cos, sin ``(T, hd/2)``; ``key_mask (B, T) bool`` (True = attend)."""
        B, T, C = x.shape
        q, k, v = self.qkv(x).reshape(B, T, 3, self.heads, self.hd).permute(2, 0, 3, 1, 4)
        q, k = self.q_norm(q), self.k_norm(k)
        cos, sin = rope
        q, k = Rope3.rotate(q, cos, sin), Rope3.rotate(k, cos, sin)
        o = attention(q, k, v, key_mask)  # C on the CPU for narrow heads, else torch's SDPA (model/kernels.py)
        return self.proj(o.transpose(1, 2).reshape(B, T, C))


class Block(nn.Module):
    """Pre-norm Transformer block: ``x + attn(ln(x))``, ``x + swiglu(ln(x))``."""

    def __init__(self, dim: int, heads: int, mlp_hidden: int, *, qk_norm: bool, theta: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, qk_norm=qk_norm, theta=theta)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = SwiGLU(dim, mlp_hidden)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor], key_mask: Tensor | None) -> Tensor:
        """Apply the block."""
        x = x + self.attn(self.norm1(x), rope, key_mask)
        return x + self.mlp(self.norm2(x))


class TriplaneTransformer(nn.Module):
    """One of E_recon / E_pred: ``[triplane tokens; projected language tokens]`` -> blocks -> norm -> triplane.

    Args:
        dim: width. depth: blocks. heads: attention heads. mlp_hidden: SwiGLU hidden width.
        lang_dim: width of the language tokens (projected to ``dim``).
        grid: triplane resolution (for the token positions).
        qk_norm: QK norm. theta: RoPE base.
    """

    positions: Tensor

    def __init__(self, dim: int, depth: int, heads: int, mlp_hidden: int, lang_dim: int, grid: int, *,
                 qk_norm: bool, theta: float) -> None:
        super().__init__()
        self.lang_proj = nn.Linear(lang_dim, dim)
        self.rope = Rope3(dim // heads, theta)
        self.blocks = nn.ModuleList(Block(dim, heads, mlp_hidden, qk_norm=qk_norm, theta=theta)
                                    for _ in range(depth))
        self.norm = nn.LayerNorm(dim)
        self.register_buffer("positions", triplane_positions(grid), persistent=False)

    def forward(self, tokens: Tensor, lang: Tensor, lang_valid: Tensor) -> Tensor:
        """``tokens (B, T, C)``, ``lang (B, L, lang_dim)``, ``lang_valid (B, L) bool`` -> ``(B, T, C)``."""
        B, T, _ = tokens.shape
        L = lang.shape[1]
        x = torch.cat([tokens, self.lang_proj(lang.to(tokens.dtype))], dim=1)
        pos = torch.cat([self.positions, self.positions.new_zeros(L, 3)])
        rope = self.rope.angles(pos)
        keep = torch.cat([lang_valid.new_ones(B, T), lang_valid], dim=1)
        for blk in self.blocks:
            x = blk(x, rope, keep)
        return self.norm(x[:, :T])
