"""Transformer pieces, built bottom-up (text §4.1): multi-head self-attention, a ReLU
feed-forward network, Add & Norm, and sinusoidal embeddings."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F


def sinusoidal(positions: Tensor, dim: int, max_period: float = 10_000.0) -> Tensor:
    """PE(p, 2i) = sin(p / max_period^(2i/d)), PE(p, 2i+1) = cos(...); positions may be
    fractional (the flow time tau is embedded the same way)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half)
    angles = positions.float()[..., None] * freqs.to(positions.device)
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


def masked_mean(x: Tensor, keep: Tensor) -> Tensor:
    """The mean of x [B, T, D] over the tokens where ``keep`` [B, T] is True -> [B, D]."""
    m = keep.to(x.dtype)[..., None]
    return (x * m).sum(1) / m.sum(1).clamp(min=1.0)


def attention_pool(x: Tensor, mask: Tensor, keys: Tensor, query: Tensor) -> Tensor:
    """[B, D]: an attention pooling of the tokens ``x`` [B, L, D] (``mask`` [B, L]), scored by
    ``keys`` [B, L, W] against ``query`` [B, W]: the instruction's token features queried by
    the step being carried out, so that a model reads the clause of that step, or the prefix
    queried by the state (the done head's ``attend``); a zero query is the mean over real
    tokens."""
    return (clause_weights(mask, keys, query)[..., None] * x).sum(1)


def clause_weights(lang_mask: Tensor, keys: Tensor, query: Tensor) -> Tensor:
    """[B, L]: ``attention_pool``'s attention over the tokens (zero on padding)."""
    scores = (keys * query[:, None]).sum(-1) / math.sqrt(keys.shape[-1])
    scores = scores.masked_fill(~lang_mask.bool(), float("-inf"))
    return torch.softmax(scores, dim=-1)


class Attention(nn.Module):
    """softmax(Q K^T / sqrt(d_k) + mask) V over ``heads`` heads. ``kv`` lets queries attend to
    extra keys/values (a cached prefix) placed before their own."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} must be divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def project(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, d // self.heads).unbind(2)
        return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)  # [B, H, T, dh]

    def forward(
        self,
        x: Tensor,
        mask: Tensor | None = None,
        extra_kv: tuple[Tensor, Tensor] | None = None,
        buffer: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """Returns the output and this call's own (K, V), for callers that cache them.
        ``buffer``: preallocated [B, H, P + T, dh] keys and values whose first P rows already
        hold ``extra_kv`` (repeated calls against one prefix write only their own rows)."""
        q, k, v = self.project(x)
        own = (k, v)
        if buffer is not None:
            n = k.shape[2]
            buffer[0][:, :, -n:].copy_(k)
            buffer[1][:, :, -n:].copy_(v)
            k, v = buffer
        elif extra_kv is not None:
            k = torch.cat([extra_kv[0], k], dim=2)
            v = torch.cat([extra_kv[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        b, h, t, dh = y.shape
        return self.out(y.transpose(1, 2).reshape(b, t, h * dh)), own


class Block(nn.Module):
    """x = Norm(x + Attention(x)); x = Norm(x + FFN(x)) with FFN = Linear-ReLU-Linear."""

    def __init__(self, dim: int, heads: int, ffn_mult: int = 4, dropout: float = 0.0):
        super().__init__()
        self.attn = Attention(dim, heads)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_mult * dim), nn.ReLU(), nn.Linear(ffn_mult * dim, dim)
        )
        self.norm2 = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        mask: Tensor | None = None,
        extra_kv: tuple[Tensor, Tensor] | None = None,
        buffer: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        a, kv = self.attn(x, mask, extra_kv, buffer)
        x = self.norm1(x + self.drop(a))
        return self.norm2(x + self.drop(self.ffn(x))), kv
