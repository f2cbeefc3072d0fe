"""PPO's optimizer: Adam through torch's public functional API, ``torch.optim.adam.adam`` with
its fused kernel, with a settable learning rate (the schedules set it every update) and its
state as named tensors for ``trainer_state.safetensors`` (the layout PPO checkpoints have always
used, so older runs resume exactly).

Why not the ``torch.optim.Adam`` class (measured on this 2-core CPU): constructing any
``torch.optim.Optimizer`` imports TorchDynamo (``add_param_group`` is wrapped in
``torch._disable_dynamo``), 1.3-4.7 s of start-up in a fresh process — a third of the whole
default CartPole command — while the functional ``adam`` runs the same update, fused kernel and
per-parameter step counts included, without it. The supervised trainers (minutes to hours of
training) use ``torch.optim.AdamW`` itself (``physiflow.utils.optim``).
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn
from torch.optim.adam import adam


class Adam:
    """Adam (Kingma & Ba 2015, https://arxiv.org/abs/1412.6980) over the parameters that
    require gradients, with ``torch.optim.Adam``'s semantics: a parameter without a gradient is
    skipped entirely and each parameter counts its own steps, so a part of the network that
    waits (the actor during PPO's critic warm-up) starts with correct bias corrections."""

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
        self.step_counts = [torch.tensor(0.0) for _ in self.params]
        # The fused kernel where torch has one for the device (CPU since torch 2.4, CUDA).
        self.fused = all(p.device.type in ("cpu", "cuda") for p in self.params)

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self) -> None:
        live = [i for i, p in enumerate(self.params) if p.grad is not None]
        if not live:
            return
        adam(
            [self.params[i] for i in live],
            [self.params[i].grad for i in live],
            [self.exp_avg[i] for i in live],
            [self.exp_avg_sq[i] for i in live],
            [],
            [self.step_counts[i] for i in live],
            fused=self.fused,
            amsgrad=False,
            beta1=self.betas[0],
            beta2=self.betas[1],
            lr=self.lr,
            weight_decay=0.0,
            eps=self.eps,
            maximize=False,
        )

    @property
    def steps(self) -> int:
        """Steps taken by the most-updated parameter."""
        return max((int(s) for s in self.step_counts), default=0)

    def state_tensors(self) -> dict[str, Tensor]:
        """The moments and step count of every parameter, by its index."""
        out = {"adam.steps": torch.tensor(self.steps)}
        for i in range(len(self.params)):
            out[f"adam.exp_avg.{i}"] = self.exp_avg[i]
            out[f"adam.exp_avg_sq.{i}"] = self.exp_avg_sq[i]
            out[f"adam.step.{i}"] = self.step_counts[i].clone()
        return out

    def load_state_tensors(self, state: dict[str, Tensor]) -> None:
        for i, p in enumerate(self.params):
            for name in ("exp_avg", "exp_avg_sq"):
                saved = state[f"adam.{name}.{i}"]
                if saved.shape != p.shape:
                    raise ValueError(
                        f"adam.{name}.{i} has shape {tuple(saved.shape)}, "
                        f"parameter has {tuple(p.shape)}"
                    )
            self.exp_avg[i].copy_(state[f"adam.exp_avg.{i}"])
            self.exp_avg_sq[i].copy_(state[f"adam.exp_avg_sq.{i}"])
            # Checkpoints from before per-parameter counts hold one shared count.
            step = float(state.get(f"adam.step.{i}", state["adam.steps"]))
            self.step_counts[i].fill_(step)
