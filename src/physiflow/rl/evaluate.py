"""Measure a policy: full episodes in batched envs, and a rendered episode.

Policies come from checkpoints through ``physiflow.utils.loaders.load_policy``; here they are
any ``obs dict -> actions`` callable (or a factory of one per env, with ``bind_to_env``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.rl.models import ActorCritic, ModelSpec


@torch.no_grad()
def evaluate_policy(
    model: ActorCritic,
    env_name: str,
    episodes: int,
    seed: int = 10_000,
    deterministic: bool = True,
    max_parallel: int = 128,
    env_kwargs: dict | None = None,
) -> dict:
    """Run ``episodes`` full episodes of a trained policy (batched); see ``evaluate``."""
    act = policy_actor(model, deterministic)

    def check(env_spec) -> None:
        check_spec(model.spec, env_spec, env_name)

    return evaluate(act, env_name, episodes, seed, max_parallel, check, env_kwargs=env_kwargs)


def policy_actor(model: ActorCritic, deterministic: bool = True):
    """obs dict (NumPy) -> actions (NumPy) for a trained actor-critic."""
    device = next(model.parameters()).device

    @torch.no_grad()
    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        obs_t = {g: torch.from_numpy(x).to(device) for g, x in obs.items()}
        if deterministic:
            return model.policy(obs_t).cpu().numpy()
        return model.env_action(model.act(model.normalize(obs_t))[0]).cpu().numpy()

    return act


def zero_action(env_spec):
    """The PD-only baseline: action 0 everywhere, i.e. hold the default pose (or push left)."""
    space = env_spec.action_space

    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        n = next(iter(obs.values())).shape[0]
        if space.kind == "discrete":
            return np.zeros(n, dtype=np.int64)
        return np.zeros((n, *space.shape), dtype=np.float32)

    return act


def evaluate(
    act,
    env_name: str,
    episodes: int,
    seed: int = 10_000,
    max_parallel: int = 128,
    check=None,
    bind_to_env: bool = False,
    env_kwargs: dict | None = None,
) -> dict:
    """Mean and std of the return over ``episodes`` complete episodes, and ``success_rate``
    where the env defines success. Each env in a batch contributes its first episode only,
    so the result does not favour short episodes. With ``bind_to_env``, ``act`` is a factory
    called with each env it will drive (policies that read the env's camera). The same
    ``seed`` gives the same result: torch's generator is seeded per batch of episodes (for
    sampled actions and the flow expert's noise), and restored afterwards."""
    if episodes < 1:
        raise UserError(f"--episodes must be >= 1, got {episodes}")
    with torch.random.fork_rng(devices=[]):
        return _evaluate(
            act, env_name, episodes, seed, max_parallel, check, bind_to_env, env_kwargs
        )


def _evaluate(act, env_name, episodes, seed, max_parallel, check, bind_to_env, env_kwargs):
    returns: list[float] = []
    lengths: list[int] = []
    successes: list[float] = []
    metric_sums: dict[str, float] = {}
    metric_count = 0
    batch_seed = seed
    while len(returns) < episodes:
        n = min(episodes - len(returns), max_parallel)
        torch.manual_seed(batch_seed)
        env = make(env_name, num_envs=n, seed=batch_seed, **(env_kwargs or {}))
        if check is not None:
            check(env.spec)
        obs = env.reset()
        step_fn = act(env) if bind_to_env else act
        ep_ret = np.zeros(n)
        ep_len = np.zeros(n, dtype=np.int64)
        finished = np.zeros(n, dtype=bool)
        while not finished.all():
            obs, reward, terminated, truncated, info = env.step(step_fn(obs))
            live = ~finished
            for key, value in info.get("metrics", {}).items():
                metric_sums[key] = metric_sums.get(key, 0.0) + float(np.asarray(value)[live].sum())
            metric_count += int(live.sum())
            ep_ret[live] += reward[live]
            ep_len[live] += 1
            done = (terminated | truncated) & live
            if done.any() and "success" in info:
                successes.extend(np.asarray(info["success"])[done].astype(float).tolist())
            finished |= done
        env.close()
        returns.extend(ep_ret.tolist())
        lengths.extend(ep_len.tolist())
        batch_seed += 7919
    result = {
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "mean_length": float(np.mean(lengths)),
        "episodes": len(returns),
    }
    if env.spec.has_success:
        result["success_rate"] = float(np.mean(successes)) if successes else 0.0
    for key, total in metric_sums.items():  # per-step task metrics, averaged over all steps
        result[key] = total / max(metric_count, 1)
    return result


def check_spec(spec: ModelSpec, env_spec, env_name: str) -> None:
    """A one-line error unless an actor-critic of ``spec`` can drive ``env_name``."""
    from physiflow.utils.loaders import check_actions, check_obs

    for g in spec.actor_obs:
        check_obs(env_spec, env_name, g, spec.obs_shapes[g], "policy")
    check_actions(env_spec, env_name, spec.action_space.dim, "policy", spec.action_space.reference)


@torch.no_grad()
def record_video(
    actor,
    env_name: str,
    path: Path,
    seed: int = 10_000,
    env_kwargs: dict | None = None,
) -> int:
    """Render one episode of ``actor`` (a factory ``env -> act``, as a loaded policy's
    ``actor``) to ``path`` (mp4 or gif); returns the frame count."""
    import imageio.v2 as imageio

    env = make(env_name, num_envs=1, seed=seed, render_mode="rgb_array", **(env_kwargs or {}))
    if not hasattr(env, "render"):
        raise UserError(f"env {env_name} cannot render; --video needs an env with render()")
    obs = env.reset()
    act = actor(env)
    control_fps = 1.0 / env.spec.control_dt if env.spec.control_dt > 0 else 50.0
    skip = max(1, round(control_fps / 25.0))  # software rendering is slow: at most ~25 fps
    frames = [env.render()]
    for t in range(env.spec.max_episode_steps):
        obs, _, terminated, truncated, _ = env.step(act(obs))
        if terminated[0] or truncated[0]:
            break
        if (t + 1) % skip == 0:
            frames.append(env.render())
    fps = control_fps / skip
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(str(path), frames, fps=fps, macro_block_size=1)
    env.close()
    return len(frames)
