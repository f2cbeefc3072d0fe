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


# -- derivatives ---------------------------------------------------------------------------
# PPO's update differentiates L^CLIP and L^VF through networks small enough that autograd's
# per-operation bookkeeping costs more than the arithmetic (see physiflow.rl.ppo). These are
# their derivatives in closed form, with autograd's conventions at the kinks (clamp passes the
# gradient on its boundary; min and max split it evenly on a tie); tests check them against
# autograd.


def clipped_surrogate_and_grad(
    ratio: Tensor, advantages: Tensor, clip_eps: float
) -> tuple[Tensor, Tensor]:
    """(L^CLIP, dL^CLIP/d log r_t) for the batch mean.

    The derivative is taken with respect to log r_t = log pi_theta - log pi_old, the form the
    chain rule down to the network needs (it equals r_t dL^CLIP/dr_t): r_t A_t / n where the min
    takes the unclipped term or r_t lies inside [1 - eps, 1 + eps], and 0 where it takes the
    flat, clipped one (the "lock")."""
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantages
    # Inside the range the two terms are equal and both pass the gradient (the tie splits it
    # evenly); outside it they are equal only where A_t = 0.
    live = unclipped <= clipped
    objective = torch.where(live, unclipped, clipped).mean()
    return objective, torch.where(live, unclipped, 0.0) / ratio.numel()


def value_loss_and_grad(
    values: Tensor,
    returns: Tensor,
    old_values: Tensor | None = None,
    clip_eps: float | None = None,
) -> tuple[Tensor, Tensor]:
    """(L^VF, dL^VF/dV(s_t)) for the batch mean. The derivative is 2 (V - R_t) / n, or with
    the value clip that of the larger error (0 where the clipped value is taken and held at
    its bound)."""
    n = values.numel()
    error = values - returns
    if old_values is None or clip_eps is None:
        return (error * error).mean(), error * (2.0 / n)
    delta = values - old_values
    clipped_error = old_values + torch.clamp(delta, -clip_eps, clip_eps) - returns
    inside = (delta >= -clip_eps) & (delta <= clip_eps)
    squared, clipped_squared = error * error, clipped_error * clipped_error
    # Inside the clip the two errors agree up to rounding; whichever is larger passes its own.
    larger = squared >= clipped_squared
    loss = torch.where(larger, squared, clipped_squared).mean()
    grad = torch.where(larger, error, torch.where(inside, clipped_error, 0.0))
    return loss, grad * (2.0 / n)
