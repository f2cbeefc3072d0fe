"""``physiflow bench env``: env control steps per second against the bare physics rate."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from physiflow.envs.registry import make
from physiflow.errors import UserError


@dataclass(frozen=True)
class Args:
    """Env control steps per second, beside the bare physics rate of the same model."""

    env: str = "g1-stand"
    num_envs: int = 64
    seconds: float = 3.0
    env_option: tuple[str, ...] = ()
    """Task options PATH=VALUE for the g1-* envs, e.g. ``physics=warp`` or ``sim_dt=0.001``."""

    def __post_init__(self) -> None:
        if self.num_envs < 1 or not self.seconds > 0:
            raise UserError("--num-envs must be >= 1 and --seconds > 0")


def run(args: Args) -> dict:
    return bench_env(args.env, args.num_envs, args.seconds, options=args.env_option)


def _zero_action(env) -> np.ndarray:
    space = env.spec.action_space
    if space.kind == "discrete":
        return np.zeros(env.num_envs, dtype=np.int64)
    return np.zeros((env.num_envs, *space.shape), dtype=np.float32)


def bench_env(
    name: str, num_envs: int, seconds: float = 3.0, seed: int = 0, options: tuple[str, ...] = ()
) -> dict:
    """Steps with zero actions (auto-reset included) for ``seconds``; where the env has a MuJoCo
    model, also times a bare single-thread ``mj_step`` loop on the same model and substeps."""
    env = make(name, num_envs=num_envs, seed=seed, **({"options": options} if options else {}))
    env.reset()
    action = _zero_action(env)
    for _ in range(5):
        env.step(action)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(action)
        steps += num_envs
    rate = steps / (time.perf_counter() - start)
    result = {"env": name, "num_envs": num_envs, "control_steps_per_s": round(rate, 1)}
    sim = getattr(env, "sim", None)
    if sim is not None:
        from physiflow.envs.g1.sim import raw_step_rate

        robot = env.robot
        raw = raw_step_rate(
            robot.model, num_envs, sim.substeps, robot.default_joints, robot.default_qpos, seconds
        )
        result.update(
            raw_control_steps_per_s=round(raw, 1),
            ratio=round(rate / raw, 3),
            substeps=sim.substeps,
            physics_steps_per_s=round(rate * sim.substeps, 1),
            threads=getattr(sim, "nthread", None),
            physics=f"warp:{sim.device}" if hasattr(sim, "device") else "mujoco",
        )
    env.close()
    return result
