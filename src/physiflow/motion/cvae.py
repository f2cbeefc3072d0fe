"""PhysiFlow's System 2: a conditional VAE over semantic-motion intent (Kingma & Welling
2014, https://arxiv.org/abs/1312.6114; Sohn et al. 2015, the conditional form).

The condition c is what System 2 sees: the head-camera image (through the SigLIP-trained
ViT), the instruction's token features and the robot's state. The latent z says what motion
comes next. In training a posterior q(z | upcoming motion, c) reads the motion segment that
was demonstrated; at run time a learned prior p(z | c) stands in for it, and System 2 emits
its mean at its rate (5-10 Hz). The objective is the evidence lower bound with a weighted KL:

    L = E_q[ -log p(motion | z, state) ] + beta(step) * KL(q(z | motion, c) || p(z | c))

where the reconstruction term is System 1's flow-matching loss (``motion/latent_flow.py``)
and KL between two diagonal Gaussians is, per latent dimension,

    KL = log(sigma_p / sigma_q) + (sigma_q^2 + (mu_q - mu_p)^2) / (2 sigma_p^2) - 1/2.

"Curriculum-based": beta rises from 0 over a warm-up (KL annealing, Bowman et al. 2016,
https://arxiv.org/abs/1511.06349, so that z carries information before the prior pulls on
it), and episodes with more steps enter the training mix at set points
(``CurriculumConfig``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from physiflow.errors import UserError
from physiflow.utils.fit import admitted_steps, check_steps_schedule
from physiflow.vla.blocks import Block, sinusoidal


def gaussian_kl(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(N(mu_q, e^logvar_q) || N(mu_p, e^logvar_p)) of diagonal Gaussians, summed over the
    last dimension."""
    kl = 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0)
    return kl.sum(-1)


def reparameterize(mu: Tensor, logvar: Tensor, eps: Tensor) -> Tensor:
    """z = mu + sigma * eps with eps ~ N(0, I) drawn by the caller: the sample is a
    differentiable function of (mu, logvar)."""
    return mu + (0.5 * logvar).exp() * eps


@dataclass(frozen=True)
class CurriculumConfig:
    """The KL weight's schedule and the task curriculum, by training step."""

    beta: float = 0.001
    """The KL weight once warmed up. The flow loss is a mean over the chunk's H x D numbers
    and the KL a sum over z's; at 0.01 the KL held the posterior so close to the prior that
    the prior's mean spread no wider across frames than its own standard deviation (measured
    on the 2026-12-21 run), leaving System 1 a z half drowned in noise in training."""
    kl_start: int = 500
    """Steps with beta = 0 (the posterior and decoder learn to use z first)."""
    kl_warmup: int = 2000
    """Steps over which beta rises linearly from 0 to ``beta``."""
    steps_schedule: tuple[int, ...] = (0, 2000, 4000)
    """The training step at which episodes of 1, 2, 3 instruction steps enter the mix."""

    def __post_init__(self) -> None:
        if self.beta < 0 or self.kl_start < 0 or self.kl_warmup < 0:
            raise UserError(
                f"curriculum beta, kl_start and kl_warmup must be >= 0, got {self.beta}, "
                f"{self.kl_start}, {self.kl_warmup}"
            )
        check_steps_schedule(self.steps_schedule)

    def kl_weight(self, step: int) -> float:
        if step < self.kl_start:
            return 0.0
        if self.kl_warmup == 0:
            return self.beta
        return self.beta * min(1.0, (step - self.kl_start) / self.kl_warmup)

    def admitted_steps(self, step: int) -> int | None:
        """The most instruction steps an episode may have at this training step (None: any)."""
        return admitted_steps(self.steps_schedule, step)


class GaussianHead(nn.Module):
    """x -> (mu, logvar) of a diagonal Gaussian; logvar soft-clamped to [-8, 4] so that
    neither a collapsed nor an exploding variance produces inf in the KL."""

    def __init__(self, dim: int, latent: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 2 * latent))

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        mu, logvar = self.net(x).chunk(2, dim=-1)
        return mu, -2.0 + 6.0 * torch.tanh((logvar + 2.0) / 6.0)


class MotionEncoder(nn.Module):
    """The posterior's reading of a motion segment [B, H, D]: a linear embedding per frame,
    sinusoidal time positions, ``depth`` transformer blocks, mean over frames -> [B, W]."""

    def __init__(self, motion_dim: int, width: int, heads: int, depth: int):
        super().__init__()
        self.embed = nn.Linear(motion_dim, width)
        self.blocks = nn.ModuleList(Block(width, heads) for _ in range(depth))
        self.width = width

    def forward(self, motion: Tensor) -> Tensor:
        x = self.embed(motion)
        x = x + sinusoidal(torch.arange(x.shape[1], device=x.device), self.width)
        for blk in self.blocks:
            x, _ = blk(x)
        return x.mean(1)


class SemanticCVAE(nn.Module):
    """c = the condition's K vectors [B, K, W] (``PhysiFlowModel.condition``); prior
    p(z_k | c_k), posterior q(z_k | motion, c_k), each z_k a diagonal Gaussian."""

    def __init__(self, width: int, latent: int, motion_dim: int, heads: int, depth: int):
        super().__init__()
        self.prior = GaussianHead(width, latent)
        self.motion = MotionEncoder(motion_dim, width, heads, depth)
        self.posterior = GaussianHead(2 * width, latent)
        self.latent = latent

    def posterior_of(self, motion: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        m = self.motion(motion)[:, None].expand(-1, c.shape[1], -1)
        return self.posterior(torch.cat([m, c], -1))

    def loss_terms(self, motion: Tensor, c: Tensor, eps: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(z drawn from the posterior [B, K, latent], KL to the prior summed over z's K
        vectors [B], the prior's mean [B, K, latent])."""
        mu_q, logvar_q = self.posterior_of(motion, c)
        mu_p, logvar_p = self.prior(c)
        kl = gaussian_kl(mu_q, logvar_q, mu_p, logvar_p).sum(-1)
        return reparameterize(mu_q, logvar_q, eps), kl, mu_p
