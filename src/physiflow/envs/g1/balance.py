"""``g1-balance``: the lower body keeps balance while the arms follow reference motions.

This is Psi_0's System 0 split: the policy moves legs + waist (15 DoF); the arms are driven
by their PD loops towards references that an upper layer would send (here: smooth random
joint-space trajectories and a few scripted gestures). The policy sees the arm reference now
and ``lookahead_s`` ahead, so it can lean before an arm swings. Pushes and domain
randomisation are those of ``g1-stand``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physiflow.envs.base import Reflection
from physiflow.envs.g1.robot import LEFT_ARM, RIGHT_ARM, joint_reflection
from physiflow.envs.g1.stand import G1Stand, StandConfig

ARM_JOINTS = LEFT_ARM + RIGHT_ARM
# Largest offset from the default pose per arm joint kind, radians.
AMPLITUDE = {"shoulder": 0.8, "elbow": 0.6, "wrist": 0.4}
GESTURES = ("wave", "raise_both", "reach_forward")


@dataclass(frozen=True)
class BalanceConfig(StandConfig):
    gesture_prob: float = 0.3
    """Fraction of episodes that play a scripted gesture instead of a random motion."""
    frequency_hz: tuple[float, float] = (0.1, 0.6)
    lookahead_s: float = 0.2


class G1Balance(G1Stand):
    name = "g1-balance"
    config_type = BalanceConfig
    cfg: BalanceConfig

    def _setup(self) -> None:
        super()._setup()
        r = self.robot
        self.arm_idx = np.array([r.joint_names.index(n) for n in ARM_JOINTS])
        self.arm_default = r.default_joints[self.arm_idx]
        self.arm_amp = np.array(
            [next(v for k, v in AMPLITUDE.items() if k in n) for n in ARM_JOINTS]
        )
        self.arm_low, self.arm_high = r.joint_low[self.arm_idx], r.joint_high[self.arm_idx]
        n, j = self.num_envs, len(ARM_JOINTS)
        self.amp = np.zeros((n, 2, j))
        self.freq = np.ones((n, 2, j))
        self.phase = np.zeros((n, 2, j))
        self.gesture = np.full(n, -1)
        self._reset_task(np.arange(n))  # references exist before the first reset

    def _task_obs_dim(self) -> int:
        return 2 * len(ARM_JOINTS)

    def _task_obs_mirror(self) -> Reflection:
        arms = joint_reflection(ARM_JOINTS)
        return Reflection.concat(arms, arms)  # the reference now and lookahead_s ahead

    def _reset_task(self, idx: np.ndarray) -> None:
        cfg, k, j = self.cfg, len(idx), len(ARM_JOINTS)
        self.amp[idx] = self.rng.uniform(0.0, 0.5, size=(k, 2, j)) * self.arm_amp
        self.freq[idx] = self.rng.uniform(*cfg.frequency_hz, size=(k, 2, j))
        self.phase[idx] = self.rng.uniform(0.0, 2 * np.pi, size=(k, 2, j))
        play = self.rng.random(k) < cfg.gesture_prob
        self.gesture[idx] = np.where(play, self.rng.integers(len(GESTURES), size=k), -1)

    def arm_reference(self, t: np.ndarray) -> np.ndarray:
        """[N, 14] arm joint targets at times ``t`` [N] seconds into each episode. Motions start
        from the default pose (the sinusoids are offset to zero at t = 0) and ramp in over 1 s."""
        tt = t[:, None, None]
        wave = self.amp * (np.sin(2 * np.pi * self.freq * tt + self.phase) - np.sin(self.phase))
        offset = wave.sum(1)
        for g, name in enumerate(GESTURES):
            rows = self.gesture == g
            if rows.any():
                offset[rows] = _gesture(name, t[rows])
        ramp = np.clip(t / 1.0, 0.0, 1.0)[:, None]
        return np.clip(self.arm_default + ramp * offset, self.arm_low, self.arm_high)

    def _time(self) -> np.ndarray:
        return self.elapsed * self.cfg.ctrl_dt

    def _passive_targets(self) -> np.ndarray:
        targets = super()._passive_targets()
        targets[:, self.arm_idx] = self.arm_reference(self._time())
        return targets

    def _task_obs(self) -> np.ndarray:
        t = self._time()
        now = self.arm_reference(t) - self.arm_default
        ahead = self.arm_reference(t + self.cfg.lookahead_s) - self.arm_default
        return np.concatenate([now, ahead], axis=1)

    def _task_metrics(self) -> dict[str, np.ndarray]:
        q = self.sim.qpos[:, self.robot.qpos_adr[self.arm_idx]]
        # Error against the reference the PD loop was tracking during this control step.
        ref = self.arm_reference(np.maximum(self._time() - self.cfg.ctrl_dt, 0.0))
        return {"arm_tracking_error_rad": np.abs(q - ref).mean(1)}


def _gesture(name: str, t: np.ndarray) -> np.ndarray:
    """Scripted arm offsets [len(t), 14] (left arm first, then right; joint order of the arms:
    shoulder pitch, roll, yaw, elbow, wrist roll, pitch, yaw)."""
    out = np.zeros((len(t), 14))
    s = np.sin(2 * np.pi * 0.5 * t)
    if name == "wave":  # right arm up and out, forearm swinging
        out[:, 7 + 0] = -1.2
        out[:, 7 + 1] = -0.6
        out[:, 7 + 3] = -0.6 + 0.4 * s
    elif name == "raise_both":  # both arms forward and up, slowly up and down
        out[:, 0] = out[:, 7] = -1.0 - 0.4 * s
        out[:, 3] = out[:, 10] = -0.8
    elif name == "reach_forward":  # alternate reaching with each arm
        out[:, 0] = -0.9 * (0.5 + 0.5 * s)
        out[:, 7] = -0.9 * (0.5 - 0.5 * s)
        out[:, 3] = out[:, 10] = -0.9
    return out
