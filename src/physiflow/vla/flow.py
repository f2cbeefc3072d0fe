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


def guided_euler(
    velocity: Callable[[Tensor, Tensor], Tensor],
    noise: Tensor,
    target: Tensor,
    weights: Tensor,
    steps: int = 10,
    beta: float = 5.0,
) -> Tensor:
    """Real-time chunking's inpainting (Black et al. 2025, PiGDM guidance): Euler steps of the
    flow whose velocity is pulled, through the velocity field's Jacobian, towards a chunk
    whose rows ``weights`` [H] > 0 should equal ``target`` [B, H, D] (weight 1: rows that will
    run before this chunk arrives; decaying: the rest of the plan it replaces). With tau the
    flow time, A = x + (1 - tau) v the predicted chunk and r^2 = (1 - tau)^2 / (tau^2 +
    (1 - tau)^2):

        v_guided = v + min(beta, (1 - tau) / (tau r^2)) (dA/dx)^T diag(w) (target - A).

    ``velocity(x, tau)`` must be differentiable in x (its conditioning detached)."""
    w = weights.to(noise).view(1, -1, 1)
    x, dt = noise, 1.0 / steps
    for i in range(steps):
        tau = i * dt
        t = torch.full((x.shape[0],), tau, dtype=x.dtype, device=x.device)
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            v = velocity(xg, t)
            a_hat = xg + (1.0 - tau) * v
            (g,) = torch.autograd.grad(a_hat, xg, grad_outputs=w * (target - a_hat))
        r2 = (1.0 - tau) ** 2 / (tau**2 + (1.0 - tau) ** 2)
        c = beta if tau == 0 else min(beta, (1.0 - tau) / (tau * r2))
        x = (x + dt * (v.detach() + c * g)).detach()
    return x
