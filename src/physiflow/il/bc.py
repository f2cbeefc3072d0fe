"""Behaviour cloning (text §2): a deterministic policy pi_theta(s) trained with
L_BC = E_{(s, a) ~ D} || pi_theta(s) - a_expert ||^2.

Optionally the policy predicts a chunk of the next H actions at once (Zhao et al. 2023,
ACT, https://arxiv.org/abs/2304.13705) and executes them with temporal ensembling: at each
step the action is the weighted mean of every still-valid prediction for that step, older
predictions weighted exp(-m * i) higher, which smooths the seams between chunks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from physiflow.rl.models import MLP


@dataclass(frozen=True)
class BCSpec:
    """Everything needed to rebuild a BCPolicy; stored in its checkpoint."""

    obs_dim: int
    action_dim: int
    chunk: int = 1
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "relu"

    def __post_init__(self) -> None:
        if self.chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {self.chunk}")


def bc_loss(pred: Tensor, target: Tensor) -> Tensor:
    """The text's L_BC: squared L2 norm of the action error, summed over action dimensions
    (and chunk steps), averaged over samples."""
    return ((pred - target) ** 2).flatten(1).sum(-1).mean()


class BCPolicy(nn.Module):
    """Normalised observation in, normalised action chunk out; ``forward`` works in raw units,
    with the dataset's statistics kept as buffers so the checkpoint carries them."""

    def __init__(self, spec: BCSpec):
        super().__init__()
        self.spec = spec
        out = spec.action_dim * spec.chunk
        self.net = MLP(spec.obs_dim, spec.hidden_sizes, out, spec.activation, out_gain=1.0)
        self.register_buffer("obs_mean", torch.zeros(spec.obs_dim))
        self.register_buffer("obs_std", torch.ones(spec.obs_dim))
        self.register_buffer("action_mean", torch.zeros(spec.action_dim))
        self.register_buffer("action_std", torch.ones(spec.action_dim))

    def set_normalization(self, obs_mean, obs_std, action_mean, action_std) -> None:
        for name, value in (
            ("obs_mean", obs_mean),
            ("obs_std", obs_std),
            ("action_mean", action_mean),
            ("action_std", action_std),
        ):
            value = torch.as_tensor(value, dtype=torch.float32).reshape(getattr(self, name).shape)
            if name.endswith("std"):
                value = torch.clamp(value, min=1e-6)
            getattr(self, name).copy_(value)

    def normalized(self, obs: Tensor) -> Tensor:
        """[B, obs_dim] raw -> [B, chunk, action_dim] in normalised action units."""
        z = (obs - self.obs_mean) / self.obs_std
        return self.net(z).view(-1, self.spec.chunk, self.spec.action_dim)

    def normalize_action(self, action: Tensor) -> Tensor:
        return (action - self.action_mean) / self.action_std

    def forward(self, obs: Tensor) -> Tensor:
        """[B, obs_dim] raw -> [B, chunk, action_dim] raw actions."""
        return self.normalized(obs) * self.action_std + self.action_mean


class TemporalEnsembler:
    """Executes chunked predictions for N envs: keeps the last ``chunk`` predictions of each
    env and returns, per step, their exp(-m i)-weighted mean for the current step."""

    def __init__(self, num_envs: int, chunk: int, action_dim: int, m: float = 0.01):
        self.chunk, self.m = chunk, m
        # buffer[k] holds the chunk predicted k steps ago (k = 0 newest).
        self.buffer = torch.zeros(chunk, num_envs, chunk, action_dim)
        self.age = torch.full((num_envs,), 0, dtype=torch.long)  # valid predictions per env

    def reset(self, mask: Tensor) -> None:
        self.age[mask] = 0

    def __call__(self, chunk_pred: Tensor) -> Tensor:
        """``chunk_pred`` [N, chunk, action_dim], predicted now; returns [N, action_dim]."""
        self.buffer = torch.roll(self.buffer, 1, dims=0)
        self.buffer[0] = chunk_pred
        self.age = torch.clamp(self.age + 1, max=self.chunk)
        k = torch.arange(self.chunk)
        # The prediction made k steps ago covers this step at its position k.
        preds = self.buffer[k, :, k]  # [chunk, N, action_dim]
        valid = (k[:, None] < self.age[None, :]).float()  # [chunk, N]
        # Oldest valid prediction gets weight exp(0); newer ones exp(-m i) (ACT's scheme).
        order = (self.age[None, :] - 1 - k[:, None]).clamp(min=0).float()
        w = torch.exp(-self.m * order) * valid
        return (w[..., None] * preds).sum(0) / w.sum(0)[:, None]


def chunk_weights(chunk: int, m: float) -> list[float]:
    """The ensembling weights from oldest to newest prediction, for documentation/tests."""
    w = [math.exp(-m * i) for i in range(chunk)]
    total = sum(w)
    return [x / total for x in w]
