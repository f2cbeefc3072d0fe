"""What System 0 does when System 1 goes quiet: the targets it tracks once the newest chunk
has run out (System 1 stalled, crashed or is slower than its chunk).

Within a chunk the targets are the chunk's own. Past its end System 0 holds the last target
for ``hold_s`` (a short hiccup should not make the arms move), then eases to a safe pose over
``ease_s`` (a system that is gone should not leave the arms stretched out while the legs keep
balance), then stays there until a new chunk arrives. Before the first chunk: the safe pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from physiflow.errors import UserError
from physiflow.hierarchy.messages import Chunk


@dataclass(frozen=True)
class Staleness:
    hold_s: float = 0.5
    """Seconds past the chunk's end that its last target is held."""
    ease_s: float = 1.0
    """Seconds over which the targets then move, linearly, to the safe pose."""

    def __post_init__(self) -> None:
        for name in ("hold_s", "ease_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise UserError(f"{name} must be finite and >= 0, got {value}")


def upper_body_targets(
    chunk: Chunk | None,
    t: float,
    safe_pose: np.ndarray,
    staleness: Staleness = Staleness(),  # noqa: B008 - frozen
    lookahead: int = 0,
) -> np.ndarray:
    """The targets for time ``t`` and the ``lookahead`` control steps after it,
    [1 + lookahead, dim], from the newest ``chunk`` (None: there has been none yet)."""
    safe = np.asarray(safe_pose, dtype=np.float64)
    if chunk is None:
        return np.repeat(safe[None], 1 + lookahead, axis=0)
    dt = chunk.dt
    rows = []
    for j in range(1 + lookahead):
        tj = t + j * dt
        if tj < chunk.end - 1e-9:
            rows.append(chunk.at(tj)[0])
            continue
        late = tj - chunk.end - staleness.hold_s  # how long the hold has been over
        if staleness.ease_s > 0:
            w = min(max(late / staleness.ease_s, 0.0), 1.0)
        else:
            w = 1.0 if late >= 0 else 0.0
        rows.append((1.0 - w) * chunk.targets[-1] + w * safe)
    return np.stack(rows)
