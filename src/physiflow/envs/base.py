"""The batched environment contract (DESIGN.md).

All arrays are batched over ``num_envs``. ``step`` resets finished environments itself, in the
same call: the observation it returns for a finished environment is already the first of the
next episode, and the last observation of the finished episode is in ``info["final_obs"]``
(rows are meaningful only where ``terminated | truncated``). ``terminated`` means a terminal
state (a fall, the pole down): not bootstrapped. ``truncated`` means a time limit: bootstrapped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from physiflow.errors import UserError

Obs = dict[str, np.ndarray]
"""Named observation groups: ``policy`` always; ``privileged`` where a task has one."""


@dataclass(frozen=True)
class ActionSpace:
    """Either ``discrete`` with ``n`` choices or ``continuous`` with a box of ``shape``."""

    kind: str
    n: int = 0
    shape: tuple[int, ...] = ()
    low: tuple[float, ...] = ()
    high: tuple[float, ...] = ()
    reference: str = ""
    """What an action is an offset from, where a task offers a choice: the task option that
    chose it (``posture_prior=true``; several options are separated by spaces), or "" for the
    task's only meaning. A policy drives only envs whose actions mean what its training env's
    did."""

    def __post_init__(self) -> None:
        if self.kind not in ("discrete", "continuous"):
            raise ValueError(f"action kind must be 'discrete' or 'continuous', got {self.kind!r}")

    @property
    def dim(self) -> int:
        """Size of the policy's output: the number of logits or the action dimension."""
        return self.n if self.kind == "discrete" else int(np.prod(self.shape))

    @property
    def bounded(self) -> bool:
        """A continuous box whose every bound is finite."""
        return self.kind == "continuous" and bool(np.isfinite([*self.low, *self.high]).all())


@dataclass(frozen=True)
class Reflection:
    """A left-right mirror of one vector as a signed permutation:
    ``mirrored[..., i] = sign[i] * x[..., perm[i]]``. It is an involution (applied twice it
    is the identity), which the constructor checks."""

    perm: tuple[int, ...]
    sign: tuple[float, ...]

    def __post_init__(self) -> None:
        perm, sign = np.asarray(self.perm, dtype=np.int64), np.asarray(self.sign)
        n = len(perm)
        if len(sign) != n or sorted(perm.tolist()) != list(range(n)):
            raise ValueError("a reflection needs a permutation of range(n) and n signs")
        if not (perm[perm] == np.arange(n)).all() or not (sign * sign[perm] == 1).all():
            raise ValueError("a reflection must be its own inverse")

    def __call__(self, x):
        """Mirror the last axis of a NumPy array or torch tensor."""
        if isinstance(x, np.ndarray):
            return x[..., list(self.perm)] * np.asarray(self.sign, dtype=x.dtype)
        import torch

        perm = torch.as_tensor(self.perm, device=x.device)
        return x.index_select(-1, perm) * torch.as_tensor(self.sign, dtype=x.dtype, device=x.device)

    @staticmethod
    def concat(*parts: Reflection) -> Reflection:
        """The reflection of concatenated vectors, each mirrored by its own part."""
        perm: list[int] = []
        sign: list[float] = []
        for part in parts:
            perm += [len(sign) + i for i in part.perm]
            sign += list(part.sign)
        return Reflection(tuple(perm), tuple(sign))


@dataclass(frozen=True)
class Mirror:
    """How observations and actions map under the task's left-right symmetry (for symmetry
    losses): a reflection per observation group that has one, and one for the action."""

    obs: dict[str, Reflection]
    action: Reflection


@dataclass(frozen=True)
class EnvSpec:
    """What a learner must know about an env before it sees a step."""

    name: str
    obs_shapes: dict[str, tuple[int, ...]]
    action_space: ActionSpace
    max_episode_steps: int
    control_dt: float = 0.02
    has_success: bool = False
    extras: dict[str, Any] = field(default_factory=dict)
    mirror: Mirror | None = None
    """The left-right symmetry of observations and actions, where the task has one."""


def checked_actions(action, num_envs: int, dim: int, episode_step: np.ndarray) -> np.ndarray:
    """``action`` as float64 ``[num_envs, dim]``, or a one-line error: a wrong shape, or a NaN
    or infinite entry (named by env index and episode step), which would otherwise reach the
    PD targets and corrupt the simulation without a trace."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (num_envs, dim):
        raise UserError(f"action has shape {a.shape}, expected ({num_envs}, {dim})")
    bad = ~np.isfinite(a)
    if bad.any():
        env, j = (int(i) for i in np.argwhere(bad)[0])
        raise UserError(
            f"action for env {env} at episode step {int(episode_step[env])} is {a[env, j]} "
            f"(component {j}); expected finite values"
        )
    return a


@runtime_checkable
class BatchedEnv(Protocol):
    num_envs: int
    spec: EnvSpec

    def reset(self, seed: int | None = None) -> Obs: ...

    def step(
        self, action: np.ndarray
    ) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...

    def close(self) -> None: ...
