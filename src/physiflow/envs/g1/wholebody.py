"""``g1-wholebody``: one lower-body policy for every command an upper layer can send.

System 0 as AMO trains it on the G1 and deployed Psi_0 code drives it: the policy moves legs
and waist (15 DoF) at 50 Hz over the PD loop at 1 kHz and follows, at once,

- a base velocity (forward, lateral, yaw rate; standing still is a frequent command), with
  ``g1-walk``'s gait clock;
- a torso orientation (roll and pitch against gravity, yaw against the pelvis's heading) and
  a pelvis height: leaning to reach far, crouching to reach low;
- the arms' joint targets, which their PD loops follow as in ``g1-balance`` (random smooth
  motions and scripted gestures) and, in ``reach_prob`` of the episodes, reaching motions:
  a hand goes to a point in front of the robot (near or beyond arm's length, high or down to
  the knees), stays, comes back, and the next reach follows; seen now and ``lookahead_s``
  ahead.

A command curriculum widens every command range together: the ranges are ``level`` times the
configured ones, and ``level`` rises after a block of episodes that mostly tracked well, and
drops after one that mostly fell. Pushes and domain randomisation are
``g1-stand``'s. Every reward term is logged by name.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from physiflow.envs.g1 import rewards as rw
from physiflow.envs.g1.balance import ARM_JOINTS, BalanceConfig, G1Balance
from physiflow.envs.g1.math import gravity_in_body, rotate_inverse
from physiflow.envs.g1.robot import ik_step
from physiflow.envs.g1.stand import PushConfig
from physiflow.envs.g1.walk import G1Walk, WalkConfig
from physiflow.envs.options import check_positive, check_range
from physiflow.errors import UserError


@dataclass(frozen=True)
class WholeBodyRewards:
    tracking_lin_vel: float = 1.5
    tracking_ang_vel: float = 0.75
    feet_phase: float = 1.0
    torso: float = 1.0
    """Tracking of the commanded torso roll, pitch and yaw."""
    height: float = 3.0
    """Tracking of the commanded pelvis height. 1.0 until 32.2M steps of the teacher: it
    never crouched, under the first reward width and 4.5M steps of the wider one."""
    lin_vel_z: float = -0.5
    ang_vel_xy: float = -0.05
    pose: float = -0.02
    action_rate: float = -0.01
    alive: float = 0.25
    fall: float = -10.0


@dataclass(frozen=True)
class Curriculum:
    enabled: bool = True
    start: float = 0.2
    """The first level: every command range at this fraction of its configured span."""
    minimum: float | None = None
    """The lowest level a demotion reaches; None: ``start``. Below ``start`` when a run
    starts high (a warm start that already follows most commands) and must find its level."""
    step: float = 0.05
    episodes: int = 64
    """Finished episodes per decision."""
    promote: float = 0.9
    """Raise the level when at least this fraction of a block tracked well (``gate``)."""
    demote: float = 0.5
    """Lower it when fewer than this fraction lasted (checked before a promotion)."""
    good_tracking: float = 0.6
    """An episode tracked well when its mean tracking reward (velocity, torso, height; each in
    [0, 1]) over the steps it ran reached this."""
    gate: Literal["tracking", "lasted_and_tracking"] = "tracking"
    """What a promotion asks of an episode: that it tracked well (``tracking``, as
    legged_gym's command curriculum), or that it also lasted the whole episode
    (``lasted_and_tracking``). The second held the first teacher at the first two levels for
    6.9M steps: pushes, which do not depend on the commands, ended 27 % of its episodes there
    (3 % without pushes), and the commands stayed so small that its velocity error, 0.123
    m/s, was a standing policy's (0.126; ``benchmarks/g1_wholebody.py --sections causes``).
    Falls still lower the level."""


@dataclass(frozen=True)
class WholeBodyConfig(WalkConfig, BalanceConfig):
    sim_dt: float = 0.001
    """1 kHz physics and PD, the text's System 0 loop."""
    command_roll: tuple[float, float] = (-0.3, 0.3)
    command_pitch: tuple[float, float] = (-0.2, 0.5)
    """Torso pitch, radians; positive leans forward."""
    command_yaw: tuple[float, float] = (-0.8, 0.8)
    """Yaw rate of the base, rad/s (``g1-walk``'s command)."""
    command_torso_yaw: tuple[float, float] = (-0.5, 0.5)
    """Torso yaw against the pelvis's heading, radians."""
    command_height: tuple[float, float] = (0.58, 0.78)
    """Pelvis height, metres (0.78: standing)."""
    zero_command_prob: float = 0.3
    """Episodes (and resamples) whose base velocity command is 0: standing still."""
    neutral_torso_prob: float = 0.2
    """Episodes (and resamples) whose torso command is upright at standing height."""
    reach_prob: float = 0.3
    """Episodes whose arms play reaching motions (``reach_poses``) instead of ``g1-balance``'s
    random motions and gestures."""
    reach_s: tuple[float, float] = (0.6, 1.2)
    """Time for a hand to go out to a reach pose (and back), seconds."""
    reach_hold_s: tuple[float, float] = (0.3, 1.5)
    torso_sigma: float = 0.1
    """Width of the torso reward, exp(-|roll, pitch, yaw error|^2 / sigma), in rad^2. Until
    27.6M steps of the teacher it was 0.05, under which a 0.5 rad lean earned exp(-5): no
    gradient towards the far end of the commands."""
    height_sigma: float = 0.02
    """Width of the height reward, exp(-error^2 / sigma), in m^2: its slope is steepest at a
    10 cm error and still 0.5 of that at 19 cm, so every command of the 20 cm range pulls.
    Until 27.6M steps of the teacher it was 0.005, under which a command 16 cm below standing
    earned exp(-5) whatever the policy did, and the teacher never crouched (0.76 m for every
    command from 0.60 to 0.78)."""
    fall_height: float = 0.4
    posture_prior: bool = False
    """The PD targets' nominal pose follows the torso and height commands, and the policy's
    actions are offsets from it: knees, hips and ankles bent for the commanded pelvis height
    (feet flat and under the hips, from the legs' forward kinematics, ``crouch_table``), the
    waist turned to the commanded torso roll, pitch and yaw. A crouch of 16 cm bends the
    knees 1.2 rad beyond the default, 4.8 actions' worth at ``action_scale`` 0.25, far outside
    what the teacher's Gaussian explores (std 0.1-0.33): without the prior it never crouched.
    Off for the policies trained before it; a policy trained with it drives only envs with
    it (``ActionSpace.reference``)."""
    posture_waist: bool = True
    """With ``posture_prior``, the waist's nominal pose also turns to the torso command. Off
    for a policy started from one that learned the torso commands without the prior (the
    34.4M-step teacher): its actions already turn the waist, and the prior's turn on top
    overshoots (after 1.6M steps of fine-tuning under it, torso error 0.283 rad against the
    teacher's 0.116, the error rising with the command at 0.65 and 0.77 of it in roll and yaw;
    ``benchmarks/g1_wholebody.py --sections torso``, docs/results/g1.md)."""
    push: PushConfig = field(default_factory=lambda: PushConfig(force_n=(30.0, 100.0)))
    curriculum: Curriculum = field(default_factory=Curriculum)
    wholebody_rewards: WholeBodyRewards = field(default_factory=WholeBodyRewards)

    def __post_init__(self) -> None:
        WalkConfig.__post_init__(self)
        for name in ("command_roll", "command_pitch", "command_torso_yaw"):
            check_range(name, getattr(self, name), -math.pi / 2)
        check_range("command_height", self.command_height, self.fall_height, strict=True)
        check_positive("torso_sigma", self.torso_sigma)
        check_positive("height_sigma", self.height_sigma)
        if not 0.0 <= self.neutral_torso_prob <= 1.0:
            raise UserError(f"neutral_torso_prob must lie in [0, 1], got {self.neutral_torso_prob}")
        c = self.curriculum
        if not (0.0 < c.start <= 1.0 and 0.0 < c.step <= 1.0):
            raise UserError(
                f"curriculum start and step must lie in (0, 1], got {c.start} and {c.step}"
            )
        if c.minimum is not None and not 0.0 < c.minimum <= c.start:
            raise UserError(
                f"curriculum.minimum must lie in (0, start = {c.start}], got {c.minimum}"
            )
        check_positive("curriculum.episodes", c.episodes)
        if c.gate not in ("tracking", "lasted_and_tracking"):
            raise UserError(
                f"curriculum.gate must be tracking or lasted_and_tracking, got {c.gate!r}"
            )
        if not 0.0 <= self.reach_prob <= 1.0:
            raise UserError(f"reach_prob must lie in [0, 1], got {self.reach_prob}")
        check_range("reach_s", self.reach_s, 0.0, strict=True)
        check_range("reach_hold_s", self.reach_hold_s, 0.0)


class G1WholeBody(G1Walk, G1Balance):
    """Batched ``g1-wholebody``; see the module docstring."""

    name = "g1-wholebody"
    config_type = WholeBodyConfig
    cfg: WholeBodyConfig

    def _edit_scene(self, spec: mujoco.MjSpec) -> None:
        spec.add_sensor(
            name="torso_quat",
            type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
            objtype=mujoco.mjtObj.mjOBJ_XBODY,  # the body's frame (BODY: its inertial frame)
            objname="torso_link",
        )

    def _setup(self) -> None:
        n = self.num_envs
        # (before the parents' setup: g1-balance draws each env's task state in its own)
        self.command = np.zeros((n, 3))
        self.torso_command = np.zeros((n, 4))  # roll, pitch, yaw, height
        self.external = np.zeros((n, 2), dtype=bool)
        """Per env, whether its velocity and its torso command come from ``set_commands`` (not
        redrawn until the env resets)."""
        self._clip_warned: set[str] = set()
        self.level = self.cfg.curriculum.start if self.cfg.curriculum.enabled else 1.0
        self._score = np.zeros(n)  # summed tracking reward of the running episode
        self._heading = WindowMean(n, round(HEADING_WINDOW_S / self.cfg.ctrl_dt))
        self._block: list[tuple[bool, bool]] = []  # (lasted, tracked well) per finished episode
        # Reaching motions: a library of arm poses, then per env its hand, poses and timing.
        if REACH_POSES not in _LIBRARY:  # the same kinematics in every g1-wholebody env
            _LIBRARY[REACH_POSES] = reach_poses(self.robot, REACH_POSES)
        self.reach_library = _LIBRARY[REACH_POSES]
        self.reaching = np.zeros(n, dtype=bool)
        self.reach_hand = np.zeros((n, REACH_CYCLES), dtype=np.int64)
        self.reach_pose = np.zeros((n, REACH_CYCLES), dtype=np.int64)
        self.reach_out = np.ones(n)
        self.reach_hold = np.ones(n)
        super()._setup()
        self.command[:] = 0.0
        self.torso_adr = self.robot.sensor_adr["torso_quat"]
        if self.cfg.posture_prior:
            if "crouch" not in _LIBRARY:
                _LIBRARY["crouch"] = crouch_table(self.robot)
            self.crouch = _LIBRARY["crouch"]
            names = self.robot.joint_names
            self.leg_cols = np.array(
                [
                    [names.index(f"{side}_{j}_joint") for j in ("hip_pitch", "knee", "ankle_pitch")]
                    for side in ("left", "right")
                ]
            )
            self.waist_cols = np.array(
                [names.index(f"waist_{j}_joint") for j in ("roll", "pitch", "yaw")]
            )

    # -- commands -----------------------------------------------------------------------------
    def _span(self, pair: tuple[float, float], centre: float = 0.0) -> tuple[float, float]:
        """``pair`` shrunk towards ``centre`` to the curriculum's level."""
        return centre + self.level * (pair[0] - centre), centre + self.level * (pair[1] - centre)

    def _draw_commands(self, idx: np.ndarray) -> None:
        cfg, k = self.cfg, len(idx)
        cmd = np.stack(
            [
                self.rng.uniform(*self._span(cfg.command_vx), size=k),
                self.rng.uniform(*self._span(cfg.command_vy), size=k),
                self.rng.uniform(*self._span(cfg.command_yaw), size=k),
            ],
            axis=1,
        )
        cmd[self.rng.random(k) < cfg.zero_command_prob] = 0.0
        self.command[idx] = cmd
        top = cfg.command_height[1]
        self.torso_command[idx] = np.stack(
            [
                self.rng.uniform(*self._span(cfg.command_roll), size=k),
                self.rng.uniform(*self._span(cfg.command_pitch), size=k),
                self.rng.uniform(*self._span(cfg.command_torso_yaw), size=k),
                self.rng.uniform(*self._span(cfg.command_height, centre=top), size=k),
            ],
            axis=1,
        )
        neutral = idx[self.rng.random(k) < cfg.neutral_torso_prob]
        self.torso_command[neutral] = (0.0, 0.0, 0.0, top)

    def set_commands(
        self, velocity: np.ndarray | None = None, torso: np.ndarray | None = None
    ) -> None:
        """Commands from above (the hierarchy) for every env, kept until the env resets:
        ``velocity`` [N, 3] or [3] (forward and lateral m/s, yaw rate rad/s) and ``torso``
        [N, 4] or [4] (roll, pitch, torso yaw in radians, pelvis height in metres).

        NaN or infinite values are refused with a one-line error, before anything is set or
        simulated: they have no nearest safe value. Values outside the configured ranges (the
        ranges the controller was trained on) are clipped to them with a warning logged the
        first time each field is clipped: an upper system that overshoots should get the
        nearest command the controller knows, not a robot left without one."""
        if velocity is None and torso is None:
            raise UserError("set_commands needs a velocity or a torso command")
        cfg, n = self.cfg, self.num_envs
        names = {
            "velocity": ("command_vx", "command_vy", "command_yaw"),
            "torso": ("command_roll", "command_pitch", "command_torso_yaw", "command_height"),
        }
        checked = {}
        for kind, value in (("velocity", velocity), ("torso", torso)):
            if value is None:
                continue
            fields = names[kind]
            try:
                a = np.asarray(value, dtype=np.float64)
            except (TypeError, ValueError):
                raise UserError(f"{kind} command: expected numbers, got {value!r}") from None
            if a.shape == (len(fields),):
                a = np.tile(a, (n, 1))
            if a.shape != (n, len(fields)):
                raise UserError(
                    f"{kind} command: expected shape ({n}, {len(fields)}) or "
                    f"({len(fields)},), got {a.shape}"
                )
            if not np.isfinite(a).all():
                raise UserError(f"{kind} command has NaN or infinite values: refused")
            low = np.array([getattr(cfg, f)[0] for f in fields])
            high = np.array([getattr(cfg, f)[1] for f in fields])
            clipped = np.clip(a, low, high)
            out = [  # (beyond rounding: an average of commands at a range's end is not out)
                j
                for j in np.flatnonzero((np.abs(clipped - a) > 1e-9).any(0))
                if fields[j] not in self._clip_warned
            ]
            if out:
                self._clip_warned.update(fields[j] for j in out)
                logging.getLogger("physiflow").warning(
                    "%s command outside the trained range, clipped (logged once a field): %s",
                    kind,
                    ", ".join(f"{fields[j]} to [{low[j]:g}, {high[j]:g}]" for j in out),
                )
            checked[kind] = clipped
        if "velocity" in checked:
            self.command[:] = checked["velocity"]
            self.external[:, 0] = True
        if "torso" in checked:
            self.torso_command[:] = checked["torso"]
            self.external[:, 1] = True

    def _reset_task(self, idx: np.ndarray) -> None:
        self.external[idx] = False
        G1Balance._reset_task(self, idx)  # the arms' motions
        cfg, k = self.cfg, len(idx)
        self.reaching[idx] = self.rng.random(k) < cfg.reach_prob
        self.reach_hand[idx] = self.rng.integers(2, size=(k, REACH_CYCLES))
        self.reach_pose[idx] = self.rng.integers(REACH_POSES, size=(k, REACH_CYCLES))
        self.reach_out[idx] = self.rng.uniform(*cfg.reach_s, size=k)
        self.reach_hold[idx] = self.rng.uniform(*cfg.reach_hold_s, size=k)
        self._draw_commands(idx)  # velocity, torso and height
        self._score[idx] = 0.0
        self._heading.reset(idx)

    def arm_reference(self, t: np.ndarray) -> np.ndarray:
        """``g1-balance``'s references, and for the reaching envs: after 0.5 s at home, cycles
        of out (smoothstep to the cycle's pose), hold, back, and a pause as long as the way
        out."""
        ref = G1Balance.arm_reference(self, t)
        rows = np.flatnonzero(self.reaching)
        if not len(rows):
            return ref
        out, hold = self.reach_out[rows], self.reach_hold[rows]
        period = 3.0 * out + hold
        tt = np.maximum(t[rows] - 0.5, 0.0)
        cycle = np.minimum((tt // period).astype(np.int64), REACH_CYCLES - 1)
        phase = tt - cycle * period
        s = np.clip(np.minimum(phase / out, (2.0 * out + hold - phase) / out), 0.0, 1.0)
        s = s * s * (3.0 - 2.0 * s)  # smoothstep: no velocity jump at either end
        hand = self.reach_hand[rows, cycle]
        pose = self.reach_library[hand, self.reach_pose[rows, cycle]]  # [k, 7] offsets
        offset = np.zeros((len(rows), 14))
        cols = hand[:, None] * 7 + np.arange(7)
        np.put_along_axis(offset, cols, s[:, None] * pose, axis=1)
        ref[rows] = np.clip(self.arm_default + offset, self.arm_low, self.arm_high)
        return ref

    def _passive_targets(self) -> np.ndarray:
        return self._with_posture(super()._passive_targets())

    def _with_posture(self, targets: np.ndarray) -> np.ndarray:
        """``targets`` plus the posture prior's offsets, where the task has it on."""
        if self.cfg.posture_prior:
            targets += self.posture_offsets()
        return targets

    def posture_offsets(self) -> np.ndarray:
        """[N, 29] the posture prior's offsets from the default pose for the present torso
        and height commands (zero upright at standing height)."""
        drop = np.maximum(self.cfg.command_height[1] - self.torso_command[:, 3], 0.0)
        table = self.crouch
        out = np.zeros((self.num_envs, len(self.robot.joint_names)))
        for j in range(3):  # hip pitch, knee, ankle pitch, both legs alike
            out[:, self.leg_cols[:, j]] = np.interp(drop, table[:, 0], table[:, 1 + j])[:, None]
        if self.cfg.posture_waist:
            out[:, self.waist_cols] = self.torso_command[:, :3]
        return out

    def _action_reference(self) -> str:
        if not self.cfg.posture_prior:
            return ""
        return "posture_prior=true" + ("" if self.cfg.posture_waist else " posture_waist=false")

    # -- observation --------------------------------------------------------------------------
    def _task_obs_dim(self) -> int:
        return G1Walk._task_obs_dim(self) + G1Balance._task_obs_dim(self) + 4

    def _task_obs(self) -> np.ndarray:
        torso = self.torso_command.copy()
        torso[:, 3] -= self.cfg.command_height[1]
        return np.concatenate([G1Walk._task_obs(self), G1Balance._task_obs(self), torso], 1)

    def policy_view(self, task: str) -> np.ndarray:
        """The columns of this task's ``policy`` observation that form ``task``'s (``g1-walk``:
        proprioception and the velocity command with its gait clock; ``g1-balance``:
        proprioception and the arm references), so that those tasks' policies run on the same
        episodes (their ``velocity`` and ``privileged`` groups are this task's)."""
        walk = G1Walk._task_obs_dim(self)
        arms = G1Balance._task_obs_dim(self)
        common = self.spec.obs_shapes["policy"][0] - self._task_obs_dim()
        if task == "g1-walk":
            return np.arange(common + walk)
        if task == "g1-balance":
            return np.r_[np.arange(common), common + walk + np.arange(arms)]
        raise UserError(f"g1-wholebody has no view for {task!r}; expected g1-walk or g1-balance")

    # -- measurement --------------------------------------------------------------------------
    def torso_angles(self) -> np.ndarray:
        """[N, 3] the torso's roll and pitch against gravity and its yaw against the pelvis."""
        torso = self.sim.sensordata[:, self.torso_adr]  # the torso link's frame, world
        g = gravity_in_body(torso)  # (sin pitch, -sin roll cos pitch, -cos roll cos pitch)
        roll = np.arctan2(-g[:, 1], -g[:, 2])
        pitch = np.arcsin(np.clip(g[:, 0], -1.0, 1.0))
        yaw = _wrap(_yaw(torso) - _yaw(self.sim.qpos[:, 3:7]))
        return np.stack([roll, pitch, yaw], axis=1)

    def _errors(self) -> dict[str, np.ndarray]:
        qpos, qvel = self.sim.qpos, self.sim.qvel
        local_vel = rotate_inverse(qpos[:, 3:7], qvel[:, :3])
        angles = self.torso_angles()
        d_angle = angles - self.torso_command[:, :3]
        d_angle[:, 2] = _wrap(d_angle[:, 2])
        return {
            "lin_vel": self.command[:, :2] - local_vel[:, :2],
            "yaw_rate": self.command[:, 2] - qvel[:, 5],
            "torso": d_angle,
            "height": qpos[:, 2] - self.torso_command[:, 3],
        }

    # -- reward -------------------------------------------------------------------------------
    def _rewards(self):
        values, fell = self._common_terms()
        del values["upright"]  # the torso command says how upright
        values.update(self._walk_terms())
        e = self._errors()
        self._heading.push(e["yaw_rate"])
        values.update(
            torso=rw.tracking(rw.squared_norm(e["torso"]), sigma=self.cfg.torso_sigma),
            height=rw.tracking(e["height"] ** 2, sigma=self.cfg.height_sigma),
        )
        tracking = ("tracking_lin_vel", "tracking_ang_vel", "torso", "height")
        self._score += sum(values[name] for name in tracking) / len(tracking)
        return rw.scaled(self.cfg.wholebody_rewards, values), fell

    def _task_metrics(self) -> dict[str, np.ndarray]:
        e = self._errors()
        return {
            **G1Balance._task_metrics(self),
            "lin_vel_error": np.linalg.norm(e["lin_vel"], axis=1),
            "yaw_rate_error": np.abs(e["yaw_rate"]),
            "heading_rate_error": np.abs(self._heading.mean()),
            "torso_error_rad": np.linalg.norm(e["torso"], axis=1),
            "height_error_m": np.abs(e["height"]),
            "curriculum_level": np.full(self.num_envs, self.level),
        }

    # -- episodes and the curriculum ----------------------------------------------------------
    def step(self, action):
        every = int(round(self.cfg.resample_s / self.cfg.ctrl_dt))
        resample = (self.elapsed > 0) & (self.elapsed % every == 0) & ~self.external.all(1)
        if resample.any():
            idx = np.flatnonzero(resample)
            given = self.external[idx]
            kept = self.command[idx].copy(), self.torso_command[idx].copy()
            self._draw_commands(idx)  # both kinds; the ones given from above are put back
            self.command[idx] = np.where(given[:, :1], kept[0], self.command[idx])
            self.torso_command[idx] = np.where(given[:, 1:], kept[1], self.torso_command[idx])
        # (past g1-walk's step, which would resample its own commands)
        return super(G1Walk, self).step(action)

    def _reset(self, idx: np.ndarray) -> None:
        # Score the finished episodes before their state is drawn anew (a first reset has
        # run no steps and scores nothing).
        steps = self.elapsed[idx]
        lived = steps > 0
        if self.cfg.curriculum.enabled and lived.any():
            good = self._score[idx][lived] / steps[lived] >= self.cfg.curriculum.good_tracking
            lasted = steps[lived] >= self.cfg.max_steps
            self._block += list(zip(lasted.tolist(), good.tolist(), strict=True))
            self._update_level()
        super()._reset(idx)

    def _update_level(self) -> None:
        c = self.cfg.curriculum
        while len(self._block) >= c.episodes:
            block, self._block = self._block[: c.episodes], self._block[c.episodes :]
            lasted = np.mean([b[0] for b in block])
            strict = c.gate == "lasted_and_tracking"
            good = np.mean([b[1] and (b[0] or not strict) for b in block])
            if lasted < c.demote:
                self.level = max(c.start if c.minimum is None else c.minimum, self.level - c.step)
            elif good >= c.promote:
                self.level = min(1.0, self.level + c.step)

    def state_dict(self) -> dict:
        """The curriculum's level, saved with PPO's checkpoints so a resumed run keeps it (its
        episodes start afresh: the physics is not saved)."""
        return {"level": self.level}

    def load_state_dict(self, state: dict) -> None:
        self.level = float(state["level"])


HEADING_WINDOW_S = 1.0
"""The window of ``heading_rate_error``: the yaw-rate error averaged over the last second.
A walking pelvis yaws back and forth with every step (0.50 rad/s of instantaneous error for
commands averaging 0.06 rad/s, 0.22 rad/s over 1 s, docs/results/g1.md), so the
instantaneous ``yaw_rate_error`` measures the gait's wobble as much as the turning; over one
second, about two steps, the wobble cancels and what remains is the heading the robot keeps."""


class WindowMean:
    """Per env, the mean of the last ``window`` values pushed (of fewer since a reset)."""

    def __init__(self, n: int, window: int):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.values = np.zeros((n, window))
        self.count = np.zeros(n, dtype=np.int64)

    def push(self, x: np.ndarray) -> None:
        rows = np.arange(len(self.count))
        self.values[rows, self.count % self.values.shape[1]] = x
        self.count += 1

    def mean(self) -> np.ndarray:
        seen = np.minimum(self.count, self.values.shape[1])
        return self.values.sum(1) / np.maximum(seen, 1)

    def reset(self, idx: np.ndarray) -> None:
        self.values[idx] = 0.0
        self.count[idx] = 0


REACH_POSES = 64
"""Poses per hand in the reaching library."""
REACH_CYCLES = 8
"""Reaches per episode (after the last the arm stays home, should an episode outlast them)."""
_LIBRARY: dict[int, np.ndarray] = {}


def reach_poses(
    robot,
    n: int,
    seed: int = 0,
    low: tuple[float, float, float] = (0.15, -0.15, -0.45),
    high: tuple[float, float, float] = (0.65, 0.45, 0.35),
    iterations: int = 60,
) -> np.ndarray:
    """[2, n, 7] arm poses (offsets from the default pose; left hand first, joints in
    ``LEFT_ARM`` / ``RIGHT_ARM`` order) that bring the palm towards points drawn uniformly in
    a box around the robot's front, in the pelvis frame of the home pose (x forward from
    0.15 to 0.65 m, y towards the hand's side from -0.15 to 0.45 m, z from 0.45 m below the
    pelvis to 0.35 m above it): near and beyond arm's length, up high and down to the knees.
    Damped least squares on the arm's 7 joints from the home pose, joint limits enforced; a
    point out of reach (measured: the palms end between 0.15 m below the pelvis and 0.35 m
    above it, up to 0.46 m in front) gives the arm stretched towards it, the pose in which
    an upper layer would ask System 0 to lean or crouch."""
    m = robot.model
    d = mujoco.MjData(m)
    rng = np.random.default_rng(seed)
    jac = np.zeros((3, m.nv))
    arm_idx = np.array([robot.joint_names.index(j) for j in ARM_JOINTS])
    out = np.zeros((2, n, 7))
    home = robot.default_qpos
    for h, side in enumerate(("left", "right")):
        site = m.site(f"{side}_palm").id
        cols = arm_idx[7 * h : 7 * h + 7]
        qadr, dofs = robot.qpos_adr[cols], robot.qvel_adr[cols]
        lo, hi = robot.joint_low[cols], robot.joint_high[cols]
        points = rng.uniform(low, high, size=(n, 3))
        if side == "right":
            points[:, 1] *= -1.0
        for i, p in enumerate(points):
            target = home[:3] + p
            d.qpos[:] = home
            for _ in range(iterations):
                mujoco.mj_kinematics(m, d)
                mujoco.mj_comPos(m, d)
                err = target - d.site_xpos[site]
                norm = np.linalg.norm(err)
                if norm < 1e-3:
                    break
                dq = ik_step(m, d, jac, site, dofs, err * min(1.0, 0.05 / norm), 0.05)
                d.qpos[qadr] = np.clip(d.qpos[qadr] + dq, lo, hi)
            out[h, i] = d.qpos[qadr] - home[qadr]
    return out


def crouch_table(robot, knee_max: float = 1.5, rows: int = 31) -> np.ndarray:
    """[k, 4] (pelvis drop in m, hip pitch, knee and ankle pitch offsets in rad): leg poses
    that lower the pelvis with the torso upright, the feet flat (hip + knee + ankle pitch as
    in the default pose) and the ankle under the hip as in the default pose (the hip's offset
    found by bisection for each knee offset), from the default pose (drop 0) to ``knee_max``
    rad more knee bend or the ankle's joint limit, whichever comes first (about 16 cm lower
    on the G1). Forward kinematics of the left leg; the right is its mirror image."""
    m, names = robot.model, robot.joint_names
    d = mujoco.MjData(m)
    cols = [names.index(f"left_{j}_joint") for j in ("hip_pitch", "knee", "ankle_pitch")]
    adr = robot.qpos_adr[cols]
    site = m.site("left_foot").id
    default = robot.default_qpos[adr]

    def foot(dh: float, dk: float) -> np.ndarray:  # the sole against the pelvis, world axes
        d.qpos[:] = robot.default_qpos
        d.qpos[adr] = default + (dh, dk, -(dh + dk))
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[site] - d.qpos[:3]

    x0, z0 = foot(0.0, 0.0)[[0, 2]]
    out = []
    for dk in np.linspace(0.0, knee_max, rows):
        lo, hi = -dk, dk  # the hip offset that keeps the ankle under the hip lies between
        sign = np.sign(foot(lo, dk)[0] - x0)
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            if np.sign(foot(mid, dk)[0] - x0) == sign:
                lo = mid
            else:
                hi = mid
        dh = 0.5 * (lo + hi)
        if default[2] - (dh + dk) < robot.joint_low[cols[2]]:
            break
        out.append((foot(dh, dk)[2] - z0, dh, dk, -(dh + dk)))
    return np.array(out)


def _yaw(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = quat.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi
