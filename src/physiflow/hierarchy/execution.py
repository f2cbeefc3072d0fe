"""How System 0 turns the chunks System 1 releases into the arm targets of each control step,
when every chunk arrives some delay after the observation it was computed from.

- ``sync``: the robot pauses while System 1 computes. From a request until its chunk is
  released the targets hold still; the new chunk is then played from its first row.
- ``latest``: the newest chunk, indexed by the time since its observation (the rows that fell
  due during the delay are skipped); a jump wherever two chunks disagree.
- ``ensemble``: temporal ensembling (ACT): every chunk that covers a time votes for it, the
  older ones weighted higher (``exp(-m * i)``, i = 0 for the oldest).
- ``rtc``: real-time chunking (Black et al. 2025): when System 1 is asked, the rows of the
  current plan that will be executed before its answer can arrive are frozen and handed to it
  (``guide``); it inpaints the rest of its new chunk to continue them (guided flow sampling),
  and the new chunk is then indexed by time, as ``latest``.

Past the end of the newest chunk, every mode falls back to ``safety.upper_body_targets``:
hold the last target, then ease to the safe pose.

``newest_columns`` trailing columns (the whole-body scene's base velocity and torso command)
follow the newest chunk in every mode, as ``latest``: they are set points of System 0's own
feedback loop, and a vote over chunks computed up to a second apart delays the upper systems'
steering. Ensembled, the walk's velocity fell into the range where the whole-body student
hardly moves and Psi0 stopped short: 0.67 of 100 held-out walk-to-reach scenes, against 0.81
for ``latest`` and 0.90 with these columns from the newest chunk.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physiflow.errors import UserError
from physiflow.hierarchy.messages import Chunk
from physiflow.hierarchy.safety import Staleness, upper_body_targets

MODES = ("sync", "latest", "ensemble", "rtc")


def mean_squared_jerk(rows: np.ndarray, dt: float) -> float | None:
    """Motion smoothness of targets executed every ``dt`` s, rows [T, dim]: the mean over
    steps and dimensions of the squared third finite difference divided by dt^3 (jerk,
    e.g. rad/s^3, squared); None for fewer than four rows."""
    rows = np.asarray(rows, dtype=np.float64)
    if len(rows) < 4:
        return None
    return float(((np.diff(rows, n=3, axis=0) / dt**3) ** 2).mean())


@dataclass
class Guide:
    """What a real-time-chunking request hands System 1: ``targets`` [n, dim], the rest of
    the plan being executed, due at ``t0, t0 + dt, ...``; its first ``frozen`` rows will run
    before the new chunk can arrive, so the new chunk must start with them."""

    t0: float
    targets: np.ndarray
    frozen: int

    def inpainting(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """(target [horizon, dim], weights [horizon]) for guided sampling: the frozen rows at
        weight 1, the rest of the plan being replaced at RTC's exponentially decaying soft
        weights, nothing after it (the plan's last row repeated, weight 0)."""
        target = np.repeat(self.targets[-1:], horizon, axis=0)
        k = min(len(self.targets), horizon)
        target[:k] = self.targets[:k]
        weights = np.zeros(horizon)
        frozen = min(self.frozen, horizon)
        weights[:frozen] = 1.0
        rest = np.arange(k - frozen, dtype=np.float64)
        if len(rest):
            c = 1.0 - (rest + 1) / (len(rest) + 1)
            weights[frozen:k] = c * (np.exp(c) - 1) / (np.e - 1)
        return target, weights


class Executor:
    def __init__(
        self,
        mode: str,
        safe_pose: np.ndarray,
        lookahead: int,
        staleness: Staleness = Staleness(),  # noqa: B008 - frozen
        ensemble_m: float = 0.1,
        rtc_freeze_s: float = 0.1,
        newest_columns: int = 0,
    ):
        if mode not in MODES:
            raise UserError(f"execution mode must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode, self.safe = mode, np.asarray(safe_pose, dtype=np.float64)
        self.lookahead, self.staleness = lookahead, staleness
        self.m, self.freeze_s = ensemble_m, rtc_freeze_s
        if newest_columns < 0:
            raise UserError(f"newest_columns must be >= 0, got {newest_columns}")
        self.newest_columns = newest_columns
        self.chunks: list[Chunk] = []  # released, oldest first (ensemble keeps several)
        self.hold: np.ndarray | None = None  # sync: the targets held while waiting
        self.offset: dict[int, float] = {}  # sync: chunk id -> when its first row plays
        self.last: np.ndarray | None = None  # the targets of the last step
        self.jumps: list[float] = []
        """At each step where a new chunk took over: the largest change of a target (rad)."""
        self.executed: list[np.ndarray] = []
        """The targets of each step, as played (for ``mean_squared_jerk``)."""

    # -- what the runtime tells it ----------------------------------------------------------
    def requested(self, t: float) -> Guide | None:
        """System 1 was asked at ``t``; for ``rtc``, the rows it must continue."""
        if self.mode == "sync" and self.last is not None:
            self.hold = self.last[0].copy()
        if self.mode != "rtc" or not self.chunks:
            return None
        newest = self.chunks[-1]
        frozen = max(1, int(round(self.freeze_s / newest.dt)))
        left = max(frozen, int(round((newest.end - t) / newest.dt)))
        rows = upper_body_targets(newest, t, self.safe, self.staleness, left - 1)
        return Guide(t, rows, frozen)

    def _receive(self, chunk: Chunk, t: float) -> None:
        if self.chunks and chunk is self.chunks[-1]:
            return
        if self.mode == "sync":
            # Played from its first row at the step it arrived in.
            self.offset[id(chunk)] = t
            self.hold = None
            self.chunks = [chunk]
        elif self.mode == "ensemble":
            self.chunks = [c for c in self.chunks if c.end > t] + [chunk]
        else:
            self.chunks = [chunk]

    # -- what System 0 asks -----------------------------------------------------------------
    def targets(self, chunk: Chunk | None, t: float) -> np.ndarray:
        """The arm targets for ``t`` and the ``lookahead`` steps after it [1 + lookahead, dim],
        given the newest released ``chunk``."""
        new = chunk is not None and not (self.chunks and chunk is self.chunks[-1])
        if chunk is not None:
            self._receive(chunk, t)
        out = self._targets(t)
        if new and self.last is not None and len(self.chunks) and self.hold is None:
            self.jumps.append(float(np.abs(out[0] - self.last[0]).max()))
        self.last = out
        self.executed.append(out[0].copy())
        return out

    def _targets(self, t: float) -> np.ndarray:
        if not self.chunks:
            return upper_body_targets(None, t, self.safe, self.staleness, self.lookahead)
        newest = self.chunks[-1]
        if self.mode == "sync":
            if self.hold is not None:  # paused: waiting for the chunk asked for
                return np.repeat(self.hold[None], 1 + self.lookahead, axis=0)
            shift = self.offset[id(newest)] - newest.t_obs
            played = Chunk(newest.t_obs + shift, newest.t_release, newest.targets, newest.dt)
            return upper_body_targets(played, t, self.safe, self.staleness, self.lookahead)
        if self.mode in ("latest", "rtc") or len(self.chunks) == 1:
            return upper_body_targets(newest, t, self.safe, self.staleness, self.lookahead)
        # Every chunk that covers a time votes for it; i counts the live chunks older than it
        # at that time (all times of the window at once).
        times = t + np.arange(1 + self.lookahead) * newest.dt
        t_obs = np.array([c.t_obs for c in self.chunks])[:, None]
        ends = np.array([c.end for c in self.chunks])[:, None]
        live = (t_obs - 1e-9 <= times) & (times < ends - 1e-9)
        w = np.exp(-self.m * (np.cumsum(live, axis=0) - 1)) * live
        acc = np.zeros((len(times), newest.targets.shape[1]))
        for c, wc in zip(self.chunks, w, strict=True):
            k = np.floor((times - c.t_obs) / c.dt + 1e-9).astype(int)
            acc += wc[:, None] * c.targets[np.clip(k, 0, len(c.targets) - 1)]
        total = w.sum(0)
        rows = acc / np.maximum(total, 1e-12)[:, None]
        for j in np.flatnonzero(total == 0):  # no chunk covers it: hold, then ease to rest
            rows[j] = upper_body_targets(newest, times[j], self.safe, self.staleness)[0]
        if self.newest_columns:
            k = self.newest_columns
            latest = upper_body_targets(newest, t, self.safe, self.staleness, self.lookahead)
            rows[:, -k:] = latest[:, -k:]
        return rows
