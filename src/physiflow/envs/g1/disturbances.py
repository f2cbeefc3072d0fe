"""Pushes on the torso and per-episode domain randomisation of a batch of G1s.

The legged tasks train against both: random horizontal pushes, and per-env friction, link
masses, motor strength and a one-step action delay drawn at each reset. ``G1Env`` runs them
for a task that declares them (``G1Env._disturbances``); the draws come from the env's own
generator, passed in, so that ``reset(seed)`` reseeding it reseeds them too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physiflow.envs.g1.robot import G1Model
from physiflow.envs.g1.sim import BatchedSim
from physiflow.envs.options import check_positive, check_range
from physiflow.errors import UserError


@dataclass(frozen=True)
class PushConfig:
    enabled: bool = True
    interval_s: tuple[float, float] = (3.0, 6.0)
    """Seconds between pushes, drawn uniformly."""
    force_n: tuple[float, float] = (30.0, 100.0)
    """Horizontal force on the torso, newtons, drawn uniformly (100 N for 0.2 s changes the
    35 kg robot's momentum by 20 N s, about 0.6 m/s)."""
    duration_s: float = 0.2

    def __post_init__(self) -> None:
        check_range("push.interval_s", self.interval_s, 0.0, strict=True)
        check_range("push.force_n", self.force_n, 0.0)
        check_positive("push.duration_s", self.duration_s)


@dataclass(frozen=True)
class Randomization:
    """Domain randomisation; each part can be switched off."""

    enabled: bool = True
    friction: tuple[float, float] = (0.5, 1.25)
    mass_scale: tuple[float, float] = (0.9, 1.1)
    motor_strength: tuple[float, float] = (0.9, 1.1)
    """Scales the PD stiffness the policy's targets act through."""
    obs_noise: float = 0.01
    """Std of Gaussian noise on the policy observation (after scaling)."""
    action_delay_steps: tuple[int, int] = (0, 1)
    """Control steps by which an action is delayed, drawn per episode."""
    velocity_noise: float = 0.1
    """Std of Gaussian noise on the ``velocity`` observation, m/s (a state estimator's)."""

    def __post_init__(self) -> None:
        for name in ("friction", "mass_scale", "motor_strength"):
            check_range(f"randomization.{name}", getattr(self, name), 0.0, strict=True)
        lo, hi = self.action_delay_steps
        if not 0 <= lo <= hi <= 1:  # the step holds one previous action, no longer queue
            raise UserError(
                f"randomization.action_delay_steps must be (low, high) within [0, 1] control "
                f"steps, got {tuple(self.action_delay_steps)}"
            )
        check_positive("randomization.obs_noise", self.obs_noise, allow_zero=True)
        check_positive("randomization.velocity_noise", self.velocity_noise, allow_zero=True)


class Disturbances:
    """The per-env state of pushes and randomised physics, and what it does to a step."""

    def __init__(
        self,
        push: PushConfig,
        randomization: Randomization,
        robot: G1Model,
        sim: BatchedSim,
        ctrl_dt: float,
    ):
        self.push, self.randomization = push, randomization
        self.robot, self.sim, self.dt = robot, sim, ctrl_dt
        m, n = robot.model, sim.num_envs
        self._base_friction = m.geom_friction[:, 0].copy()
        self._base_mass = m.body_mass.copy()
        self.delay = np.zeros(n, dtype=np.int64)
        self.push_timer = np.zeros(n)
        self.push_left = np.zeros(n)
        self.push_force = np.zeros((n, 3))
        self.friction = np.ones(n)
        self.mass_scale = np.ones(n)
        self.strength = np.ones(n)
        self.xfrc = np.zeros((n, m.nbody, 6))

    # -- reset: pushes before the task's draws, physics after (the order fixes the stream) ---
    def reset_pushes(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        self.push_timer[idx] = self._draw_interval(rng, len(idx))
        self.push_left[idx] = 0.0
        self.push_force[idx] = 0.0

    def reset_physics(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        dr, k = self.randomization, len(idx)
        if not dr.enabled:
            return
        self.friction[idx] = rng.uniform(*dr.friction, size=k)
        self.mass_scale[idx] = rng.uniform(*dr.mass_scale, size=k)
        self.strength[idx] = rng.uniform(*dr.motor_strength, size=k)
        self.sim.set_physics(
            idx,
            self._base_friction[None] * self.friction[idx, None],
            self._base_mass[None] * self.mass_scale[idx, None],
        )
        lo, hi = dr.action_delay_steps
        self.delay[idx] = rng.integers(lo, hi + 1, size=k)

    def _draw_interval(self, rng: np.random.Generator, k: int) -> np.ndarray:
        return rng.uniform(*self.push.interval_s, size=k)

    # -- step ---------------------------------------------------------------------------------
    def delayed(self, action: np.ndarray, last_action: np.ndarray) -> np.ndarray:
        """An action delayed by one control step acts with the previous action."""
        return np.where(self.delay[:, None] > 0, last_action, action)

    def weaken(self, targets: np.ndarray) -> np.ndarray:
        """Motor strength scales stiffness; expressed through the target so one model serves
        all envs."""
        q = self.sim.qpos[:, self.robot.qpos_adr]
        return q + self.strength[:, None] * (targets - q)

    def forces(self, rng: np.random.Generator) -> np.ndarray:
        """External forces [N, nbody, 6] for this control step: the pushes under way."""
        cfg = self.push
        self.xfrc[:] = 0.0
        if not cfg.enabled:
            return self.xfrc
        self.push_timer -= self.dt
        start = self.push_timer <= 0.0
        if start.any():
            k = int(start.sum())
            angle = rng.uniform(0.0, 2 * np.pi, size=k)
            mag = rng.uniform(*cfg.force_n, size=k)
            self.push_force[start] = np.stack(
                [mag * np.cos(angle), mag * np.sin(angle), np.zeros(k)], axis=1
            )
            self.push_left[start] = cfg.duration_s
            self.push_timer[start] = self._draw_interval(rng, k)
        active = self.push_left > 0.0
        self.push_left[active] -= self.dt
        self.push_force[~active] = 0.0
        self.xfrc[:, self.robot.torso_body, :3] = self.push_force
        return self.xfrc

    def physics_params(self) -> np.ndarray:
        """[N, 3] friction, mass and motor-strength scales (for privileged observations)."""
        return np.stack([self.friction, self.mass_scale, self.strength], axis=1)
