"""``g1-reach-standing``: the reach scene with the G1 standing on the floor, no weld.

The hierarchy's robot. The action is System 0's: legs and waist (15 DoF), exactly as in
``g1-balance``, whose observation layout this task keeps (the arm targets now and
``lookahead_s`` ahead are the last 28 columns of ``policy``). The arms are driven by their PD
loops towards targets given from above:

- ``arm_source="external"`` (the hierarchy): ``command_arms`` sets the targets before each
  step, from System 1's newest chunk.
- ``arm_source="expert"`` (training System 0, recording demonstrations): the scripted expert
  plans a chunk of ``chunk`` targets every ``replan_steps`` steps (``ReachExpert.plan``) and the
  env follows it, the way the hierarchy follows System 1.

The instruction, balls, success tests and head camera are ``g1-reach``'s. An episode ends when
the robot falls, when the instruction is done (``on_done="end"``) or, for training System 0
through many reaches in one 20 s episode, the next instruction is drawn in place
(``on_done="next"``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import mujoco
import numpy as np

from physiflow.envs.g1.balance import BalanceConfig, G1Balance
from physiflow.envs.g1.reach import ReachExpert, ReachScene, ReachTask
from physiflow.envs.g1.stand import G1Stand
from physiflow.errors import UserError


@dataclass(frozen=True)
class StandingReachScene(ReachScene):
    """The reach scene on a free-standing robot: where the arm targets come from, and what
    happens when an instruction is done. A config class puts this after its robot-side config
    and calls ``check_standing_scene`` from its ``__post_init__``."""

    arm_source: Literal["external", "expert"] = "external"
    on_done: Literal["end", "next"] = "end"
    chunk: int = 50
    """Targets per planned chunk (``arm_source="expert"``)."""
    replan_steps: int = 10
    expert_targets: Literal["closed_loop", "plan"] = "closed_loop"
    """What the scripted expert sends down now (``arm_source="expert"``): ``closed_loop``, its
    step with the real palm's error integrated every control step (the welded robot's expert);
    ``plan``, the targets of its chunk (``ReachExpert.plan``, replanned every
    ``replan_steps`` from where the last chunk said the arms should be), exactly what the
    hierarchy's scripted System 1 sends and so what a learned System 1 should imitate."""
    expert_rest_gain: float = 0.05
    """The scripted expert's pull towards the default arm pose in the IK's null space: without
    it a touch right after raising the same arm folded the arm and never arrived."""

    def check_standing_scene(self) -> None:
        self.check_scene()
        if self.arm_source not in ("external", "expert"):
            raise UserError(f"arm_source must be external or expert, got {self.arm_source!r}")
        if self.on_done not in ("end", "next"):
            raise UserError(f"on_done must be end or next, got {self.on_done!r}")
        if self.expert_targets not in ("closed_loop", "plan"):
            raise UserError(
                f"expert_targets must be closed_loop or plan, got {self.expert_targets!r}"
            )
        if not self.expert_rest_gain >= 0.0:
            raise UserError(f"expert_rest_gain must be >= 0, got {self.expert_rest_gain}")
        if not 1 <= self.replan_steps <= self.chunk:
            raise UserError(
                f"replan_steps must be in [1, chunk={self.chunk}], got {self.replan_steps}"
            )


@dataclass(frozen=True)
class ReachStandingConfig(BalanceConfig, StandingReachScene):
    sim_dt: float = 0.001
    """1 kHz physics and PD, the text's System 0 loop."""
    episode_s: float = 10.0

    def __post_init__(self) -> None:
        BalanceConfig.__post_init__(self)
        self.check_standing_scene()


class StandingReach(ReachTask):
    """The reach task on a free-standing robot, mixed into a robot task whose policy is
    System 0 (``G1ReachStanding``: ``g1-balance``; ``G1ReachWholeBody``: ``g1-wholebody``):
    arm targets from above (``command_arms``) or the scripted expert, the instruction's
    progress, and episodes that end or go on when an instruction is done."""

    cfg: StandingReachScene
    body_command_dim = 0
    """Columns of System 0's command after the 14 arm targets (a whole-body controller's
    base velocity, torso and height)."""

    def __init__(
        self,
        num_envs: int = 1,
        seed: int = 0,
        config=None,
        nthread: int | None = None,
        templates: dict[str, tuple[str, ...]] | None = None,
        compositions: set[tuple[str, str]] | None = None,
        connectors: dict[int, tuple[str, ...]] | None = None,
    ):
        self._init_task(templates, compositions, connectors)
        super().__init__(num_envs, seed, config, nthread)

    def _setup_arms(self) -> None:
        """The arm-side state: targets (offsets from the default pose) now and ahead, the
        scripted expert and its chunks."""
        n, cfg = self.num_envs, self.cfg
        self._arm_limits()
        self.lookahead = int(round(cfg.lookahead_s / cfg.ctrl_dt))
        self.arm_now = np.zeros((n, 14))
        """The arm targets (offsets from the default pose) applied in the next step."""
        self.arm_ahead = np.zeros((n, 14))
        # A slower hand than on the welded robot (1.2 cm a step, not 2): arriving fast makes
        # the body sway and the palm leave the ball before the hold time is up.
        self.expert = (
            ReachExpert(
                self,
                max_step_m=0.012,
                rest_gain=cfg.expert_rest_gain,
            )
            if cfg.arm_source == "expert"
            else None
        )
        self.plan = np.zeros((n, cfg.chunk, 14))
        self.poses = np.zeros((n, cfg.chunk, 14))
        self.plan_start = np.zeros(n, dtype=np.int64)
        self.replan = np.zeros(n, dtype=bool)  # at the next step, whatever the chunk's age
        self.goals_done = np.zeros(n, dtype=np.int64)

    def _arm_limits(self) -> None:
        r = self.robot
        self.arm_default = r.default_joints[self.arm_act]
        self.arm_low = r.joint_low[self.arm_act] - self.arm_default
        self.arm_high = r.joint_high[self.arm_act] - self.arm_default

    def _spec_extras(self) -> dict[str, Any]:
        return {"image_shape": (self.cfg.image_size, self.cfg.image_size, 3)}

    def safe_command(self) -> np.ndarray:
        """System 0's command [14 + body_command_dim] when nothing is asked of it: the arms
        at their default pose (and, for a whole-body controller, standing still upright)."""
        return np.zeros(14)

    def _arm_columns(self) -> slice:
        """Where the arm targets now and ahead lie in the ``policy`` observation."""
        return slice(-28, None)

    # -- the arms -----------------------------------------------------------------------------
    def command_arms(
        self, now: np.ndarray, ahead: np.ndarray, obs: dict[str, np.ndarray] | None = None
    ) -> None:
        """Set the arm targets [N, 14] (offsets from the default pose) for the next step and
        the ones ``lookahead_s`` later; with ``obs``, write them into its ``policy`` group too
        (the columns System 0 reads them from)."""
        now = np.clip(
            np.asarray(now, dtype=np.float64).reshape(self.num_envs, 14),
            self.arm_low,
            self.arm_high,
        )
        ahead = np.clip(
            np.asarray(ahead, dtype=np.float64).reshape(self.num_envs, 14),
            self.arm_low,
            self.arm_high,
        )
        self.arm_now[:], self.arm_ahead[:] = now, ahead
        if obs is not None:
            obs["policy"][:, self._arm_columns()] = np.concatenate([now, ahead], 1)

    def _follow_expert(self, idx: np.ndarray) -> None:
        """The next step's targets of envs ``idx`` from the scripted expert (``expert_targets``):
        now, its closed-loop step (the real palm's error integrated, as on the welded robot) or
        its chunk's target; ahead, its chunk ``lookahead_s`` on, planned every
        ``replan_steps`` (``ReachExpert.plan``)."""
        cfg = self.cfg
        if cfg.expert_targets == "plan":
            for i in idx:
                k = min(self.elapsed[i] - self.plan_start[i], cfg.chunk - 1)
                if self.elapsed[i] == 0 or k >= cfg.replan_steps or self.replan[i]:
                    start = np.zeros(14) if self.elapsed[i] == 0 else self.poses[i, k]
                    self.poses[i], self.plan[i] = self.expert.plan(i, start, cfg.chunk)
                    self.plan_start[i], k, self.replan[i] = self.elapsed[i], 0, False
                self.arm_now[i] = self.plan[i, k]
                self.arm_ahead[i] = self.plan[i, min(k + self.lookahead, cfg.chunk - 1)]
            return
        self.expert.step(idx)
        now = self.expert.cmd
        for i in idx:
            k = self.elapsed[i] - self.plan_start[i]
            if self.elapsed[i] == 0 or k >= cfg.replan_steps or self.replan[i]:
                # Only the rows System 0 will look at before the next replan.
                horizon = min(cfg.chunk, cfg.replan_steps + self.lookahead)
                _, self.plan[i, :horizon] = self.expert.plan(i, now[i], horizon)
                self.plan[i, horizon:] = self.plan[i, horizon - 1]
                self.plan_start[i], k, self.replan[i] = self.elapsed[i], 0, False
            self.arm_now[i] = now[i]
            self.arm_ahead[i] = self.plan[i, min(k + self.lookahead, cfg.chunk - 1)]

    def _passive_targets(self) -> np.ndarray:
        targets = np.tile(self.robot.default_joints, (self.num_envs, 1))
        targets[:, self.arm_act] = self.arm_default + self.arm_now
        return targets

    def _task_metrics(self) -> dict[str, np.ndarray]:
        q = self.sim.qpos[:, self.robot.qpos_adr[self.arm_act]] - self.arm_default
        return {
            "arm_tracking_error_rad": np.abs(q - self.arm_now).mean(1),
            "target_distance_m": self.target_distance(),
        }

    # -- episodes -----------------------------------------------------------------------------
    def _reset_task(self, idx: np.ndarray) -> None:
        super()._reset_task(idx)
        self.arm_now[idx] = 0.0
        self.arm_ahead[idx] = 0.0
        self.goals_done[idx] = 0
        if self.expert is not None:
            self._follow_expert(idx)

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        reward, fell, info = super()._outcome()  # g1-balance's rewards; fell = fallen
        p = self._progress()
        done = p["finished"] | p["refuse_over"]
        self.goals_done += p["finished"]
        info.update(
            fell=fell.copy(),
            step_done=p["step_done"],
            active_step=self.active.copy(),
            instructions=list(self.instructions),
        )
        if self.cfg.on_done == "end":
            info["success"] = (p["finished"] | p["refused_ok"]) & ~fell
            terminated = fell | done
        else:
            # Many instructions in one episode: draw the next one in place, keep standing.
            terminated = fell
            again = np.flatnonzero(done & ~fell)
            if len(again):
                keep_now, keep_ahead = self.arm_now[again].copy(), self.arm_ahead[again].copy()
                ReachTask._reset_task(self, again)
                self.reached[again] = -1
                self.arm_now[again], self.arm_ahead[again] = keep_now, keep_ahead
                self.replan[again] = True
            info["metrics"]["instructions_done"] = self.goals_done.astype(np.float64)
        if self.expert is not None:
            self._follow_expert(np.arange(self.num_envs))
        return reward, terminated, info


class G1ReachStanding(StandingReach, G1Balance):
    name = "g1-reach-standing"
    config_type = ReachStandingConfig
    cfg: ReachStandingConfig

    def _edit_scene(self, spec: mujoco.MjSpec) -> None:
        self._add_scene(spec)

    def _setup(self) -> None:
        G1Stand._setup(self)  # (not g1-balance's references: the arms' targets come from above)
        self._setup_task()
        self._setup_arms()
        self._reset_task(np.arange(self.num_envs))

    def _task_obs(self) -> np.ndarray:
        return np.concatenate([self.arm_now, self.arm_ahead], axis=1)
