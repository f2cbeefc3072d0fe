"""The two action distributions PPO needs, as plain tensor functions.

``torch.distributions`` validates arguments and builds objects on every call; in a rollout loop
that stepping thousands of times a second, that overhead costs more than the network itself.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

_LOG_2PI = math.log(2.0 * math.pi)


class Categorical:
    """pi(a|s) = softmax(logits)[a]."""

    @staticmethod
    def sample(logits: Tensor) -> Tensor:
        # The Gumbel-max trick, argmax(logits + Gumbel noise) with Gumbel = -log(Exp(1)): an
        # exact sample, in a third of the time torch.multinomial takes on small batches.
        return (logits - torch.empty_like(logits).exponential_().log()).argmax(-1)

    @staticmethod
    def log_prob(logits: Tensor, actions: Tensor) -> Tensor:
        log_p = torch.log_softmax(logits, dim=-1)
        return log_p.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def entropy(logits: Tensor) -> Tensor:
        log_p = torch.log_softmax(logits, dim=-1)
        return -(log_p.exp() * log_p).sum(-1)

    @staticmethod
    def mode(logits: Tensor) -> Tensor:
        return logits.argmax(-1)


class DiagGaussian:
    """pi(a|s) = N(mean(s), diag(exp(log_std))^2), with a state-independent log_std."""

    @staticmethod
    def sample(mean: Tensor, log_std: Tensor) -> Tensor:
        return mean + log_std.exp() * torch.randn_like(mean)

    @staticmethod
    def log_prob(mean: Tensor, log_std: Tensor, actions: Tensor) -> Tensor:
        z = (actions - mean) * torch.exp(-log_std)
        return (-0.5 * z**2 - log_std - 0.5 * _LOG_2PI).sum(-1)

    @staticmethod
    def entropy(mean: Tensor, log_std: Tensor) -> Tensor:
        per_dim = 0.5 + 0.5 * _LOG_2PI + log_std
        return per_dim.sum(-1).expand(mean.shape[:-1])

    @staticmethod
    def mode(mean: Tensor) -> Tensor:
        return mean
