"""PPO's optimizer: ``torch.optim.Adam`` with a settable learning rate (the schedules set it
every update) and its state as named tensors for ``trainer_state.safetensors``, in the layout
PPO checkpoints have always used, so older runs resume exactly.

What the library costs here (2-core CPU, shared while measured): constructing any
``torch.optim`` optimizer imports TorchDynamo (``add_param_group`` is wrapped in
``torch._disable_dynamo``), 1.3-2.5 s in a fresh process, and a fused step of CartPole's two
64x64 MLPs takes 120-150 us against 30-36 us for the bare kernel. The whole default CartPole
command went from 12.0-12.5 s to 16.3-18.8 s (3 interleaved runs each); the training time that
time-to-solve counts only by the step cost. An Adam in public tensor ops would skip the import,
but steps in 360-500 us, which gives back most of what it saves.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn


class Adam(torch.optim.Adam):
    """``torch.optim.Adam(fused=True)`` over the parameters that require gradients.

    As in any ``torch.optim.Adam``, a parameter without a gradient is skipped entirely and each
    parameter counts its own steps, so a part of the network that waits (the actor during
    PPO's critic warm-up) starts with correct bias corrections."""

    def __init__(
        self,
        params: Iterable[nn.Parameter],
        lr: float,
        betas: tuple[float, float] = (0.9, 0.999),
        eps: float = 1e-8,
    ):
        self.params = [p for p in params if p.requires_grad]
        super().__init__(self.params, lr=lr, betas=betas, eps=eps, fused=True)

    @property
    def lr(self) -> float:
        return self.param_groups[0]["lr"]

    @lr.setter
    def lr(self, value: float) -> None:
        for group in self.param_groups:
            group["lr"] = value

    @property
    def steps(self) -> int:
        """Steps taken by the most-updated parameter."""
        return max((int(s["step"]) for s in self.state.values()), default=0)

    def state_tensors(self) -> dict[str, Tensor]:
        """The moments and step count of every parameter, by its index; a parameter that has
        not stepped yet saves zeros (what Adam would start it from)."""
        state = self.state_dict()["state"]
        out = {"adam.steps": torch.tensor(self.steps)}
        for i, p in enumerate(self.params):
            s = state.get(i)
            out[f"adam.exp_avg.{i}"] = s["exp_avg"] if s else torch.zeros_like(p)
            out[f"adam.exp_avg_sq.{i}"] = s["exp_avg_sq"] if s else torch.zeros_like(p)
            out[f"adam.step.{i}"] = torch.tensor(float(s["step"]) if s else 0.0)
        return out

    def load_state_tensors(self, state: dict[str, Tensor]) -> None:
        per_param = {}
        for i, p in enumerate(self.params):
            for name in ("exp_avg", "exp_avg_sq"):
                saved = state[f"adam.{name}.{i}"]
                if saved.shape != p.shape:
                    raise ValueError(
                        f"adam.{name}.{i} has shape {tuple(saved.shape)}, "
                        f"parameter has {tuple(p.shape)}"
                    )
            # Checkpoints from before per-parameter counts hold one shared count.
            step = float(state.get(f"adam.step.{i}", state["adam.steps"]))
            if step > 0:
                per_param[i] = {
                    "step": torch.tensor(step),
                    # copies: the optimizer updates its state in place
                    "exp_avg": state[f"adam.exp_avg.{i}"].clone(),
                    "exp_avg_sq": state[f"adam.exp_avg_sq.{i}"].clone(),
                }
        full = self.state_dict()
        self.load_state_dict({"state": per_param, "param_groups": full["param_groups"]})
