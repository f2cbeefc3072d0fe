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


def scripted_expert(name: str):
    """A task's scripted expert as a factory ``env -> act``; None if the task has none."""
    if name == "g1-reach":
        from physiflow.envs.g1.reach import ReachExpert

        return ReachExpert
    return None


def record(
    act: Callable,
    env_name: str,
    episodes: int,
    out: Path,
    seed: int = 0,
    num_envs: int = 16,
    task: str | None = None,
    progress: bool = True,
    bind_to_env: bool = False,
    images: bool = True,
    env_kwargs: dict | None = None,
    env_options: tuple[str, ...] = (),
    frame: Callable | None = None,
    frame_features: dict[str, Feature] | None = None,
    keep: Callable[[dict, int], bool] | None = None,
    observation_options: tuple[str, ...] = (),
) -> dict:
    """Record ``episodes`` complete episodes of ``act`` (obs dict -> actions) into ``out``.
    With ``bind_to_env``, ``act`` is a factory called with the env (scripted experts). Envs
    with a camera (``camera_images``) also record ``observation.images.head``; envs with
    per-episode instructions (``instructions``) store each episode's as its task.

    ``frame(env, obs, action)`` -> {feature: [N, ...]} replaces what a frame records (the
    ``observation.state`` and ``action`` of the acting policy) with what the env says, as
    ``frame_features`` declares (the hierarchy records the arms' targets, not System 0's
    action); ``keep(info, i)`` False drops env ``i``'s finished episode (one that fell)."""
    from tqdm import tqdm

    n = max(1, min(num_envs, episodes))
    env = make(env_name, num_envs=n, seed=seed, options=env_options, **(env_kwargs or {}))
    if bind_to_env:
        act = act(env)
    spec = env.spec
    camera = images and hasattr(env, "camera_images")
    state_dim = spec.obs_shapes["policy"][0]
    action_dim = 1 if spec.action_space.kind == "discrete" else spec.action_space.dim
    own = frame_features or {
        "observation.state": Feature("float32", (state_dim,)),
        "action": Feature("float32", (action_dim,)),
    }
    writer = DatasetWriter(
        out,
        fps=round(1.0 / spec.control_dt, 6),
        features={
            **own,
            **(
                {"observation.images.head": Feature("image", spec.extras["image_shape"])}
                if camera
                else {}
            ),
        },
        robot_type="unitree_g1" if env_name.startswith("g1-") else None,
        env_options=observation_options,
    )
    task = task or TASKS.get(env_name, env_name)
    columns: dict[str, list[list[np.ndarray]]] = {k: [[] for _ in range(n)] for k in own}
    frames: list[list[np.ndarray]] = [[] for _ in range(n)]
    kept = 0
    per_env_task = hasattr(env, "instructions")
    returns = np.zeros(n)
    finished_returns: list[float] = []
    successes: list[bool] = []
    obs = env.reset()
    tasks = list(env.instructions) if per_env_task else [task] * n  # after reset draws them
    bar = tqdm(total=episodes, unit="episode", desc=f"record {env_name}", disable=not progress)
    try:
        while len(finished_returns) < episodes:
            action = act(obs)
            a = np.asarray(action, dtype=np.float32).reshape(n, action_dim)
            images_now = env.camera_images() if camera else None
            now = (
                frame(env, obs, a)
                if frame is not None
                else {"observation.state": obs["policy"], "action": a}
            )
            for i in range(n):
                for k in own:
                    columns[k][i].append(
                        np.asarray(now[k][i], dtype=np.float32).reshape(own[k].shape)
                    )
                if camera:
                    frames[i].append(images_now[i])
            obs, reward, terminated, truncated, info = env.step(action)
            returns += reward
            for i in np.flatnonzero(terminated | truncated):
                if len(finished_returns) >= episodes:
                    break
                if keep is None or keep(info, i):
                    episode = {k: np.stack(columns[k][i]) for k in own}
                    if camera:
                        episode["observation.images.head"] = np.stack(frames[i])
                    writer.add_episode(episode, task=tasks[i] if per_env_task else task)
                    kept += 1
                finished_returns.append(float(returns[i]))
                if "success" in info:
                    successes.append(bool(info["success"][i]))
                for k in own:
                    columns[k][i] = []
                frames[i], returns[i] = [], 0.0
                if per_env_task:
                    tasks[i] = env.instructions[i]  # the instruction of the next episode
                bar.update(1)
    finally:
        writer.close()
        bar.close()
        env.close()
    result = {
        "dataset": str(out),
        "episodes": len(finished_returns),
        "episodes_kept": kept,
        "frames": writer.total_frames,
        "mean_return": float(np.mean(finished_returns)),
    }
    if successes:
        result["success_rate"] = float(np.mean(successes))
    return result
