"""AdamW for the supervised trainers (BC, distillation, the VLA), from ``torch.optim``.

Weight decay applies to weight matrices only: biases, normalisation gains and embedding
tables are left undecayed (as in nanoGPT and most transformer recipes since BERT), since
shrinking them toward zero regularises nothing useful and hurts the norms' scale.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

_NO_DECAY = (nn.Embedding, nn.LayerNorm, nn.GroupNorm, nn.modules.batchnorm._BatchNorm)
if hasattr(nn, "RMSNorm"):
    _NO_DECAY = (*_NO_DECAY, nn.RMSNorm)


def param_groups(modules: Iterable[nn.Module], weight_decay: float) -> list[dict]:
    """Two groups over the trainable parameters of ``modules``: decayed weight matrices and
    undecayed biases, norms and embeddings."""
    exempt: set[int] = set()
    decay, no_decay, seen = [], [], set()
    modules = list(modules)
    for module in modules:
        for m in module.modules():
            if isinstance(m, _NO_DECAY):
                exempt.update(id(p) for p in m.parameters(recurse=False))
    for module in modules:
        for p in module.parameters():
            if not p.requires_grad or id(p) in seen:
                continue
            seen.add(id(p))
            (no_decay if p.ndim < 2 or id(p) in exempt else decay).append(p)
    return [
        {"params": decay, "weight_decay": weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]


def adamw(
    modules: Iterable[nn.Module], lr: float, weight_decay: float = 0.0, **kwargs
) -> torch.optim.AdamW:
    """``torch.optim.AdamW`` over ``param_groups(modules, weight_decay)``."""
    return torch.optim.AdamW(param_groups(modules, weight_decay), lr=lr, **kwargs)


def set_lr(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


def optimizer_state(optimizer: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    """The optimizer's per-parameter state as flat named tensors (safetensors, no pickle):
    ``optim.<param index>.<name>``; hyperparameters live in the config."""
    out = {}
    for index, state in optimizer.state_dict()["state"].items():
        for name, value in state.items():
            out[f"optim.{index}.{name}"] = torch.as_tensor(value)
    return out


def load_optimizer_state(optimizer: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]):
    """Inverse of ``optimizer_state`` (other keys in ``tensors`` are ignored)."""
    sd = optimizer.state_dict()
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    sd["state"] = state
    optimizer.load_state_dict(sd)


def check_step_size(lr: float, weight_decay: float) -> None:
    """One-line errors for an unusable ``--lr`` or ``--weight-decay`` (every trainer's)."""
    import math

    from physiflow.errors import UserError

    if not (lr > 0 and math.isfinite(lr)):
        raise UserError(f"--lr must be > 0, got {lr}")
    if weight_decay < 0:
        raise UserError(f"--weight-decay must be >= 0, got {weight_decay}")
