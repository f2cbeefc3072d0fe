"""OpenVLA / RT-2 action tokens: each action dimension is mapped from its [q01, q99] range
(dataset quantiles, robust to outliers) to [-1, 1] and cut into 256 uniform bins."""

from __future__ import annotations

import torch
from torch import Tensor


class ActionTokenizer:
    def __init__(self, q01: Tensor, q99: Tensor, bins: int = 256):
        self.q01 = torch.as_tensor(q01, dtype=torch.float32)
        self.q99 = torch.as_tensor(q99, dtype=torch.float32)
        if (self.q99 <= self.q01).any():
            raise ValueError("every action dimension needs q99 > q01")
        self.bins = bins

    @property
    def bin_width(self) -> Tensor:
        """Width of one bin in action units, per dimension."""
        return (self.q99 - self.q01) / self.bins

    def encode(self, actions: Tensor) -> Tensor:
        """[..., D] actions -> [..., D] integer tokens in [0, bins)."""
        x = (actions - self.q01) / (self.q99 - self.q01) * 2.0 - 1.0
        x = torch.clamp(x, -1.0, 1.0)
        return torch.clamp(((x + 1.0) / 2.0 * self.bins).long(), 0, self.bins - 1)

    def decode(self, tokens: Tensor) -> Tensor:
        """Tokens -> the centres of their bins, in action units."""
        x = -1.0 + (2.0 * tokens.float() + 1.0) / self.bins
        return self.q01 + (x + 1.0) / 2.0 * (self.q99 - self.q01)
