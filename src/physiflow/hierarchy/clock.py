"""The virtual clock: each upper system as a channel with a period, a seeded latency
distribution and a fault schedule, stepped by the control loop's simulation time.

A system works on one request at a time. A request made at time t reads the observation of
time t; its result is released at t + latency, where the latency is drawn per request. During
a stall the system makes no progress: a request in flight is released later by the stall's
overlap with it, and no new request starts. After a crash nothing is released again. The
consumer asks for the newest released message at its own time and never waits; the result is
deterministic for a given seed, so every curve can be reproduced exactly.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from physiflow.errors import UserError


@dataclass(frozen=True)
class Timing:
    """How one system behaves in time."""

    period_s: float
    """Seconds between the starts of its requests (when it is not still busy)."""
    latency_s: tuple[float, float] = (0.0, 0.0)
    """Compute time of one request, drawn uniformly from [low, high]."""
    stalls: tuple[tuple[float, float], ...] = ()
    """(start, duration) pairs in seconds of simulation time: the system freezes."""
    crash_s: float | None = None
    """From this time on the system is gone: nothing is released any more."""

    def __post_init__(self) -> None:
        lo, hi = self.latency_s
        if not (self.period_s > 0 and math.isfinite(self.period_s)):
            raise UserError(f"period_s must be finite and > 0, got {self.period_s}")
        if not (0 <= lo <= hi and math.isfinite(hi)):
            raise UserError(
                f"latency_s must be finite (low, high), 0 <= low <= high, got {(lo, hi)}"
            )
        for start, duration in self.stalls:
            if not (start >= 0 and duration > 0):
                raise UserError(
                    f"a stall needs start >= 0 and duration > 0, got {(start, duration)}"
                )


@dataclass(frozen=True)
class Event:
    """One line of an episode's timeline (``events.jsonl``)."""

    t: float
    system: str
    kind: str
    """``request``, ``release``, ``stall``, ``crash``."""
    detail: dict[str, Any]


class Channel:
    """One producer under the virtual clock, and the newest message it has released."""

    def __init__(self, name: str, timing: Timing, seed: int = 0):
        self.name, self.timing = name, timing
        self.rng = np.random.default_rng(seed)
        self.events: list[Event] = []
        self.pending: tuple[float, Any] | None = None  # (release time, message)
        self.released: Any = None
        self.next_request = 0.0
        self._marked: set[tuple[str, float]] = set()

    # -- faults -------------------------------------------------------------------------------
    def _finish_time(self, start: float, work: float) -> float:
        """When ``work`` seconds of compute begun at ``start`` end, stalls excluded."""
        t = start
        for s0, duration in sorted(self.timing.stalls):
            s1 = s0 + duration
            if s1 <= t:
                continue
            if s0 >= t + work:
                break
            if s0 > t:  # work until the stall, then wait it out
                work -= s0 - t
            t = s1
        return t + work

    def _stalled(self, t: float) -> tuple[float, float] | None:
        for s0, duration in self.timing.stalls:
            if s0 <= t < s0 + duration:
                return s0, duration
        return None

    def crashed(self, t: float) -> bool:
        return self.timing.crash_s is not None and t >= self.timing.crash_s

    def _mark(self, t: float) -> None:
        stall = self._stalled(t)
        if stall is not None and ("stall", stall[0]) not in self._marked:
            self._marked.add(("stall", stall[0]))
            self.events.append(Event(stall[0], self.name, "stall", {"duration_s": stall[1]}))
        if self.crashed(t) and ("crash", 0.0) not in self._marked:
            self._marked.add(("crash", 0.0))
            self.events.append(Event(self.timing.crash_s, self.name, "crash", {}))

    # -- the clock ----------------------------------------------------------------------------
    def newest(self, t: float) -> Any:
        """The newest message released at or before ``t`` (None before the first)."""
        self._mark(t)
        if self.pending is not None and self.pending[0] <= t:
            release, message = self.pending
            self.pending = None
            if not self.crashed(release):
                self.released = message
                self.events.append(Event(release, self.name, "release", {}))
        return self.released

    def due(self, t: float) -> bool:
        """Whether the system starts a request at ``t``: its period has come round, it is not
        busy, not stalled and not crashed."""
        self.newest(t)
        return (
            self.pending is None
            and t + 1e-9 >= self.next_request
            and self._stalled(t) is None
            and not self.crashed(t)
        )

    def submit(self, t: float, compute: Callable[[float, float], Any]) -> float:
        """Start a request at ``t``: ``compute(t_obs, t_release)`` builds the message from the
        observation of time ``t``; it becomes visible at the returned release time."""
        lo, hi = self.timing.latency_s
        latency = float(self.rng.uniform(lo, hi)) if hi > lo else lo
        release = self._finish_time(t, latency)
        self.pending = (release, compute(t, release))
        self.next_request = t + self.timing.period_s
        self.events.append(Event(t, self.name, "request", {"release": release}))
        return release
