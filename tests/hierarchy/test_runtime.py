"""A hierarchical episode under the virtual clock: System 0 acts every step on whatever is
newest, with exactly the staleness the latencies imply, and never waits."""

import numpy as np

from physiflow.envs.base import ActionSpace, EnvSpec
from physiflow.hierarchy.clock import Timing
from physiflow.hierarchy.runtime import Timings, run_episode


class Clock:
    """A one-env stand-in: its observation is the time, its reward the action it was sent."""

    num_envs = 1
    spec = EnvSpec(
        "clock", {"policy": (1,)}, ActionSpace("continuous", shape=(1,)), 30, control_dt=0.02
    )

    def reset(self):
        self.k = 0
        return {"policy": np.zeros((1, 1))}

    def step(self, action):
        self.k += 1
        obs = {"policy": np.full((1, 1), self.k * 0.02)}
        done = np.array([self.k >= 30])
        return obs, np.asarray(action, dtype=float).reshape(1), np.array([False]), done, {}


def _systems(calls):
    def system2(obs):
        calls.append(("s2", float(obs["policy"][0, 0])))
        return float(obs["policy"][0, 0]), 0, False, None

    def system1(plan, obs):  # targets: the time they are for, from the observation's time
        calls.append(("s1", float(obs["policy"][0, 0])))
        return (float(obs["policy"][0, 0]) + 0.02 * np.arange(5))[:, None]

    def system0(chunk, t, obs):  # -1 until the first chunk, then the target due now
        return np.array([[-1.0 if chunk is None else float(chunk.at(t)[0, 0])]])

    return system2, system1, system0


def test_each_system_reads_the_observation_of_its_own_request_and_never_waits():
    calls = []
    timings = Timings(system2=Timing(0.1, (0.05, 0.05)), system1=Timing(0.04, (0.03, 0.03)))
    episode = run_episode(Clock(), *_systems(calls), timings=timings)
    # System 2 at 0, 0.1, 0.2, ...; its first plan is released at 0.05, so System 1's first
    # request is at the step of 0.06, released at 0.09 (seen at 0.10); then every 0.04 s
    assert [round(t, 2) for s, t in calls if s == "s2"] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert [round(t, 2) for s, t in calls if s == "s1"][:4] == [0.06, 0.1, 0.14, 0.18]
    assert episode.steps == 30 and not episode.terminated
    # System 0 acted at every step; before the first chunk (t < 0.10) it had none, then its
    # chunk is 0.04 or 0.06 s old (released 0.03 s after its observation, seen at the next step)
    age = np.round(episode.chunk_age_s, 2)
    assert np.isnan(age[:5]).all() and set(age[5:]) == {0.04, 0.06}
    # the target it took is the one computed for the time it was taken, however old the chunk:
    # five steps of -1, then the actions 0.02 k for k = 5..29 (sum 8.5)
    assert np.isclose(episode.returns, -5.0 + 8.5)


def test_a_system2_stall_ages_the_plan_but_system0_keeps_acting():
    calls = []
    stalled = Timings(
        system2=Timing(0.1, (0.05, 0.05), stalls=((0.12, 0.3),)),
        system1=Timing(0.04, (0.01, 0.01)),
    )
    episode = run_episode(Clock(), *_systems(calls), timings=stalled)
    assert episode.steps == 30  # System 0 acted at every step through the stall
    # the request of 0.1 works 0.02 s, waits out the stall [0.12, 0.42), then 0.03 s more:
    # released at 0.45; no request starts in the stall, the next at the step of 0.46
    assert [round(t, 2) for s, t in calls if s == "s2"] == [0.0, 0.1, 0.46, 0.56]
    plan_age = np.round(episode.plan_age_s, 2)
    assert plan_age[22] == 0.44  # t = 0.44: still the plan of t = 0
    assert plan_age[23] == 0.36 and plan_age[26] == 0.06  # the plan of 0.1, then of 0.46
    assert [e.kind for e in episode.events].count("stall") == 1
