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

    def __post_init__(self) -> None:
        if self.kind not in ("discrete", "continuous"):
            raise ValueError(f"action kind must be 'discrete' or 'continuous', got {self.kind!r}")

    @property
    def dim(self) -> int:
        """Size of the policy's output: the number of logits or the action dimension."""
        return self.n if self.kind == "discrete" else int(np.prod(self.shape))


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


@runtime_checkable
class BatchedEnv(Protocol):
    num_envs: int
    spec: EnvSpec

    def reset(self, seed: int | None = None) -> Obs: ...

    def step(
        self, action: np.ndarray
    ) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]: ...

    def close(self) -> None: ...
