"""Returns and advantages (text §3.1, §3.2.2).

Conventions: tensors are time-major, ``[T]`` or ``[T, N]`` for N parallel environments.
``rewards[t]`` is R_{t+1}, the reward received after acting at step t. ``terminated[t]``
means s_{t+1} is terminal (a fall): nothing follows it, so it is never bootstrapped.
``truncated[t]`` means the episode was cut by a time limit after step t: s_{t+1} is an
ordinary state whose value still counts, so it is bootstrapped with V(s_{t+1}).
"""

from __future__ import annotations

import torch
from torch import Tensor


def discounted_returns(
    rewards: Tensor,
    dones: Tensor,
    gamma: float,
    bootstrap: Tensor | float = 0.0,
) -> Tensor:
    """Monte-Carlo return G_t = sum_{k=t}^{T-1} gamma^{k-t} R_{k+1}, restarted at episode ends.

    Computed backwards with G_t = R_{t+1} + gamma * (1 - done_t) * G_{t+1}. ``bootstrap`` is the
    value that stands in for G_T after the last step (0 for a finished episode).
    """
    returns = torch.empty_like(rewards)
    running = torch.as_tensor(bootstrap, dtype=rewards.dtype).expand_as(rewards[0]).clone()
    not_done = 1.0 - dones.to(rewards.dtype)
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * not_done[t] * running
        returns[t] = running
    return returns


def td_target(reward: Tensor, next_value: Tensor, terminated: Tensor, gamma: float) -> Tensor:
    """TD target R_{t+1} + gamma * V(s_{t+1}), with V(terminal) = 0."""
    return reward + gamma * (1.0 - terminated.to(reward.dtype)) * next_value


def td_error(
    reward: Tensor, value: Tensor, next_value: Tensor, terminated: Tensor, gamma: float
) -> Tensor:
    """TD error delta_t = R_{t+1} + gamma * V(s_{t+1}) - V(s_t)."""
    return td_target(reward, next_value, terminated, gamma) - value


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    gamma: float,
    lam: float,
) -> Tensor:
    """Generalised Advantage Estimation (Schulman et al. 2016, https://arxiv.org/abs/1506.02438).

    A_t = sum_l (gamma * lambda)^l * delta_{t+l}, summed within one episode only, with
    delta_t = R_{t+1} + gamma * V(s_{t+1}) * (1 - terminated_t) - V(s_t).

    ``next_values[t]`` is V(s_{t+1}): at a truncation it must be the value of the *final*
    observation of the old episode (not of the reset observation that replaced it), and after
    the last step of a rollout it is the bootstrap value. lambda = 1 gives the Monte-Carlo
    return minus V; lambda = 0 gives the one-step TD error.
    """
    deltas = td_error(rewards, values, next_values, terminated, gamma)
    not_done = 1.0 - torch.logical_or(terminated.bool(), truncated.bool()).to(rewards.dtype)
    advantages = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * lam * not_done[t] * running
        advantages[t] = running
    return advantages
