"""Flow matching for action chunks (pi0 / pi0.5, text §4.2.1), in the text's time convention:
tau = 0 is pure Gaussian noise w, tau = 1 is the action chunk a.

    a^tau = tau * a + (1 - tau) * w          (the interpolation path)
    u     = a - w                            (its velocity, the regression target)
    a <- a + (1/K) v(a^tau, tau)   for tau = 0, 1/K, ..., (K-1)/K      (K = 10 Euler steps)

openpi uses the opposite convention (tau = 1 is noise); do not mix the two.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor


def sample_tau(
    n: int,
    alpha: float = 1.0,
    beta: float = 1.5,
    s: float = 0.999,
    generator: torch.Generator | None = None,
) -> Tensor:
    """tau = s * Beta(alpha, beta): with alpha < beta the density rises towards tau = 0, the
    noisy end where denoising is hardest (pi0 emphasises it the same way); ``s`` keeps tau < 1."""
    u = torch.rand(n, generator=generator).clamp(1e-6, 1 - 1e-6)
    # For alpha = 1 the Beta CDF inverts in closed form, F^-1(u) = 1 - (1 - u)^(1/b), so the
    # draw can use ``generator``; other alphas go through torch.distributions.
    if alpha != 1.0:
        d = torch.distributions.Beta(torch.tensor(alpha), torch.tensor(beta))
        return s * d.sample((n,))
    return s * (1.0 - u ** (1.0 / beta))


def interpolate(actions: Tensor, noise: Tensor, tau: Tensor) -> Tensor:
    """a^tau = tau * a + (1 - tau) * w, with tau broadcast over the chunk dimensions."""
    tau = tau.view(-1, *([1] * (actions.dim() - 1)))
    return tau * actions + (1.0 - tau) * noise


def velocity_target(actions: Tensor, noise: Tensor) -> Tensor:
    """u = d a^tau / d tau = a - w."""
    return actions - noise


def euler(velocity: Callable[[Tensor, Tensor], Tensor], noise: Tensor, steps: int = 10) -> Tensor:
    """Integrate d x / d tau = v(x, tau) from tau = 0 (``noise``) to tau = 1 with ``steps``
    forward-Euler steps; returns the action chunk."""
    x = noise
    dt = 1.0 / steps
    for k in range(steps):
        tau = torch.full((x.shape[0],), k * dt, dtype=x.dtype, device=x.device)
        x = x + dt * velocity(x, tau)
    return x
