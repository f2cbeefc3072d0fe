"""Policy-gradient objectives (text §3.1.2, §3.1.3, §3.2.2).

Objectives are returned as quantities to *maximise* (J, L^CLIP) or to minimise (L^VF), exactly
as the text writes them; the PPO algorithm negates the former when it builds its loss.
"""

from __future__ import annotations

import torch
from torch import Tensor


def reinforce_surrogate(log_probs: Tensor, weights: Tensor) -> Tensor:
    """Surrogate whose gradient is the policy gradient E[grad log pi(a_t|s_t) * G_t].

    ``weights`` is G_t (REINFORCE) or A_t (actor-critic); it is treated as a constant.
    """
    return (log_probs * weights.detach()).mean()


def importance_ratio(log_probs: Tensor, old_log_probs: Tensor) -> Tensor:
    """r_t(theta) = pi_theta(A_t|S_t) / pi_theta_old(A_t|S_t), from log-probabilities."""
    return torch.exp(log_probs - old_log_probs.detach())


def clipped_surrogate(ratio: Tensor, advantages: Tensor, clip_eps: float) -> Tensor:
    """L^CLIP = E_t[min(r_t A_t, clip(r_t, 1 - eps, 1 + eps) A_t)].

    The min is the text's "two-way safety lock": for A_t > 0 the objective stops rising once
    r_t > 1 + eps, for A_t < 0 once r_t < 1 - eps, so the gradient vanishes there.
    """
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    return torch.min(unclipped, clipped).mean()


def value_loss(
    values: Tensor,
    returns: Tensor,
    old_values: Tensor | None = None,
    clip_eps: float | None = None,
) -> Tensor:
    """L^VF = E_t[(V(s_t) - R_t)^2].

    With ``old_values`` and ``clip_eps`` the value change is clipped to +/- eps around the value
    at collection time and the larger of the two errors is taken (the PPO2 value clip).
    """
    loss = (values - returns) ** 2
    if old_values is not None and clip_eps is not None:
        clipped = old_values + torch.clamp(values - old_values, -clip_eps, clip_eps)
        loss = torch.max(loss, (clipped - returns) ** 2)
    return loss.mean()
