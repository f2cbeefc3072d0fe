"""``physiflow record``: roll out an expert in batched envs and save its episodes.

Every finished episode is written at once (see ``il.dataset``), so Ctrl-C or a kill loses
only the episodes still running.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from physiflow.envs import make
from physiflow.il.dataset import DatasetWriter, Feature

TASKS = {
    "g1-stand": "stand upright and recover from pushes",
    "g1-balance": "keep balance while the arms move",
    "g1-walk": "walk at the commanded velocity",
    "CartPole-v1": "balance the pole",
}


def record(
    act: Callable[[dict[str, np.ndarray]], np.ndarray],
    env_name: str,
    episodes: int,
    out: Path,
    seed: int = 0,
    num_envs: int = 16,
    task: str | None = None,
    progress: bool = True,
) -> dict:
    """Record ``episodes`` complete episodes of ``act`` (obs dict -> actions) into ``out``."""
    from tqdm import tqdm

    n = max(1, min(num_envs, episodes))
    env = make(env_name, num_envs=n, seed=seed)
    spec = env.spec
    state_dim = spec.obs_shapes["policy"][0]
    action_dim = 1 if spec.action_space.kind == "discrete" else spec.action_space.dim
    writer = DatasetWriter(
        out,
        fps=round(1.0 / spec.control_dt, 6),
        features={
            "observation.state": Feature("float32", (state_dim,)),
            "action": Feature("float32", (action_dim,)),
        },
        robot_type="unitree_g1" if env_name.startswith("g1-") else None,
    )
    task = task or TASKS.get(env_name, env_name)
    states: list[list[np.ndarray]] = [[] for _ in range(n)]
    actions: list[list[np.ndarray]] = [[] for _ in range(n)]
    returns = np.zeros(n)
    finished_returns: list[float] = []
    successes: list[bool] = []
    obs = env.reset()
    bar = tqdm(total=episodes, unit="episode", desc=f"record {env_name}", disable=not progress)
    try:
        while len(finished_returns) < episodes:
            action = act(obs)
            a = np.asarray(action, dtype=np.float32).reshape(n, action_dim)
            for i in range(n):
                states[i].append(obs["policy"][i].copy())
                actions[i].append(a[i].copy())
            obs, reward, terminated, truncated, info = env.step(action)
            returns += reward
            for i in np.flatnonzero(terminated | truncated):
                if len(finished_returns) >= episodes:
                    break
                writer.add_episode(
                    {"observation.state": np.stack(states[i]), "action": np.stack(actions[i])},
                    task=task,
                )
                finished_returns.append(float(returns[i]))
                if "success" in info:
                    successes.append(bool(info["success"][i]))
                states[i], actions[i], returns[i] = [], [], 0.0
                bar.update(1)
    finally:
        bar.close()
        env.close()
    result = {
        "dataset": str(out),
        "episodes": len(finished_returns),
        "frames": writer.total_frames,
        "mean_return": float(np.mean(finished_returns)),
    }
    if successes:
        result["success_rate"] = float(np.mean(successes))
    return result
