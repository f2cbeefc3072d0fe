"""``g1-stand``: stay upright at nominal height while random pushes hit the torso.

Layout in the manner of MuJoCo Playground's G1 tasks: a config with reward scales, noise and
push settings; indices resolved once; ``reset``, ``step``, the observation builder returning
``policy`` and ``privileged``; rewards as a dict of small named terms, each logged.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from physiflow.envs.base import ActionSpace, EnvSpec, Mirror, Obs, Reflection, checked_actions
from physiflow.envs.g1 import rewards as rw
from physiflow.envs.g1.math import gravity_in_body, rotate_inverse
from physiflow.envs.g1.robot import G1Model, PDGains, joint_reflection
from physiflow.envs.g1.sim import BatchedSim
from physiflow.envs.options import check_positive, check_range, check_timing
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
class StandConfig:
    sim_dt: float = 0.002
    """Physics (and PD) step: 500 Hz for training; 0.001 is the text's 1 kHz."""
    ctrl_dt: float = 0.02
    """Policy step, 50 Hz."""
    episode_s: float = 20.0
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
        check_timing(self.sim_dt, self.ctrl_dt, self.episode_s)
        check_positive("action_scale", self.action_scale)
        if self.actuated not in ("lower", "all"):
            raise UserError(f"actuated must be 'lower' or 'all', got {self.actuated!r}")

    @property
    def substeps(self) -> int:
        return int(round(self.ctrl_dt / self.sim_dt))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_s / self.ctrl_dt))


class G1Stand:
    """Batched ``g1-stand``; see the module docstring."""

    name = "g1-stand"

    def __init__(
        self,
        num_envs: int = 1,
        seed: int = 0,
        config: StandConfig | None = None,
        nthread: int | None = None,
    ):
        self.cfg = cfg = config or StandConfig()
        self.num_envs = n = num_envs
        self.robot = G1Model.build(cfg.sim_dt, PDGains())
        m = self.robot.model
        self.sim = BatchedSim(
            m, n, cfg.substeps, nthread=nthread, per_env_models=cfg.randomization.enabled
        )
        self.rng = np.random.default_rng(seed)
        # A stream of its own, so that adding the velocity observation left the pushes and
        # noise that evaluations of earlier policies draw unchanged.
        self.velocity_rng = np.random.default_rng([seed, 1])
        if cfg.actuated not in ("all", "lower"):
            raise UserError(f"actuated must be 'all' or 'lower', got {cfg.actuated!r}")
        self.act_idx = (
            np.arange(m.nu)
            if cfg.actuated == "all"
            else np.concatenate(
                [self.robot.group_indices("legs"), self.robot.group_indices("waist")]
            )
        )
        na = len(self.act_idx)
        self._base_friction = m.geom_friction[:, 0].copy()
        self._base_mass = m.body_mass.copy()
        self._weight = float(m.body_mass.sum() * 9.81)
        self.spec = EnvSpec(
            name=self.name,
            obs_shapes={
                "policy": (self._policy_dim(na),),
                "velocity": (3,),
                "privileged": (self._privileged_dim(),),
            },
            action_space=ActionSpace(
                "continuous", shape=(na,), low=(-np.inf,) * na, high=(np.inf,) * na
            ),
            max_episode_steps=cfg.max_steps,
            control_dt=cfg.ctrl_dt,
            has_success=True,
            mirror=self._mirror(),
        )
        self.elapsed = np.zeros(n, dtype=np.int64)
        self.last_action = np.zeros((n, na))
        self.prev_action = np.zeros((n, na))
        self.delay = np.zeros(n, dtype=np.int64)
        self.push_timer = np.zeros(n)
        self.push_left = np.zeros(n)
        self.push_force = np.zeros((n, 3))
        self.friction = np.ones(n)
        self.mass_scale = np.ones(n)
        self.strength = np.ones(n)
        self.xfrc = np.zeros((n, m.nbody, 6))
        self._reward_sums: dict[str, np.ndarray] = {}

    # -- layout -------------------------------------------------------------------------------
    def _policy_dim(self, na: int) -> int:
        # gravity, gyro, joint pos, joint vel, last action, and whatever a task adds
        return 3 + 3 + 29 + 29 + na + self._task_obs_dim()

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

    # -- hooks for tasks built on this one ----------------------------------------------------
    def _task_obs_dim(self) -> int:
        return 0

    def _task_obs_mirror(self) -> Reflection | None:
        """How the task's part of ``policy`` mirrors; None where a task does not say."""
        return Reflection((), ()) if self._task_obs_dim() == 0 else None

    def _task_obs(self) -> np.ndarray:
        return np.zeros((self.num_envs, 0))

    def _passive_targets(self) -> np.ndarray:
        """PD targets of the joints the policy does not move: the default pose here."""
        return np.tile(self.robot.default_joints, (self.num_envs, 1))

    def _task_reset(self, idx: np.ndarray) -> None:
        pass

    def _task_metrics(self) -> dict[str, np.ndarray]:
        return {}

    @staticmethod
    def _privileged_dim() -> int:
        return 3 + 1 + 2 + 3 + 3  # lin vel, height, foot forces, push force, physics params

    # -- reset --------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> Obs:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.velocity_rng = np.random.default_rng([seed, 1])
        self._reset(np.arange(self.num_envs))
        return self._obs()

    def _reset(self, idx: np.ndarray) -> None:
        cfg, r = self.cfg, self.robot
        k = len(idx)
        qpos = np.tile(r.default_qpos, (k, 1))
        qpos[:, 7:] += self.rng.uniform(-cfg.init_noise, cfg.init_noise, size=(k, r.model.nq - 7))
        qvel = self.rng.normal(0.0, cfg.init_noise, size=(k, r.model.nv))
        self.sim.set_state(idx, qpos, qvel)
        self.elapsed[idx] = 0
        self.last_action[idx] = 0.0
        self.prev_action[idx] = 0.0
        self.push_timer[idx] = self._draw_interval(k)
        self.push_left[idx] = 0.0
        self.push_force[idx] = 0.0
        self._task_reset(idx)
        dr = cfg.randomization
        if dr.enabled:
            self.friction[idx] = self.rng.uniform(*dr.friction, size=k)
            self.mass_scale[idx] = self.rng.uniform(*dr.mass_scale, size=k)
            self.strength[idx] = self.rng.uniform(*dr.motor_strength, size=k)
            for i, f, ms in zip(idx, self.friction[idx], self.mass_scale[idx], strict=True):
                model = self.sim.models[i]
                model.geom_friction[:, 0] = self._base_friction * f
                model.body_mass[:] = self._base_mass * ms
            lo, hi = dr.action_delay_steps
            self.delay[idx] = self.rng.integers(lo, hi + 1, size=k)

    def _draw_interval(self, k: int) -> np.ndarray:
        return self.rng.uniform(*self.cfg.push.interval_s, size=k)

    # -- step ---------------------------------------------------------------------------------
    def step(self, action: np.ndarray) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict]:
        cfg, r = self.cfg, self.robot
        action = checked_actions(action, self.num_envs, len(self.act_idx), self.elapsed)
        action = np.clip(action, -10.0, 10.0)
        # An action delayed by one control step acts with the previous action.
        applied = np.where(self.delay[:, None] > 0, self.last_action, action)
        targets = self._passive_targets()
        targets[:, self.act_idx] += cfg.action_scale * applied
        targets = np.clip(targets, r.joint_low, r.joint_high)
        # Motor strength scales stiffness; expressed through the target so one model serves all.
        q = self.sim.qpos[:, r.qpos_adr]
        targets = q + self.strength[:, None] * (targets - q)
        self._apply_pushes()
        self.sim.step(targets, self.xfrc)
        self.prev_action, self.last_action = self.last_action, action
        self.elapsed += 1

        terms, fell = self._rewards()
        reward = sum(terms.values())
        terminated = fell
        truncated = (self.elapsed >= cfg.max_steps) & ~terminated
        done = terminated | truncated
        info: dict[str, Any] = {"reward_terms": terms, "metrics": self._task_metrics()}
        obs = self._obs()
        if done.any():
            info["final_obs"] = {g: x.copy() for g, x in obs.items()}
            info["success"] = truncated.copy()
            idx = np.flatnonzero(done)
            self._reset(idx)
            fresh = self._obs()
            for g in obs:
                obs[g][idx] = fresh[g][idx]
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _apply_pushes(self) -> None:
        cfg = self.cfg.push
        self.xfrc[:] = 0.0
        if not cfg.enabled:
            return
        dt = self.cfg.ctrl_dt
        self.push_timer -= dt
        start = self.push_timer <= 0.0
        if start.any():
            k = int(start.sum())
            angle = self.rng.uniform(0.0, 2 * np.pi, size=k)
            mag = self.rng.uniform(*cfg.force_n, size=k)
            self.push_force[start] = np.stack(
                [mag * np.cos(angle), mag * np.sin(angle), np.zeros(k)], axis=1
            )
            self.push_left[start] = cfg.duration_s
            self.push_timer[start] = self._draw_interval(k)
        active = self.push_left > 0.0
        self.push_left[active] -= dt
        self.push_force[~active] = 0.0
        self.xfrc[:, self.robot.torso_body, :3] = self.push_force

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
        params = np.stack([self.friction, self.mass_scale, self.strength], axis=1)
        privileged = np.concatenate(
            [lin_vel, qpos[:, 2:3], forces, self.push_force / 100.0, params], 1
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

    def render(self, index: int = 0, width: int = 320, height: int = 240) -> np.ndarray:
        """An RGB frame of env ``index`` from a camera that follows the pelvis (offscreen; set
        MUJOCO_GL=egl on a machine without a display)."""
        import mujoco

        if getattr(self, "_renderer", None) is None:
            self._render_data = mujoco.MjData(self.robot.model)
            self._renderer = mujoco.Renderer(self.robot.model, height, width)
            self._camera = mujoco.MjvCamera()
            self._camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
            self._camera.trackbodyid = self.robot.pelvis_body
            self._camera.distance, self._camera.elevation, self._camera.azimuth = 2.5, -15, 135
        d = self._render_data
        d.qpos[:] = self.sim.qpos[index]
        d.qvel[:] = self.sim.qvel[index]
        mujoco.mj_forward(self.robot.model, d)
        self._renderer.update_scene(d, self._camera)
        # Shadows and reflections cost most of a software-rendered frame.
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return self._renderer.render()

    def close(self) -> None:
        self.sim.close()
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None
