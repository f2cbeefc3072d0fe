"""One hierarchical episode, under the virtual clock (``run_episode``) or paced to the wall
clock with the upper systems served elsewhere (``run_episode_realtime``).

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
    success: bool = False
    fell: bool = False
    refused: str | None = None
    """System 2's refusal, if it refused the instruction."""
    plan_step: np.ndarray | None = None
    """Per control step: the instruction step of System 2's newest plan (-1 before one)."""
    task_step: np.ndarray | None = None
    """Per control step: the step the env's success tests say is being carried out."""


def run_episode(
    env,
    system2: System2,
    system1: System1,
    system0: System0,
    timings: Timings = Timings(),  # noqa: B008 - frozen
    max_steps: int | None = None,
    seed: int = 0,
    observe: Callable[[Any, str, float], Any] | None = None,
    executor=None,
    reset: bool = True,
    on_step: Callable[[int, float], None] | None = None,
) -> Episode:
    """Run one episode of a one-env batched ``env`` (until it ends or ``max_steps``).

    ``observe(env, system, t)`` is what System 2 / System 1 read at a request (default: the
    env's observation). With an ``executor`` (``execution.Executor``), System 1 is called as
    ``system1(plan, obs, guide)`` with the executor's guide for the request. ``on_step(k, t)``
    is called after each control step (videos)."""
    if env.num_envs != 1:
        raise ValueError(f"a hierarchical episode drives one env, got num_envs={env.num_envs}")
    dt = env.spec.control_dt
    s2 = Channel("system2", timings.system2, seed)
    s1 = Channel("system1", timings.system1, seed + 1)
    steps = max_steps or env.spec.max_episode_steps
    chunk_age, plan_age = np.full(steps, np.nan), np.full(steps, np.nan)
    plan_step, task_step = np.full(steps, -1), np.full(steps, -1)
    extra: list[Event] = []
    obs = env.reset() if reset else env._obs()
    total, terminated, success, fell, refused, k = 0.0, False, False, False, None, 0
    last_plan = None

    def seen(system: str, t: float, o):
        return o if observe is None else observe(env, system, t)

    def plan_of(t_obs, t_rel, o):
        return Plan(t_obs, t_rel, *system2(o))

    def chunk_of(t_obs, t_rel, p, o, guide):
        targets = system1(p, o) if executor is None else system1(p, o, guide)
        return Chunk(t_obs, t_rel, targets, dt)

    for k in range(steps):
        t = k * dt
        if s2.due(t):
            o2 = seen("system2", t, obs)
            s2.submit(t, lambda t_obs, t_rel, o=o2: plan_of(t_obs, t_rel, o))
        plan = s2.newest(t)
        if plan is not None and plan is not last_plan:
            if last_plan is None or plan.step != last_plan.step:
                extra.append(Event(t, "system2", "step", {"step": plan.step}))
            if plan.done and (last_plan is None or not last_plan.done):
                extra.append(Event(t, "system2", "done", {}))
            if plan.refused and refused is None:
                refused = plan.refused
                extra.append(Event(t, "system2", "refuse", {"why": plan.refused}))
            last_plan = plan
        if plan is not None and s1.due(t):
            o1 = seen("system1", t, obs)
            guide = None if executor is None else executor.requested(t)
            s1.submit(
                t, lambda t_obs, t_rel, p=plan, o=o1, g=guide: chunk_of(t_obs, t_rel, p, o, g)
            )
        chunk = s1.newest(t)
        if plan is not None:
            plan_age[k] = t - plan.t_obs
            plan_step[k] = plan.step
        if chunk is not None:
            chunk_age[k] = t - chunk.t_obs
        if hasattr(env, "active"):
            task_step[k] = int(env.active[0])
        obs, reward, term, trunc, info = env.step(system0(chunk, t, obs))
        total += float(reward[0])
        if on_step is not None and not (term[0] or trunc[0]):
            on_step(k, t + dt)
        if "step_done" in info and info["step_done"][0]:
            extra.append(Event(t + dt, "env", "step_done", {"step": int(task_step[k])}))
        if term[0] or trunc[0]:
            terminated = bool(term[0])
            success = bool(info.get("success", trunc)[0])
            fell = bool(info.get("fell", term)[0]) if "fell" in info else False
            if fell:
                extra.append(Event(t + dt, "system0", "fall", {}))
            break
    events = sorted(s2.events + s1.events + extra, key=lambda e: (e.t, e.system))
    n = k + 1
    return Episode(
        events,
        chunk_age[:n],
        plan_age[:n],
        total,
        n,
        terminated,
        success,
        fell,
        refused,
        plan_step[:n],
        task_step[:n],
    )


@dataclass
class RealEpisode:
    """An episode under the real clock: what the virtual ``Episode`` records, plus how well
    System 0 kept its period."""

    steps: int
    returns: float
    terminated: bool
    chunk_age_s: np.ndarray
    lateness_s: np.ndarray
    """Per control step: how late it started against its slot on the wall clock."""
    work_s: np.ndarray
    """Per control step: System 0's act and the physics step."""
    missed_deadlines: int
    """Steps whose work ended after the next step was due."""
    real_time_factor: float
    """Simulated seconds per wall-clock second (1 when the loop keeps up)."""
    success: bool = False
    fell: bool = False
    events: list[Event] = field(default_factory=list)


def run_episode_realtime(
    env,
    system2,
    system1,
    system0: System0,
    period2_s: float = 0.1,
    period1_s: float = 0.02,
    max_steps: int | None = None,
    observe: Callable[[Any, str, float], Any] | None = None,
    executor=None,
    reset: bool = True,
    on_step: Callable[[int, float], None] | None = None,
) -> RealEpisode:
    """Run one episode with System 0 and the physics paced to the wall clock, System 2 and
    System 1 served elsewhere (``transport.RemoteChannel``s): each gets a request when its
    period has come round and it has answered the previous one; System 0 acts every step on
    the newest chunk that has arrived, whatever the others are doing. ``observe``,
    ``executor`` and ``on_step`` as for ``run_episode`` (the executor's guide travels with
    System 1's request); ``on_step`` also injects faults (kills a system's process)."""
    import time

    if env.num_envs != 1:
        raise ValueError(f"a hierarchical episode drives one env, got num_envs={env.num_envs}")
    dt = env.spec.control_dt
    steps = max_steps or env.spec.max_episode_steps
    lateness, work, age = np.zeros(steps), np.zeros(steps), np.full(steps, np.nan)
    obs = env.reset() if reset else env._obs()
    total, terminated, success, fell, missed, k = 0.0, False, False, False, 0, 0
    events: list[Event] = []
    next2 = next1 = 0.0
    start = time.perf_counter()
    for k in range(steps):
        due = start + k * dt
        while (now := time.perf_counter()) < due:  # sleep most of the wait, spin the end
            if due - now > 0.002:
                time.sleep(due - now - 0.001)
        lateness[k] = now - due
        t = k * dt
        if t + 1e-9 >= next2 and system2.in_flight == 0:
            system2.submit(obs if observe is None else observe(env, "system2", t), t)
            events.append(Event(t, "system2", "request", {}))
            next2 = t + period2_s
        plan = system2.newest()
        if plan is not None and t + 1e-9 >= next1 and system1.in_flight == 0:
            o1 = obs if observe is None else observe(env, "system1", t)
            if executor is not None:
                guide = executor.requested(t)
                if guide is not None:
                    o1 = {
                        **o1,
                        "guide_targets": guide.targets,
                        "guide_frozen": np.array(guide.frozen),
                    }
            system1.submit(o1, t, plan)
            events.append(Event(t, "system1", "request", {}))
            next1 = t + period1_s
        chunk = system1.newest()
        if chunk is not None:
            age[k] = t - chunk.t_obs
        obs, reward, term, trunc, info = env.step(system0(chunk, t, obs))
        total += float(reward[0])
        end = time.perf_counter()
        work[k] = end - now
        missed += int(end > due + dt)
        if on_step is not None:
            on_step(k, t + dt)
        if term[0] or trunc[0]:
            terminated = bool(term[0])
            success = bool(info.get("success", trunc)[0])
            fell = bool(info["fell"][0]) if "fell" in info else False
            break
    n = k + 1
    wall = time.perf_counter() - start
    return RealEpisode(
        n,
        total,
        terminated,
        age[:n],
        lateness[:n],
        work[:n],
        missed,
        n * dt / max(wall, 1e-9),
        success,
        fell,
        events,
    )
