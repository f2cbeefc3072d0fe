"""Demonstrations for the hierarchy's upper systems, recorded on the free-standing G1: the
scripted expert plays System 1 (``g1-reach-standing`` with ``arm_source="expert"``) and a
System 0 checkpoint keeps the robot standing underneath. Each frame records what System 2 and
System 1 learn from: the head camera, the arm state, the arm targets sent down, the step of
the instruction being carried out and how many it has, whether its goal holds, and whether
the instruction can be carried out at all. Episodes in which the robot fell are dropped."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from physiflow.il.dataset import Feature
from physiflow.il.record import record
from physiflow.utils.loaders import load_policy

FEATURES = {
    "observation.state": Feature("float32", (34,)),
    "action": Feature("float32", (14,)),
    "observation.step": Feature("float32", (1,)),
    "observation.at_goal": Feature("float32", (1,)),
    "observation.possible": Feature("float32", (1,)),
    "observation.num_steps": Feature("float32", (1,)),
}

DEMO_OPTIONS = (
    "arm_source=expert",
    "expert_targets=plan",
    "num_steps=1,3",
    "impossible_prob=0.1",
    "episode_s=12",
)
"""Recording settings: the scripted System 1's own chunks (what the hierarchy runs with
``--vla None``), up to three steps, one instruction in ten impossible, the hierarchy's own
1 kHz physics. Record under the System 0 the hierarchy runs: System 1 reads the arm state
and System 2 the head camera, and both move with the posture System 0 holds (demonstrations
recorded at 500 Hz under ``g1-balance`` scored 0.40 single-step under ``system0-reach`` at
1 kHz and 0.55 under the recording's own System 0 and rate, same model and scenes)."""


def features(scene: str) -> dict[str, Feature]:
    """What a frame of ``scene`` records: on ``g1-reach-wholebody`` the action goes on past
    the arm targets with the walk the expert sent down (base velocity, torso, height)."""
    from physiflow.envs.g1.reach_wholebody import G1ReachWholeBody

    width = 14 + (G1ReachWholeBody.body_command_dim if scene == G1ReachWholeBody.name else 0)
    return {**FEATURES, "action": Feature("float32", (width,))}


def _frame(env, obs, action) -> dict[str, np.ndarray]:
    act = env.arm_now
    if env.body_command_dim:
        act = np.concatenate([act, env.command, env.torso_command], axis=1)
    return {
        "observation.state": env.arm_state(),
        "action": act,
        "observation.step": env.active,
        "observation.at_goal": env.success() & env.possible,
        "observation.possible": env.possible,
        "observation.num_steps": np.array([len(s) for s in env.steps]),
    }


OBSERVATION_OPTIONS = ("palm_frame",)
"""Scene options that change what System 2/1 read: kept with the dataset and its models."""


def record_demos(
    out: Path,
    episodes: int,
    system0: Path,
    seed: int = 0,
    num_envs: int = 16,
    options: tuple[str, ...] = DEMO_OPTIONS,
    compositions=None,
    progress: bool = True,
    templates=None,
    connectors=None,
    scene: str = "g1-reach-standing",
) -> dict:
    """Record ``episodes`` episodes of the scripted System 1 over ``system0`` on ``scene``
    (made with the task option System 0's actions need, if any)."""
    from physiflow.hierarchy.assembly import system0_options

    policy = load_policy(system0)
    options = (*options, *(o for o in system0_options(system0) if o not in options))
    observed = tuple(o for o in options if o.split("=", 1)[0].strip() in OBSERVATION_OPTIONS)
    return record(
        lambda env: policy.actor(env),
        scene,
        episodes,
        Path(out),
        seed=seed,
        num_envs=num_envs,
        progress=progress,
        bind_to_env=True,
        env_options=tuple(options),
        env_kwargs={"compositions": compositions, "templates": templates, "connectors": connectors},
        frame=_frame,
        frame_features=features(scene),
        keep=lambda info, i: not info["fell"][i],
        observation_options=observed,
    )
