"""One hierarchical episode under the virtual clock.

Every control step (System 0's period, the env's ``control_dt``): System 2 starts a request if
it is due, System 1 starts one from System 2's newest plan if it is due, and System 0 acts on
System 1's newest chunk — the request of a system reads the observation of the step it starts
in, and its result is used only once its release time has come. Nothing waits for anything: a
slow or stalled upper system only makes the messages below it older, which is the property
the triple-system design exists for.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physiflow.hierarchy.clock import Channel, Event, Timing
from physiflow.hierarchy.messages import Chunk, Plan

# System 2: observation -> (conditioning, step, done, refused)
System2 = Callable[[dict[str, np.ndarray]], tuple[Any, int, bool, "str | None"]]
# System 1: (newest plan, observation) -> targets [H, dim], one per control step
System1 = Callable[[Plan, dict[str, np.ndarray]], np.ndarray]
# System 0: (newest chunk or None, time, observation) -> action for the env
System0 = Callable[["Chunk | None", float, dict[str, np.ndarray]], np.ndarray]


@dataclass(frozen=True)
class Timings:
    """When each upper system runs and how long it takes (System 0 runs every control step)."""

    system2: Timing = field(default_factory=lambda: Timing(0.1, (0.05, 0.1)))
    """10 Hz, 50-100 ms a request (a VLA backbone on a CPU)."""
    system1: Timing = field(default_factory=lambda: Timing(0.02, (0.005, 0.015)))
    """50 Hz, 5-15 ms a chunk."""


@dataclass
class Episode:
    """What happened: the timeline, and per control step the age of what System 0 acted on."""

    events: list[Event]
    chunk_age_s: np.ndarray
    """Time since the observation of the chunk System 0 used (NaN before the first chunk)."""
    plan_age_s: np.ndarray
    returns: float
    steps: int
    terminated: bool


def run_episode(
    env,
    system2: System2,
    system1: System1,
    system0: System0,
    timings: Timings = Timings(),  # noqa: B008 - frozen
    max_steps: int | None = None,
    seed: int = 0,
) -> Episode:
    """Run one episode of a one-env batched ``env`` (until it ends or ``max_steps``)."""
    if env.num_envs != 1:
        raise ValueError(f"a hierarchical episode drives one env, got num_envs={env.num_envs}")
    dt = env.spec.control_dt
    s2 = Channel("system2", timings.system2, seed)
    s1 = Channel("system1", timings.system1, seed + 1)
    steps = max_steps or env.spec.max_episode_steps
    chunk_age, plan_age = np.full(steps, np.nan), np.full(steps, np.nan)
    obs, total, terminated, k = env.reset(), 0.0, False, 0
    for k in range(steps):
        t = k * dt
        if s2.due(t):
            s2.submit(t, lambda t_obs, t_rel, o=obs: Plan(t_obs, t_rel, *system2(o)))
        plan = s2.newest(t)
        if plan is not None and s1.due(t):
            s1.submit(t, lambda t_obs, t_rel, p=plan, o=obs: Chunk(t_obs, t_rel, system1(p, o), dt))
        chunk = s1.newest(t)
        if plan is not None:
            plan_age[k] = t - plan.t_obs
        if chunk is not None:
            chunk_age[k] = t - chunk.t_obs
        obs, reward, term, trunc, _ = env.step(system0(chunk, t, obs))
        total += float(reward[0])
        if term[0] or trunc[0]:
            terminated = bool(term[0])
            break
    events = sorted(s2.events + s1.events, key=lambda e: (e.t, e.system))
    n = k + 1
    return Episode(events, chunk_age[:n], plan_age[:n], total, n, terminated)
