"""Gemma's transformer blocks, small (Gemma Team 2024, https://arxiv.org/abs/2403.08295):
RMSNorm before each sub-layer, a gated-GeLU feed-forward network, rotary position
embeddings and multi-query attention (many query heads, one key/value head).

PhysiFlow's System 1 is "a lightweight Gemma-based latent flow-matching model"; this module
is the Gemma part, built bottom-up as the paper describes it:

    h = x + Attn(RMSNorm(x))          Attn: Q from H heads, K and V from one, RoPE on Q and K
    y = h + MLP(RMSNorm(h))           MLP(x) = W_down (GeLU(W_gate x) * W_up x)
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F


class RMSNorm(nn.Module):
    """x / sqrt(mean(x^2) + eps) * (1 + w): Gemma's norm, its scale stored as an offset
    from 1 so that a zero-initialised weight is the identity scale."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        x = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps)
        return x * (1.0 + self.weight)


def rope_angles(positions: Tensor, dim: int, base: float = 10_000.0) -> tuple[Tensor, Tensor]:
    """(cos, sin) [T, dim / 2] of RoPE's rotation angles p * base^(-2i / dim) (Su et al. 2021,
    https://arxiv.org/abs/2104.09864); ``positions`` [T] may be fractional."""
    if dim % 2:
        raise ValueError(f"RoPE needs an even head width, got {dim}")
    freqs = base ** (-torch.arange(0, dim, 2, dtype=torch.float32, device=positions.device) / dim)
    angles = positions.float()[:, None] * freqs
    return angles.cos(), angles.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate each pair (x_2i, x_2i+1) of x [..., T, dim] by its position's angle. Then
    <rope(q, m), rope(k, n)> depends on m - n only: attention sees relative positions."""
    x1, x2 = x[..., 0::2], x[..., 1::2]
    out = torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
    return out.flatten(-2)


class MultiQueryAttention(nn.Module):
    """``heads`` query heads sharing one key and one value head (Shazeer 2019,
    https://arxiv.org/abs/1911.02150, as Gemma-2B uses): the key/value cache is ``heads``
    times smaller. RoPE on queries and keys; ``mask`` [.., T, T] True where a query may
    look (None: everywhere)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.head_dim = dim // heads
        self.q = nn.Linear(dim, heads * self.head_dim, bias=False)
        self.kv = nn.Linear(dim, 2 * self.head_dim, bias=False)
        self.out = nn.Linear(heads * self.head_dim, dim, bias=False)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor | None = None) -> Tensor:
        b, t, _ = x.shape
        q = self.q(x).view(b, t, self.heads, self.head_dim).transpose(1, 2)  # [B, H, T, d]
        k, v = self.kv(x).view(b, t, 2, 1, self.head_dim).unbind(2)  # [B, T, 1, d] each
        k, v = k.transpose(1, 2), v.transpose(1, 2)  # [B, 1, T, d]: shared by every head
        q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
        k, v = k.expand(b, self.heads, t, self.head_dim), v.expand(b, self.heads, t, self.head_dim)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        return self.out(y.transpose(1, 2).reshape(b, t, -1))


class GatedGeluMLP(nn.Module):
    """W_down (GeLU(W_gate x) * W_up x): Gemma's feed-forward network (GeGLU, Shazeer 2020,
    https://arxiv.org/abs/2002.05202)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.gate = nn.Linear(dim, hidden, bias=False)
        self.up = nn.Linear(dim, hidden, bias=False)
        self.down = nn.Linear(hidden, dim, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down(F.gelu(self.gate(x), approximate="tanh") * self.up(x))


class GemmaBlock(nn.Module):
    """Pre-norm residual block: x + Attn(RMSNorm(x)), then + MLP(RMSNorm(.))."""

    def __init__(self, dim: int, heads: int, mlp_mult: int = 4):
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = MultiQueryAttention(dim, heads)
        self.norm2 = RMSNorm(dim)
        self.mlp = GatedGeluMLP(dim, mlp_mult * dim)

    def forward(self, x: Tensor, cos: Tensor, sin: Tensor, mask: Tensor | None = None) -> Tensor:
        x = x + self.attn(self.norm1(x), cos, sin, mask)
        return x + self.mlp(self.norm2(x))


class GemmaStack(nn.Module):
    """``depth`` Gemma blocks over a token sequence [B, T, dim] with RoPE positions 0..T-1
    and a final RMSNorm. The attention mask [T, T] (True: may attend) is ``mask`` if given,
    else causal (decoder-only: each token sees those before it) or, with ``causal=False``,
    none."""

    def __init__(self, dim: int, heads: int, depth: int, causal: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} must be divisible by heads {heads}")
        self.blocks = nn.ModuleList(GemmaBlock(dim, heads) for _ in range(depth))
        self.norm = RMSNorm(dim)
        self.causal, self.head_dim = causal, dim // heads

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        t = x.shape[1]
        cos, sin = rope_angles(torch.arange(t, device=x.device), self.head_dim)
        if mask is None and self.causal:
            mask = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()
        for blk in self.blocks:
            x = blk(x, cos, sin, mask)
        return self.norm(x)
