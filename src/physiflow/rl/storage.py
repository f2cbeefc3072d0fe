"""Rollout storage: named transitions, time-major [T, N, ...], preallocated once."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from physiflow.core import discounted_returns, gae


@dataclass
class Batch:
    """A flattened minibatch of transitions."""

    obs: dict[str, Tensor]
    actions: Tensor
    log_probs: Tensor
    values: Tensor
    advantages: Tensor
    returns: Tensor


class RolloutStorage:
    def __init__(
        self,
        num_steps: int,
        num_envs: int,
        obs_shapes: dict[str, tuple[int, ...]],
        action_shape: tuple[int, ...],
        discrete: bool,
        device: torch.device,
    ):
        def z(*shape: int, dtype: torch.dtype = torch.float32) -> Tensor:
            return torch.zeros(num_steps, num_envs, *shape, dtype=dtype, device=device)

        self.num_steps, self.num_envs = num_steps, num_envs
        self.obs = {g: z(*s) for g, s in obs_shapes.items()}
        self.actions = z(dtype=torch.long) if discrete else z(*action_shape)
        self.log_probs = z()
        self.values = z()
        self.rewards = z()
        self.terminated = z(dtype=torch.bool)
        self.truncated = z(dtype=torch.bool)
        # V(final observation) where an episode was truncated; 0 elsewhere.
        self.bootstrap = z()
        self.advantages = z()
        self.returns = z()
        self.size = 0

    def add(
        self,
        obs: dict[str, Tensor],
        actions: Tensor,
        log_probs: Tensor,
        values: Tensor,
        rewards: Tensor,
        terminated: Tensor,
        truncated: Tensor,
    ) -> int:
        """Append one step for all envs; returns its index (for ``bootstrap``)."""
        if self.size >= self.num_steps:
            raise RuntimeError("rollout storage is full; call clear() after each update")
        t = self.size
        for g, x in obs.items():
            if g in self.obs:
                self.obs[g][t] = x
        self.actions[t] = actions
        self.log_probs[t] = log_probs
        self.values[t] = values
        self.rewards[t] = rewards
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        self.bootstrap[t] = 0.0
        self.size += 1
        return t

    def clear(self) -> None:
        self.size = 0

    def compute_gae(self, last_values: Tensor, gamma: float, lam: float) -> None:
        """A_t by GAE and the value targets R_t = A_t + V(s_t)."""
        n = self.size
        values = self.values[:n]
        next_values = torch.cat([values[1:], last_values.unsqueeze(0)], dim=0)
        done = self.terminated[:n] | self.truncated[:n]
        next_values = torch.where(done, self.bootstrap[:n], next_values)
        self.advantages[:n] = gae(
            self.rewards[:n],
            values,
            next_values,
            self.terminated[:n],
            self.truncated[:n],
            gamma,
            lam,
        )
        self.returns[:n] = self.advantages[:n] + values

    def advantage_variance(self) -> float:
        return float(self.advantages[: self.size].var())

    def normalize_advantages(self, std: float | None = None) -> None:
        """Zero mean over the whole rollout (once, not per minibatch), and unit std, or divided
        by ``std`` when given."""
        adv = self.advantages[: self.size]
        adv.sub_(adv.mean()).div_((adv.std() if std is None else std) + 1e-8)

    def compute_mc_returns(self, gamma: float, normalize: bool = True) -> None:
        """The text's targets: Monte-Carlo returns with no bootstrap, normalised over the batch.
        Advantages are left to the update (the text recomputes them from the current critic)."""
        n = self.size
        done = self.terminated[:n] | self.truncated[:n]
        returns = discounted_returns(self.rewards[:n], done, gamma)
        if normalize:
            returns = (returns - returns.mean()) / (returns.std() + 1e-7)
        self.returns[:n] = returns
        self.advantages[:n] = 0.0

    def minibatches(self, minibatch_size: int | None, generator: torch.Generator | None):
        """Yield shuffled minibatches that cover the filled part of the storage once."""
        n = self.size * self.num_envs
        flat = {
            "obs": {g: x[: self.size].reshape(n, *x.shape[2:]) for g, x in self.obs.items()},
            "actions": self.actions[: self.size].reshape(n, *self.actions.shape[2:]),
            "log_probs": self.log_probs[: self.size].reshape(n),
            "values": self.values[: self.size].reshape(n),
            "advantages": self.advantages[: self.size].reshape(n),
            "returns": self.returns[: self.size].reshape(n),
        }
        size = n if minibatch_size is None else minibatch_size
        perm = torch.randperm(n, generator=generator, device="cpu").to(self.values.device)
        for idx in perm.split(size):
            yield Batch(
                obs={g: x[idx] for g, x in flat["obs"].items()},
                actions=flat["actions"][idx],
                log_probs=flat["log_probs"][idx],
                values=flat["values"][idx],
                advantages=flat["advantages"][idx],
                returns=flat["returns"][idx],
            )
