"""PhysiFlow's System 1: latent flow matching. A small Gemma transformer turns System 2's
semantic-motion latent z and the robot's state of now into a chunk of H motion targets at
50 Hz, by flow matching in the convention of ``vla/flow.py`` (tau = 0 is noise; the sampler
and the loss's pieces are that module's). The targets are whatever the demonstrations
recorded: the reach demonstrations' 14 arm joints today; with the whole-body System 0, also
torso orientation and height and base velocity (its command space).

"Latent": the flow is conditioned on z, System 2's latent, rather than run in the latent
space of a separate motion autoencoder: the CVAE's posterior already compresses the upcoming
motion into z, and a second autoencoder would add a model and a training stage between
System 2's intent and the motion without a measured gain here.

Tokens: [z_1 .. z_K, state, a_1 .. a_H]. The K + 1 conditioning tokens attend to each other;
the action tokens attend to them and to every action token (a prefix-LM mask: the chunk is
denoised as a whole, as pi0's action expert does).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from physiflow.motion.gemma import GemmaStack
from physiflow.vla.blocks import sinusoidal
from physiflow.vla.flow import euler, guided_euler, interpolate, sample_tau, velocity_target


@dataclass(frozen=True)
class LatentFlowConfig:
    latent: int = 32
    latent_tokens: int = 4
    state_dim: int = 34
    motion_dim: int = 14
    chunk: int = 50
    width: int = 96
    heads: int = 4
    depth: int = 3
    flow_steps: int = 10


class LatentFlow(nn.Module):
    def __init__(self, cfg: LatentFlowConfig):
        super().__init__()
        self.cfg = c = cfg
        w = c.width
        self.z_in = nn.Linear(c.latent, w)
        self.state_in = nn.Linear(c.state_dim, w)
        self.action_in = nn.Linear(c.motion_dim, w)
        self.time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
        self.stack = GemmaStack(w, c.heads, c.depth, causal=False)
        self.action_out = nn.Linear(w, c.motion_dim)
        n, k = c.chunk + c.latent_tokens + 1, c.latent_tokens + 1
        mask = torch.ones(n, n, dtype=torch.bool)
        mask[:k, k:] = False  # the conditioning tokens do not read the noisy actions
        self.register_buffer("mask", mask, persistent=False)

    def velocity(self, z: Tensor, state: Tensor, x_tau: Tensor, tau: Tensor) -> Tensor:
        """v(a^tau, tau | z, state): z [B, K, latent], x_tau [B, H, D] -> [B, H, D]."""
        w = self.cfg.width
        t = sinusoidal(tau * 1000.0, w)[:, None].expand(-1, x_tau.shape[1], -1)
        actions = self.time_mlp(torch.cat([self.action_in(x_tau), t], -1))
        h = torch.cat([self.z_in(z), self.state_in(state)[:, None], actions], 1)
        return self.action_out(self.stack(h, self.mask)[:, z.shape[1] + 1 :])

    def flow_loss(self, z: Tensor, state: Tensor, motion: Tensor, generator=None) -> Tensor:
        """|| v(a^tau, tau) - (a - w) ||^2 averaged, tau from ``sample_tau``; [B] per sample."""
        noise = torch.randn(motion.shape, generator=generator).to(motion)
        tau = sample_tau(motion.shape[0], generator=generator).to(motion)
        v = self.velocity(z, state, interpolate(motion, noise, tau), tau)
        return F.mse_loss(v, velocity_target(motion, noise), reduction="none").mean((1, 2))

    @torch.no_grad()
    def sample(self, z: Tensor, state: Tensor, generator=None, noise: Tensor | None = None):
        """A motion chunk [B, H, D]: ``flow_steps`` Euler steps from Gaussian noise."""
        c = self.cfg
        if noise is None:
            noise = torch.randn(z.shape[0], c.chunk, c.motion_dim, generator=generator).to(z)
        return euler(lambda x, t: self.velocity(z, state, x, t), noise, c.flow_steps)

    def sample_guided(
        self, z: Tensor, state: Tensor, target: Tensor, weights: Tensor, generator=None, beta=5.0
    ) -> Tensor:
        """Real-time chunking's inpainting (``flow.guided_euler``): rows ``weights`` > 0 of
        the chunk pulled towards ``target`` [B, H, D]."""
        c = self.cfg
        noise = torch.randn(z.shape[0], c.chunk, c.motion_dim, generator=generator).to(z)
        z, state = z.detach(), state.detach()
        return guided_euler(
            lambda x, t: self.velocity(z, state, x, t), noise, target, weights, c.flow_steps, beta
        )


class _SampleGraph(nn.Module):
    """(noise [1, H, D], z [1, K, latent], state [1, state_dim]) -> the chunk: ``flow_steps``
    Euler steps, unrolled into one graph."""

    def __init__(self, flow: LatentFlow):
        super().__init__()
        self.flow = flow

    def forward(self, noise: Tensor, z: Tensor, state: Tensor) -> Tensor:
        f = self.flow
        return euler(lambda x, t: f.velocity(z, state, x, t), noise, f.cfg.flow_steps)


class OnnxLatentFlow:
    """``LatentFlow.sample`` for one observation through onnxruntime (the same noise from the
    same generator, so the same chunk to float precision): System 1 at 50 Hz, where eager
    PyTorch's dispatch of some 300 small operators per chunk costs as much as their
    arithmetic. Batches fall back to the module."""

    def __init__(self, flow: LatentFlow, threads: int | None = None):
        from physiflow.vla.export import onnx_session

        c = flow.cfg
        self.flow = flow
        example = (
            torch.zeros(1, c.chunk, c.motion_dim),
            torch.zeros(1, c.latent_tokens, c.latent),
            torch.zeros(1, c.state_dim),
        )
        self.session = onnx_session(
            _SampleGraph(flow), example, ["noise", "z", "state"], threads=threads
        )

    @torch.no_grad()
    def __call__(self, z: Tensor, state: Tensor, generator=None, noise: Tensor | None = None):
        c = self.flow.cfg
        if z.shape[0] != 1:
            return self.flow.sample(z, state, generator, noise)
        if noise is None:
            noise = torch.randn(1, c.chunk, c.motion_dim, generator=generator)
        feed = {"noise": noise.numpy(), "z": z.float().numpy(), "state": state.float().numpy()}
        return torch.from_numpy(self.session.run(None, feed)[0])
