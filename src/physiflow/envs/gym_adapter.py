"""Any Gymnasium id as a batched env: a synchronous vector env in same-step autoreset mode."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from physiflow.envs.base import ActionSpace, EnvSpec, Obs, checked_actions


def _action_space(space: gym.Space) -> ActionSpace:
    if isinstance(space, gym.spaces.Discrete):
        return ActionSpace("discrete", n=int(space.n))
    if isinstance(space, gym.spaces.Box):
        return ActionSpace(
            "continuous",
            shape=tuple(space.shape),
            low=tuple(float(v) for v in space.low.ravel()),
            high=tuple(float(v) for v in space.high.ravel()),
        )
    raise ValueError(f"unsupported action space {space}; expected Discrete or Box")


class GymnasiumEnv:
    """Wraps ``gymnasium.make_vec(env_id, num_envs)`` into the physiflow contract.

    Continuous actions are clipped to the action box here, so the learner can keep the
    unclipped sample (and its exact log-probability) for its update.
    """

    def __init__(self, env_id: str, num_envs: int = 1, seed: int = 0, **kwargs: Any):
        self.num_envs = num_envs
        self._seed = seed
        self._env = gym.vector.SyncVectorEnv(
            [lambda: gym.make(env_id, **kwargs) for _ in range(num_envs)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        single = self._env.single_observation_space
        if not isinstance(single, gym.spaces.Box):
            raise ValueError(f"{env_id}: observation space {single} is not a Box")
        max_steps = self._env.envs[0].spec.max_episode_steps or 1000
        self.spec = EnvSpec(
            name=env_id,
            obs_shapes={"policy": tuple(single.shape)},
            action_space=_action_space(self._env.single_action_space),
            max_episode_steps=int(max_steps),
            control_dt=float(self._env.envs[0].unwrapped.__dict__.get("dt", 0.02)),
        )
        space = self.spec.action_space
        if space.kind == "continuous":
            self._low = np.asarray(space.low, dtype=np.float32).reshape(space.shape)
            self._high = np.asarray(space.high, dtype=np.float32).reshape(space.shape)
        self.elapsed = np.zeros(num_envs, dtype=np.int64)  # steps into each episode

    def reset(self, seed: int | None = None) -> Obs:
        # Seed once; later resets continue the same random streams.
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        obs, _ = self._env.reset(seed=seed)
        self.elapsed[:] = 0
        return {"policy": np.asarray(obs, dtype=np.float32)}

    def step(self, action: np.ndarray) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict]:
        space = self.spec.action_space
        if space.kind == "continuous":  # a NaN would pass the clip into the simulation
            a = np.asarray(action, dtype=np.float64)
            if a.shape == (self.num_envs, *space.shape):
                a = a.reshape(self.num_envs, space.dim)
            a = checked_actions(a, self.num_envs, space.dim, self.elapsed)
            action = np.clip(a.reshape(self.num_envs, *space.shape), self._low, self._high)
        obs, reward, terminated, truncated, raw_info = self._env.step(action)
        info: dict[str, Any] = {}
        done = terminated | truncated
        self.elapsed = np.where(done, 0, self.elapsed + 1)
        if done.any():
            final = np.zeros((self.num_envs, *self.spec.obs_shapes["policy"]), dtype=np.float32)
            for i in np.flatnonzero(done):
                final[i] = raw_info["final_obs"][i]
            info["final_obs"] = {"policy": final}
        return (
            {"policy": np.asarray(obs, dtype=np.float32)},
            np.asarray(reward, dtype=np.float32),
            np.asarray(terminated, dtype=bool),
            np.asarray(truncated, dtype=bool),
            info,
        )

    def render(self, index: int = 0) -> np.ndarray:
        return self._env.envs[index].render()

    def close(self) -> None:
        self._env.close()
