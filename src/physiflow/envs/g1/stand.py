"""``g1-stand``: stay upright at nominal height while random pushes hit the torso.

Layout in the manner of MuJoCo Playground's G1 tasks: a config with reward scales, noise and
push settings; the observation builder returning ``policy``, ``velocity`` and ``privileged``;
rewards as a dict of small named terms, each logged. Episodes, pushes, randomisation and
rendering are ``G1Env``'s; ``g1-balance`` and ``g1-walk`` build on this task.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physiflow.envs.base import Mirror, Obs, Reflection
from physiflow.envs.g1 import rewards as rw
from physiflow.envs.g1.base import G1Config, G1Env
from physiflow.envs.g1.disturbances import PushConfig, Randomization
from physiflow.envs.g1.math import gravity_in_body, rotate_inverse
from physiflow.envs.g1.robot import joint_reflection
from physiflow.envs.options import check_positive
from physiflow.errors import UserError

__all__ = ["G1Stand", "PushConfig", "Randomization", "RewardScales", "StandConfig"]


@dataclass(frozen=True)
class RewardScales:
    upright: float = 1.0
    height: float = 1.0
    pose: float = -0.1
    lin_vel: float = -0.5
    ang_vel: float = -0.05
    action_rate: float = -0.01
    joint_vel: float = -1e-4
    alive: float = 0.5
    fall: float = -10.0


@dataclass(frozen=True)
class StandConfig(G1Config):
    action_scale: float = 0.25
    """Radians of PD target offset from the default pose per unit of action."""
    nominal_height: float = 0.78
    fall_height: float = 0.5
    fall_tilt: float = 0.7
    """Terminated when the body z-axis' cosine with vertical drops below this."""
    init_noise: float = 0.05
    rewards: RewardScales = field(default_factory=RewardScales)
    push: PushConfig = field(default_factory=PushConfig)
    randomization: Randomization = field(default_factory=Randomization)
    actuated: str = "lower"
    """``lower``: the policy moves legs + waist (15 DoF) and the arms hold the default pose;
    ``all``: all 29 joints. Standing needs no arms, and half the action dimensions is half
    the exploration."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_positive("action_scale", self.action_scale)
        if self.actuated not in ("lower", "all"):
            raise UserError(f"actuated must be 'lower' or 'all', got {self.actuated!r}")


class G1Stand(G1Env):
    """Batched ``g1-stand``; see the module docstring."""

    name = "g1-stand"
    config_type = StandConfig
    cfg: StandConfig

    # -- layout -------------------------------------------------------------------------------
    def _actuated(self) -> np.ndarray:
        r = self.robot
        if self.cfg.actuated == "all":
            return np.arange(r.model.nu)
        return np.concatenate([r.group_indices("legs"), r.group_indices("waist")])

    def _disturbances(self) -> tuple[PushConfig, Randomization]:
        return self.cfg.push, self.cfg.randomization

    def _seed(self, seed: int) -> None:
        super()._seed(seed)
        # A stream of its own, so that adding the velocity observation left the pushes and
        # noise that evaluations of earlier policies draw unchanged.
        self.velocity_rng = np.random.default_rng([seed, 1])

    def _setup(self) -> None:
        self._weight = float(self.robot.model.body_mass.sum() * 9.81)

    def _obs_shapes(self) -> dict[str, tuple[int, ...]]:
        # gravity, gyro, joint pos, joint vel, last action, and whatever a task adds
        policy = 3 + 3 + 29 + 29 + len(self.act_idx) + self._task_obs_dim()
        return {"policy": (policy,), "velocity": (3,), "privileged": (self._privileged_dim(),)}

    def _mirror(self) -> Mirror | None:
        """The robot's left-right symmetry in the ``policy`` and ``velocity`` groups (the
        ``privileged`` push force is in the world frame, so it has none). Body-frame vectors
        flip y; angular velocity, a pseudo-vector, flips x and z."""
        task = self._task_obs_mirror()
        if task is None:
            return None
        joints = joint_reflection(self.robot.joint_names)
        actuated = joint_reflection(tuple(self.robot.joint_names[i] for i in self.act_idx))
        vector = Reflection((0, 1, 2), (1.0, -1.0, 1.0))
        pseudo = Reflection((0, 1, 2), (-1.0, 1.0, -1.0))
        policy = Reflection.concat(vector, pseudo, joints, joints, actuated, task)
        return Mirror(obs={"policy": policy, "velocity": vector}, action=actuated)

    @staticmethod
    def _privileged_dim() -> int:
        return 3 + 1 + 2 + 3 + 3  # lin vel, height, foot forces, push force, physics params

    # -- hooks for tasks built on this one ----------------------------------------------------
    def _task_obs_dim(self) -> int:
        return 0

    def _task_obs_mirror(self) -> Reflection | None:
        """How the task's part of ``policy`` mirrors; None where a task does not say."""
        return Reflection((), ()) if self._task_obs_dim() == 0 else None

    def _task_obs(self) -> np.ndarray:
        return np.zeros((self.num_envs, 0))

    def _task_metrics(self) -> dict[str, np.ndarray]:
        return {}

    # -- episodes -----------------------------------------------------------------------------
    def _initial_state(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        cfg, r = self.cfg, self.robot
        qpos = np.tile(r.default_qpos, (k, 1))
        qpos[:, 7:] += self.rng.uniform(-cfg.init_noise, cfg.init_noise, size=(k, r.model.nq - 7))
        qvel = self.rng.normal(0.0, cfg.init_noise, size=(k, r.model.nv))
        return qpos, qvel

    def _action_scale(self) -> float:
        return self.cfg.action_scale

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        terms, fell = self._rewards()
        info = {"reward_terms": terms, "metrics": self._task_metrics()}
        return sum(terms.values()), fell, info

    # -- observation and reward ---------------------------------------------------------------
    def _obs(self) -> Obs:
        r, n = self.robot, self.num_envs
        qpos, qvel = self.sim.qpos, self.sim.qvel
        quat = qpos[:, 3:7]
        gravity = gravity_in_body(quat)
        gyro = qvel[:, 3:6]  # free-joint angular velocity is in the body frame
        joint_pos = qpos[:, r.qpos_adr] - r.default_joints
        joint_vel = qvel[:, r.qvel_adr] * 0.05
        policy = np.concatenate(
            [gravity, gyro * 0.25, joint_pos, joint_vel, self.last_action, self._task_obs()], 1
        )
        dr = self.cfg.randomization
        if dr.enabled and dr.obs_noise > 0:
            policy = policy + self.rng.normal(0.0, dr.obs_noise, size=policy.shape)
        lin_vel = rotate_inverse(quat, qvel[:, :3])
        # What a state estimator (IMU + leg kinematics) gives a real robot: the base's linear
        # velocity in its own frame, noisy. Actors may read it; a single frame of the
        # ``policy`` group cannot tell a robot drifting after a push from one standing still.
        velocity = lin_vel
        if dr.enabled and dr.velocity_noise > 0:
            velocity = lin_vel + self.velocity_rng.normal(
                0.0, dr.velocity_noise, size=lin_vel.shape
            )
        sd = self.sim.sensordata
        # Contact force on each foot, in units of body weight.
        forces = (
            np.stack(
                [
                    np.linalg.norm(sd[:, r.sensor_adr[f"{side}_foot_force"]], axis=1)
                    for side in ("left", "right")
                ],
                axis=1,
            )
            / self._weight
        )
        d = self.disturb
        privileged = np.concatenate(
            [lin_vel, qpos[:, 2:3], forces, d.push_force / 100.0, d.physics_params()], 1
        )
        assert privileged.shape == (n, self._privileged_dim())
        return {
            "policy": policy.astype(np.float32),
            "velocity": velocity.astype(np.float32),
            "privileged": privileged.astype(np.float32),
        }

    def _common_terms(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Unscaled terms every G1 task uses, and which envs have fallen."""
        cfg, r = self.cfg, self.robot
        qpos = self.sim.qpos
        gravity = gravity_in_body(qpos[:, 3:7])
        fell = rw.fallen(qpos[:, 2], gravity, cfg.fall_height, cfg.fall_tilt)
        values = {
            "upright": rw.upright(gravity),
            "height": rw.height(qpos[:, 2], cfg.nominal_height),
            "pose": rw.squared_norm(qpos[:, r.qpos_adr] - r.default_joints),
            "action_rate": rw.squared_norm(self.last_action - self.prev_action),
            "alive": np.ones(self.num_envs),
            "fall": fell.astype(np.float64),
        }
        return values, fell

    def _rewards(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        values, fell = self._common_terms()
        qvel = self.sim.qvel
        values["lin_vel"] = rw.squared_norm(qvel[:, :2])
        values["ang_vel"] = rw.squared_norm(qvel[:, 3:6])
        values["joint_vel"] = rw.squared_norm(qvel[:, self.robot.qvel_adr])
        return rw.scaled(self.cfg.rewards, values), fell
