"""CartPole-v1 vectorised in NumPy: Gymnasium's dynamics, stepped for all envs at once.

The equations, constants, termination thresholds, reset distribution, reward (1 per step,
including the last) and the 500-step time limit are Gymnasium's ``CartPoleEnv``; a test checks
that trajectories match it step for step. Stepping N poles costs about as much as stepping one,
so the learner, not the simulator, sets the pace.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from physiflow.envs.base import ActionSpace, EnvSpec, Obs

GRAVITY = 9.8
MASS_CART = 1.0
MASS_POLE = 0.1
TOTAL_MASS = MASS_CART + MASS_POLE
HALF_LENGTH = 0.5
POLE_MASS_LENGTH = MASS_POLE * HALF_LENGTH
FORCE_MAG = 10.0
TAU = 0.02
THETA_LIMIT = 12 * 2 * math.pi / 360
X_LIMIT = 2.4


class CartPole:
    """N CartPole-v1 environments with same-step automatic reset."""

    continues_episodes = True
    """``load_state_dict`` continues the saved episodes exactly, so a resumed run keeps its
    observation and its running episodes' return and length."""

    def __init__(self, num_envs: int = 1, seed: int = 0, max_episode_steps: int = 500):
        self.num_envs = num_envs
        self.max_episode_steps = max_episode_steps
        self.spec = EnvSpec(
            name="CartPole-v1",
            obs_shapes={"policy": (4,)},
            action_space=ActionSpace("discrete", n=2),
            max_episode_steps=max_episode_steps,
            control_dt=TAU,
        )
        self._rng = np.random.default_rng(seed)
        self.state = np.zeros((num_envs, 4))
        self.elapsed = np.zeros(num_envs, dtype=np.int64)

    def reset(self, seed: int | None = None) -> Obs:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.state = self._rng.uniform(-0.05, 0.05, size=(self.num_envs, 4))
        self.elapsed[:] = 0
        return {"policy": self.state.astype(np.float32)}

    def step(self, action: np.ndarray) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict]:
        action = np.asarray(action).reshape(self.num_envs)
        x, x_dot, theta, theta_dot = self.state.T
        force = np.where(action == 1, FORCE_MAG, -FORCE_MAG)
        cos, sin = np.cos(theta), np.sin(theta)
        temp = (force + POLE_MASS_LENGTH * theta_dot**2 * sin) / TOTAL_MASS
        theta_acc = (GRAVITY * sin - cos * temp) / (
            HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos**2 / TOTAL_MASS)
        )
        x_acc = temp - POLE_MASS_LENGTH * theta_acc * cos / TOTAL_MASS
        # Explicit Euler in Gymnasium's order: positions from the old velocities.
        state = np.empty_like(self.state)
        state[:, 0] = x + TAU * x_dot
        state[:, 1] = x_dot + TAU * x_acc
        state[:, 2] = theta + TAU * theta_dot
        state[:, 3] = theta_dot + TAU * theta_acc
        self.state = state
        self.elapsed += 1

        terminated = (np.abs(state[:, 0]) > X_LIMIT) | (np.abs(state[:, 2]) > THETA_LIMIT)
        truncated = (self.elapsed >= self.max_episode_steps) & ~terminated
        reward = np.ones(self.num_envs, dtype=np.float32)
        obs = self.state.astype(np.float32)
        info: dict[str, Any] = {}
        done = terminated | truncated
        if done.any():
            info["final_obs"] = {"policy": obs.copy()}
            self.state[done] = self._rng.uniform(-0.05, 0.05, size=(int(done.sum()), 4))
            self.elapsed[done] = 0
            obs[done] = self.state[done].astype(np.float32)
        return {"policy": obs}, reward, terminated, truncated, info

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue these episodes exactly (for ``--resume``)."""
        return {
            "state": self.state.tolist(),
            "elapsed": self.elapsed.tolist(),
            "rng": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.state = np.asarray(state["state"], dtype=np.float64).reshape(self.num_envs, 4)
        self.elapsed = np.asarray(state["elapsed"], dtype=np.int64).reshape(self.num_envs)
        self._rng.bit_generator.state = state["rng"]

    def render(self, index: int = 0, width: int = 600, height: int = 400) -> np.ndarray:
        """An RGB frame of env ``index`` drawn with NumPy (no window system needed)."""
        img = np.full((height, width, 3), 255, dtype=np.uint8)
        x, _, theta, _ = self.state[index]
        scale = width / (2 * X_LIMIT)
        track_y = int(height * 0.7)
        img[track_y, :] = 0
        cx = int(x * scale + width / 2)
        cart_w, cart_h = 50, 30
        y0, y1 = max(track_y - cart_h // 2, 0), min(track_y + cart_h // 2, height)
        x0, x1 = max(cx - cart_w // 2, 0), min(cx + cart_w // 2, width)
        img[y0:y1, x0:x1] = 0
        pole_len = scale * 2 * HALF_LENGTH
        ts = np.linspace(0.0, 1.0, int(pole_len))
        px = (cx + ts * pole_len * math.sin(theta)).astype(int)
        py = (track_y - ts * pole_len * math.cos(theta)).astype(int)
        for dx in range(-4, 5):
            ok = (px + dx >= 0) & (px + dx < width) & (py >= 0) & (py < height)
            img[py[ok], px[ok] + dx] = (202, 152, 101)
        return img

    def close(self) -> None:
        pass
