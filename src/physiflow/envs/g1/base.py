"""``G1Env``: what every G1 task shares, written once.

The scene (the G1 plus whatever a task adds to it), batched physics at ``sim_dt`` under a
policy at ``ctrl_dt``, episodes with a time limit and automatic reset, PD targets around the
home pose, pushes and domain randomisation for a task that declares them, and rendering. A task
(``g1-stand``, ``g1-balance``, ``g1-walk``, ``g1-reach``) supplies its config, observations,
rewards and commands through the hooks below.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import mujoco
import numpy as np

from physiflow.envs.base import ActionSpace, EnvSpec, Mirror, Obs, checked_actions
from physiflow.envs.g1.disturbances import Disturbances, PushConfig, Randomization
from physiflow.envs.g1.robot import G1Model
from physiflow.envs.g1.sim import BatchedSim
from physiflow.envs.options import check_timing
from physiflow.errors import UserError


@dataclass(frozen=True)
class G1Config:
    """The timing every G1 task has; a task's config adds its own fields after these."""

    sim_dt: float = 0.002
    """Physics (and PD) step: 500 Hz for training; 0.001 is the text's 1 kHz."""
    physics: Literal["cpu", "warp"] = "cpu"
    """``cpu``: MuJoCo's C engine, envs spread over the cores (``mujoco.rollout``); ``warp``:
    MuJoCo Warp, every env a world on the GPU (``pip install mujoco-warp``)."""
    solver_iterations: int | None = None
    """The constraint solver's iterations; None: the scene's own 3 (every shipped policy's).
    Two engines agree step for step only when it converges (tests use 50)."""
    ctrl_dt: float = 0.02
    """Policy step, 50 Hz."""
    episode_s: float = 20.0

    def __post_init__(self) -> None:
        check_timing(self.sim_dt, self.ctrl_dt, self.episode_s)
        if self.physics not in ("cpu", "warp"):
            raise UserError(f"physics must be cpu or warp, got {self.physics!r}")
        if self.solver_iterations is not None and self.solver_iterations < 1:
            raise UserError(f"solver_iterations must be >= 1, got {self.solver_iterations}")

    @property
    def substeps(self) -> int:
        return int(round(self.ctrl_dt / self.sim_dt))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_s / self.ctrl_dt))


@dataclass
class _View:
    """A renderer, the model with meshes and the scratch MjData it draws from, made on first
    use."""

    renderer: mujoco.Renderer
    data: mujoco.MjData
    model: mujoco.MjModel


class G1Env:
    """A batch of ``num_envs`` G1s running one task; see the module docstring."""

    name: str
    config_type: type[G1Config]
    cfg: G1Config
    action_limit: float = 10.0
    """Actions are clipped to +-this before they are scaled into PD target offsets."""

    def __init__(
        self,
        num_envs: int = 1,
        seed: int = 0,
        config: G1Config | None = None,
        nthread: int | None = None,
    ):
        self.cfg = cfg = config or self.config_type()
        self.num_envs = n = num_envs
        self.robot = G1Model.build(
            cfg.sim_dt, edit=self._edit_scene, solver_iterations=cfg.solver_iterations
        )
        self.act_idx = self._actuated()
        na = len(self.act_idx)
        disturbances = self._disturbances()
        randomized = disturbances is not None and disturbances[1].enabled
        if cfg.physics == "warp":
            from physiflow.envs.g1.warp_sim import WarpSim

            self.sim = WarpSim(self.robot.model, n, cfg.substeps, per_env_models=randomized)
        else:
            self.sim = BatchedSim(
                self.robot.model, n, cfg.substeps, nthread=nthread, per_env_models=randomized
            )
        self._seed(seed)
        self.disturb = (
            None
            if disturbances is None
            else Disturbances(*disturbances, self.robot, self.sim, cfg.ctrl_dt)
        )
        self.elapsed = np.zeros(n, dtype=np.int64)
        self.last_action = np.zeros((n, na))
        self.prev_action = np.zeros((n, na))
        self._views: dict[Any, _View] = {}
        self._setup()
        self.spec = EnvSpec(
            name=self.name,
            obs_shapes=self._obs_shapes(),
            action_space=ActionSpace(
                "continuous",
                shape=(na,),
                low=(-np.inf,) * na,
                high=(np.inf,) * na,
                reference=self._action_reference(),
            ),
            max_episode_steps=cfg.max_steps,
            control_dt=cfg.ctrl_dt,
            has_success=True,
            extras=self._spec_extras(),
            mirror=self._mirror(),
        )

    # -- hooks: what a task defines -----------------------------------------------------------
    def _edit_scene(self, spec: mujoco.MjSpec) -> None:
        """Add the task's objects (balls, cameras, constraints) to the scene before compiling."""

    def _actuated(self) -> np.ndarray:
        """Actuator indices the policy moves, in action order."""
        raise NotImplementedError

    def _disturbances(self) -> tuple[PushConfig, Randomization] | None:
        """The pushes and domain randomisation the task trains against; none by default."""
        return None

    def _setup(self) -> None:
        """The task's own indices and buffers (robot, sim and ``act_idx`` exist by now)."""

    def _obs_shapes(self) -> dict[str, tuple[int, ...]]:
        raise NotImplementedError

    def _spec_extras(self) -> dict[str, Any]:
        return {}

    def _action_reference(self) -> str:
        """``ActionSpace.reference``: "" where actions are offsets from ``_passive_targets``'
        one meaning."""
        return ""

    def _mirror(self) -> Mirror | None:
        return None

    def _initial_state(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """qpos and qvel of ``k`` envs starting an episode (broadcast over them)."""
        return self.robot.default_qpos, np.zeros(self.robot.model.nv)

    def _reset_task(self, idx: np.ndarray) -> None:
        """Draw the task's per-episode state (commands, references, instructions)."""

    def _action_scale(self) -> float:
        return 1.0

    def _passive_targets(self) -> np.ndarray:
        """PD targets of the joints the policy does not move: the default pose here."""
        return np.tile(self.robot.default_joints, (self.num_envs, 1))

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Reward, terminated and info after a control step. An info without ``success``
        means the task succeeds by lasting its episode: ``step`` adds ``truncated`` as it."""
        raise NotImplementedError

    def _obs(self) -> Obs:
        raise NotImplementedError

    def _place_objects(self, data: mujoco.MjData, index: int) -> None:
        """Copy env ``index``'s task objects (mocap balls) into ``data``, for rendering."""

    # -- episodes -----------------------------------------------------------------------------
    def _seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> Obs:
        if seed is not None:
            self._seed(seed)
        self._reset(np.arange(self.num_envs))
        return self._obs()

    def _reset(self, idx: np.ndarray) -> None:
        qpos, qvel = self._initial_state(len(idx))
        self.sim.set_state(idx, qpos, qvel)
        self.elapsed[idx] = 0
        self.last_action[idx] = 0.0
        self.prev_action[idx] = 0.0
        if self.disturb is not None:
            self.disturb.reset_pushes(idx, self.rng)
        self._reset_task(idx)
        if self.disturb is not None:
            self.disturb.reset_physics(idx, self.rng)

    def step(self, action: np.ndarray) -> tuple[Obs, np.ndarray, np.ndarray, np.ndarray, dict]:
        action = checked_actions(action, self.num_envs, len(self.act_idx), self.elapsed)
        action = np.clip(action, -self.action_limit, self.action_limit)
        targets, xfrc = self._control(action)
        self.sim.step(targets, xfrc)
        self.prev_action, self.last_action = self.last_action, action
        self.elapsed += 1

        reward, terminated, info = self._outcome()
        truncated = (self.elapsed >= self.cfg.max_steps) & ~terminated
        done = terminated | truncated
        obs = self._obs()
        if done.any():
            info["final_obs"] = {g: x.copy() for g, x in obs.items()}
            info.setdefault("success", truncated.copy())
            idx = np.flatnonzero(done)
            self._reset(idx)
            fresh = self._obs()
            for g in obs:
                obs[g][idx] = fresh[g][idx]
        return obs, reward.astype(np.float32), terminated, truncated, info

    def _control(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """PD targets [N, nu] and external forces [N, nbody, 6] (None: none) for one step."""
        r, disturb = self.robot, self.disturb
        applied = action if disturb is None else disturb.delayed(action, self.last_action)
        targets = self._passive_targets()
        targets[:, self.act_idx] += self._action_scale() * applied
        targets = np.clip(targets, r.joint_low, r.joint_high)
        if disturb is None:
            return targets, None
        return disturb.weaken(targets), disturb.forces(self.rng)

    # -- rendering ----------------------------------------------------------------------------
    def _view(self, height: int, width: int, key: str = "scene") -> _View:
        view = self._views.get((key, height, width))
        if view is None:
            m = self.robot.visual
            view = _View(mujoco.Renderer(m, height, width), mujoco.MjData(m), m)
            self._views[key, height, width] = view
        return view

    def _pose(self, view: _View, index: int) -> mujoco.MjData:
        """``view``'s data at env ``index``'s state (positions and velocities, task objects)."""
        d = view.data
        d.qpos[:] = self.sim.qpos[index]
        d.qvel[:] = self.sim.qvel[index]
        self._place_objects(d, index)
        return d

    @staticmethod
    def _draw(view: _View, camera, scene_option=None, reflections: bool = False) -> np.ndarray:
        view.renderer.update_scene(view.data, camera, scene_option)
        # Shadows and reflections cost most of a software-rendered frame.
        flags = view.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        if not reflections:
            flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return view.renderer.render()

    def render(self, index: int = 0, width: int = 320, height: int = 240) -> np.ndarray:
        """An RGB frame of env ``index`` from a camera that follows the pelvis (offscreen; set
        MUJOCO_GL=egl on a machine without a display)."""
        view = self._view(height, width, "follow")
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        camera.trackbodyid = self.robot.pelvis_body
        camera.distance, camera.elevation, camera.azimuth = 2.5, -15, 135
        mujoco.mj_forward(view.model, self._pose(view, index))
        return self._draw(view, camera)

    def close(self) -> None:
        self.sim.close()
        for view in self._views.values():
            view.renderer.close()
        self._views.clear()
