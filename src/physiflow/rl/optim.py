"""Adam and global-norm gradient clipping over parameter lists.

Why not ``torch.optim.Adam``: constructing any ``torch.optim.Optimizer`` imports TorchDynamo
(about 1.5 s of start-up on this CPU, longer than training CartPole), and its per-step
bookkeeping costs more than the small networks of RL (measured here for an actor-critic of
two 64x64 MLPs: 200 us per step for torch's foreach Adam, 70 us for its fused one, 28 us for
the fused kernel called directly). This is the same update rule (Kingma & Ba 2015,
https://arxiv.org/abs/1412.6980, with torch's placement of eps), through torch's fused kernel
where the build has one and a few ``torch._foreach`` calls otherwise; a test checks both
against ``torch.optim.Adam``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from torch import Tensor, nn


class Adam:
    """Adam over a list of parameters. As in ``torch.optim.Adam``, a parameter without a
    gradient is skipped entirely and each parameter counts its own steps, so a part of the
    network that waits (the actor during PPO's critic warm-up) starts with correct bias
    corrections; with one shared count its first steps would be several times ``lr``."""

    def __init__(
        self,
        params: Iterable[nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ):
        self.params = [p for p in params if p.requires_grad]
        self.lr, self.betas, self.eps = lr, betas, eps
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.fused = hasattr(torch, "_fused_adam_")
        self._counts = [0] * len(self.params)  # per-parameter step counts

    @property
    def steps(self) -> int:
        """Steps taken by the most-updated parameter."""
        return max(self._counts, default=0)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    def grads(self) -> list[Tensor]:
        """The gradients that exist (parameters that took part in the loss)."""
        return [p.grad for p in self.params if p.grad is not None]

    @torch.no_grad()
    def step(self) -> None:
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        # Parameters with equal step counts share bias corrections: update them together.
        groups: dict[int, list[int]] = {}
        for i in live:
            self._counts[i] += 1
            groups.setdefault(self._counts[i], []).append(i)
        for count, idx in groups.items():
            self._update(idx, count)

    def _update(self, idx: list[int], count: int) -> None:
        beta1, beta2 = self.betas
        params = [self.params[i] for i in idx]
        grads = [p.grad for p in params]
        exp_avg = [self.exp_avg[i] for i in idx]
        exp_avg_sq = [self.exp_avg_sq[i] for i in idx]
        if self.fused:
            # The kernel reads each parameter's step count from a 0-d tensor; one serves all.
            step = torch.full((), float(count), device=params[0].device)
            torch._fused_adam_(
                params,
                grads,
                exp_avg,
                exp_avg_sq,
                [],
                [step] * len(params),
                lr=self.lr,
                beta1=beta1,
                beta2=beta2,
                weight_decay=0.0,
                eps=self.eps,
                amsgrad=False,
                maximize=False,
            )
            return
        torch._foreach_lerp_(exp_avg, grads, 1.0 - beta1)
        torch._foreach_mul_(exp_avg_sq, beta2)
        torch._foreach_addcmul_(exp_avg_sq, grads, grads, 1.0 - beta2)
        bias1 = 1.0 - beta1**count
        bias2 = 1.0 - beta2**count
        denom = torch._foreach_sqrt(exp_avg_sq)
        torch._foreach_div_(denom, math.sqrt(bias2))
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(params, exp_avg, denom, -self.lr / bias1)

    def state_tensors(self) -> dict[str, Tensor]:
        out = {"adam.steps": torch.tensor(self.steps)}
        for i, (m, v) in enumerate(zip(self.exp_avg, self.exp_avg_sq, strict=True)):
            out[f"adam.exp_avg.{i}"] = m
            out[f"adam.exp_avg_sq.{i}"] = v
            out[f"adam.step.{i}"] = torch.tensor(float(self._counts[i]))
        return out

    def load_state_tensors(self, state: dict[str, Tensor]) -> None:
        for i, p in enumerate(self.params):
            for name, buf in (("exp_avg", self.exp_avg[i]), ("exp_avg_sq", self.exp_avg_sq[i])):
                saved = state[f"adam.{name}.{i}"]
                if saved.shape != p.shape:
                    raise ValueError(
                        f"adam.{name}.{i} has shape {tuple(saved.shape)}, "
                        f"parameter has {tuple(p.shape)}"
                    )
                buf.copy_(saved)
            # Checkpoints from before per-parameter counts hold one shared count.
            self._counts[i] = int(state.get(f"adam.step.{i}", state["adam.steps"]))


@torch.no_grad()
def clip_grad_norm(params: list[nn.Parameter], max_norm: float) -> Tensor:
    """Scale all gradients so their joint L2 norm is at most ``max_norm``; returns the norm."""
    grads = [p.grad for p in params if p.grad is not None]
    total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    scale = torch.clamp(max_norm / (total + 1e-6), max=1.0)
    torch._foreach_mul_(grads, scale)
    return total
