"""What the systems send each other. Every message carries the simulation time of the
observation it was computed from (``t_obs``) and the time it became available to its consumer
(``t_release``); a consumer uses the newest released message and never waits."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Plan:
    """System 2 -> System 1: the conditioning System 1 consumes (Psi0: the VLA backbone's
    cached prefix; PhysiFlow: the CVAE latent z) and where the instruction stands."""

    t_obs: float
    t_release: float
    conditioning: Any
    step: int = 0
    """The active step of a multi-step instruction."""
    done: bool = False
    refused: str | None = None
    """Why the instruction cannot be carried out, when it cannot."""


@dataclass(frozen=True)
class Chunk:
    """System 1 -> System 0: ``targets[k]`` is the target for time ``t_obs + k * dt``."""

    t_obs: float
    t_release: float
    targets: np.ndarray
    """[H, dim]."""
    dt: float

    def index(self, t: float) -> int:
        """The row of ``targets`` due at time ``t`` (the last one once the chunk runs out)."""
        k = int(np.floor((t - self.t_obs) / self.dt + 1e-9))
        return min(max(k, 0), len(self.targets) - 1)

    def at(self, t: float, lookahead: int = 0) -> np.ndarray:
        """The targets due at ``t`` and the ``lookahead`` steps after it, [1 + lookahead, dim]
        (rows past the chunk's end repeat its last row)."""
        k = self.index(t)
        rows = np.minimum(np.arange(k, k + 1 + lookahead), len(self.targets) - 1)
        return self.targets[rows]

    @property
    def end(self) -> float:
        """The time after which the chunk has no target of its own left."""
        return self.t_obs + len(self.targets) * self.dt
