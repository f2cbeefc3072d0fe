"""``g1-reach-wholebody``: the reach scene under the whole-body System 0, with the table out
of arm's length, for "walk to the table and touch the red ball".

The action is ``g1-wholebody``'s (legs and waist, 15 DoF) and so is the ``policy``
observation: a ``g1-wholebody`` checkpoint runs here unchanged. What that task draws at
random comes from above instead:

- the arm targets now and ``lookahead_s`` ahead (``command_arms``, as in
  ``g1-reach-standing``);
- the base velocity, torso orientation and pelvis height (``command_body``; range-checked by
  ``G1WholeBody.set_commands``: NaN refused, out of range clipped with a warning). Until
  something is commanded the robot is told to stand still, upright, at standing height.

The table and its balls lie ``table_distance`` farther forward than in
``g1-reach-standing`` (0.4 m: every ball beyond the palms' reach), so a touch needs a walk.
``approach`` is the scripted expert's walking: forward towards the named ball until it is
as far in front of the pelvis as the standing scene's balls, then standing still; the arms
stay home until the ball is almost in reach (``ReachExpert.plan`` asks ``in_reach``).
The head camera, instructions and success tests are ``g1-reach``'s; the curriculum and
``g1-wholebody``'s own commands are off.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from physiflow.envs.g1.reach import TEMPLATES, Step
from physiflow.envs.g1.reach_standing import StandingReach, StandingReachScene
from physiflow.envs.g1.stand import PushConfig
from physiflow.envs.g1.walk import G1Walk
from physiflow.envs.g1.wholebody import Curriculum, G1WholeBody, WholeBodyConfig, _yaw
from physiflow.envs.options import check_positive
from physiflow.errors import UserError


@dataclass(frozen=True)
class ReachWholeBodyConfig(WholeBodyConfig, StandingReachScene):
    episode_s: float = 12.0
    table_distance: float = 0.4
    templates: str = "walk"
    """Which touch phrasings the scene draws: ``walk`` ("walk to the table and touch the red
    ball with your left hand", and the reach scene's own), or ``reach`` (the reach scene's)."""
    stand_off_m: float = 0.25
    """How far in front of the pelvis the expert stops with the named ball (the middle of
    the standing scene's workspace, 0.18-0.32 m)."""
    walk_speed: float = 0.5
    """The expert's fastest forward command, m/s."""
    approach_gain: float = 1.5
    """Forward command per metre still to go (1/s), at least ``min_walk_speed`` until
    within ``stop_tolerance_m``."""
    min_walk_speed: float = 0.2
    """The whole-body student hardly moves at forward commands near 0.1 m/s: with 0.4 and 0.1
    here (the settings before) the scripted stack over it stopped short and failed in 12 of
    100 held-out scenes, 2 with 0.5 and 0.2 (the teacher: 2 as well)."""
    stop_tolerance_m: float = 0.03
    walk_start: float = 0.4
    """Forward commands from above (``command_body``) and the scripted expert's own (so that
    demonstrations walk as the scene will) between half this and this (m/s) are raised to
    it; 0: sent as they are. From standing, the whole-body student hardly walks
    below 0.4 m/s (0.02 m/s at 0.2, 0.07 at 0.3, 0.18 at 0.4: ``benchmarks/g1_wholebody.py
    --sections speed``), and upper systems easing off near the table stopped short: on 100
    held-out walk-to-reach scenes the scripted stack rose from 0.83 to 0.95 with 0.4, Psi0
    from 0.84 to 0.92 (0.4 chosen over 0.35 on PhysiFlow's validation scenes)."""
    reach_from_m: float = 0.15
    """The expert's arm starts out when the ball is this much farther than ``stand_off_m``
    (reaching while the last steps are taken); before that the arms stay home."""
    curriculum: Curriculum = field(default_factory=lambda: Curriculum(enabled=False))
    push: PushConfig = field(
        default_factory=lambda: PushConfig(enabled=False, force_n=(30.0, 100.0))
    )
    """``g1-wholebody``'s pushes, off unless asked for (as the hierarchy's other scene)."""

    def __post_init__(self) -> None:
        WholeBodyConfig.__post_init__(self)
        self.check_standing_scene()
        if self.templates not in ("walk", "reach"):
            raise UserError(f"templates must be walk or reach, got {self.templates!r}")
        for name in ("stand_off_m", "walk_speed", "approach_gain", "reach_from_m"):
            check_positive(name, getattr(self, name))
        for name in ("min_walk_speed", "stop_tolerance_m", "walk_start"):
            check_positive(name, getattr(self, name), allow_zero=True)


WALK_TEMPLATES = (
    "walk to the table and touch the {color} ball with your {hand} hand",
    "go to the table and touch the {color} ball with your {hand} hand",
)
"""Touch phrasings that say the robot must walk (added to the reach scene's three)."""


class G1ReachWholeBody(StandingReach, G1WholeBody):
    name = "g1-reach-wholebody"
    config_type = ReachWholeBodyConfig
    cfg: ReachWholeBodyConfig
    body_command_dim = 7

    def __init__(
        self,
        num_envs: int = 1,
        seed: int = 0,
        config: ReachWholeBodyConfig | None = None,
        nthread: int | None = None,
        templates: dict[str, tuple[str, ...]] | None = None,
        compositions: set[tuple[str, str]] | None = None,
        connectors: dict[int, tuple[str, ...]] | None = None,
    ):
        if templates is None and (config or ReachWholeBodyConfig()).templates == "walk":
            templates = {**TEMPLATES, "touch": (*TEMPLATES["touch"], *WALK_TEMPLATES)}
        super().__init__(num_envs, seed, config, nthread, templates, compositions, connectors)

    def _edit_scene(self, spec: mujoco.MjSpec) -> None:
        G1WholeBody._edit_scene(self, spec)  # the torso's frame sensor
        self._add_scene(spec)

    def _setup(self) -> None:
        self._setup_task()
        self._setup_arms()
        G1WholeBody._setup(self)
        # Its g1-balance part redefines arm_idx and the arm limits for its own references:
        # the reach task's again.
        self._setup_task()
        self._arm_limits()
        self._reset_task(np.arange(self.num_envs))

    # -- commands from above ------------------------------------------------------------------
    def _neutral_torso(self) -> np.ndarray:
        return np.array([0.0, 0.0, 0.0, self.cfg.command_height[1]])

    def safe_command(self) -> np.ndarray:
        return np.concatenate([np.zeros(14), np.zeros(3), self._neutral_torso()])

    def _draw_commands(self, idx: np.ndarray) -> None:
        # Nothing is drawn: until told otherwise, stand still, upright.
        self.command[idx] = 0.0
        self.torso_command[idx] = self._neutral_torso()

    def _arm_columns(self) -> slice:
        return slice(-32, -4)  # (the torso command's 4 columns come last)

    def command_body(
        self,
        velocity: np.ndarray,
        torso: np.ndarray,
        obs: dict[str, np.ndarray] | None = None,
    ) -> None:
        """Set the base velocity [3] and the torso command [4] (roll, pitch, torso yaw,
        pelvis height) for every env (``set_commands``: NaN refused, out of range clipped);
        with ``obs``, write them into its ``policy`` group too. A forward command in
        [``walk_start`` / 2, ``walk_start``) is raised to ``walk_start``."""
        self.set_commands(velocity=self._walk_start(velocity), torso=torso)
        if obs is not None:
            start = self.spec.obs_shapes["policy"][0] - self._task_obs_dim()
            obs["policy"][:, start : start + 3] = self.command
            torso_obs = self.torso_command.copy()
            torso_obs[:, 3] -= self.cfg.command_height[1]
            obs["policy"][:, -4:] = torso_obs

    def _walk_start(self, velocity) -> np.ndarray:
        """``velocity`` [..., 3] with forward commands in [``walk_start`` / 2, ``walk_start``)
        raised to ``walk_start`` (a copy: the caller's is kept; NaN stays, to be refused)."""
        velocity = np.array(velocity, dtype=np.float64)
        walk, vx = self.cfg.walk_start, velocity[..., 0]
        if walk > 0:
            vx[(vx >= walk / 2) & (vx < walk)] = walk
        return velocity

    # -- the scripted expert's walking --------------------------------------------------------
    def _to_go(self, i: int, step: Step) -> float:
        """Metres the pelvis still has to walk forward before ``step``'s ball is as far in
        front as ``stand_off_m`` (0 for a step that needs no walk)."""
        kind = step[0]
        if kind != "touch" or not self.possible[i]:
            return 0.0
        target = self.step_target(i, step)
        pelvis, yaw = self.sim.qpos[i, :3], float(_yaw(self.sim.qpos[i, 3:7][None])[0])
        d = target[:2] - pelvis[:2]
        forward = np.cos(yaw) * d[0] + np.sin(yaw) * d[1]
        return max(float(forward) - self.cfg.stand_off_m, 0.0)

    def in_reach(self, i: int, step: Step) -> bool:
        """Whether the expert's arm should go out for ``step`` now."""
        return self._to_go(i, step) < self.cfg.reach_from_m

    def approach(self, i: int, step: Step | None = None) -> np.ndarray:
        """The scripted expert's body command [7] for env ``i``: a forward velocity that
        closes the distance to the named ball (``approach_gain``, between ``min_walk_speed``
        and ``walk_speed``; 0 within ``stop_tolerance_m``), a yaw rate that keeps the robot
        facing the table, and an upright torso at standing height."""
        cfg = self.cfg
        step = step or (self.kind[i], self.color[i], self.hand[i])
        go = self._to_go(i, step)
        vx = 0.0
        if go > cfg.stop_tolerance_m:
            vx = float(np.clip(cfg.approach_gain * go, cfg.min_walk_speed, cfg.walk_speed))
        yaw = float(_yaw(self.sim.qpos[i, 3:7][None])[0])
        wz = float(np.clip(-1.0 * yaw, -0.3, 0.3)) if vx > 0 else 0.0
        return np.concatenate([[vx, 0.0, wz], self._neutral_torso()])

    def _follow_expert(self, idx: np.ndarray) -> None:
        super()._follow_expert(idx)
        velocity = self.command.copy()
        for i in idx:
            velocity[i] = self.approach(i)[:3]
        upright = np.tile(self._neutral_torso(), (len(velocity), 1))
        # (raised as the hierarchy's commands are: demonstrations walk as the scene will)
        self.set_commands(velocity=self._walk_start(velocity), torso=upright)

    # -- observation, metrics, episodes -------------------------------------------------------
    def _passive_targets(self) -> np.ndarray:  # the scene's arms, g1-wholebody's prior
        return self._with_posture(StandingReach._passive_targets(self))

    def _task_obs(self) -> np.ndarray:
        torso = self.torso_command.copy()
        torso[:, 3] -= self.cfg.command_height[1]
        return np.concatenate([G1Walk._task_obs(self), self.arm_now, self.arm_ahead, torso], 1)

    def _task_metrics(self) -> dict[str, np.ndarray]:
        e = self._errors()
        return {
            **StandingReach._task_metrics(self),
            "lin_vel_error": np.linalg.norm(e["lin_vel"], axis=1),
            "yaw_rate_error": np.abs(e["yaw_rate"]),
            "torso_error_rad": np.linalg.norm(e["torso"], axis=1),
            "height_error_m": np.abs(e["height"]),
        }

    def _reset_task(self, idx: np.ndarray) -> None:
        self.external[idx] = False
        self._draw_commands(idx)
        self._score[idx] = 0.0
        self._heading.reset(idx)
        super()._reset_task(idx)  # the scene, the instruction, the arms (and the expert's step)
