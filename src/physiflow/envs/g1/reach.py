"""``g1-reach``: language-conditioned reaching with the G1's arms.

2-4 coloured balls lie at random reachable positions on a table in front of the robot; an
instruction from templates names a hand and a ball ("touch the red ball with your left hand",
"point at the blue ball with your right hand", "raise your right arm"). Success: the named palm
within ``success_radius`` of the named ball (touch), within 15 degrees of the ball's direction
from the shoulder and at least 0.2 m out (point), or 0.25 m above the shoulder (raise);
an episode ends ``hold_s`` after that first holds (a success if it still holds) or after
``episode_s``.

The policy moves the 14 arm joints (targets around the default pose); the legs and waist hold
the home pose. The PD loop alone cannot keep the G1 upright (``g1-stand``'s baseline falls in
about 1.3 s), so until the ``g1-balance`` controller is shipped the pelvis is welded to the
world. A head camera renders only simple geometry (the table, the balls, dark spheres on the
palms): the full meshes and the floor's texture are what makes software rendering slow, and the
balls and hands are what the model must see. The balls lie on the table rather than float: from
one camera a floating ball's distance is only told by its apparent size (a pixel or two at
64x64), while on a table its place in the image fixes its position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from physiflow.envs.base import Obs
from physiflow.envs.g1.base import G1Config, G1Env
from physiflow.envs.g1.robot import LEFT_ARM, RIGHT_ARM
from physiflow.envs.options import check_positive, check_range
from physiflow.errors import UserError

COLORS = {
    "red": (0.9, 0.1, 0.1, 1.0),
    "green": (0.1, 0.75, 0.2, 1.0),
    "blue": (0.15, 0.3, 0.95, 1.0),
    "yellow": (0.95, 0.85, 0.1, 1.0),
}
HANDS = ("left", "right")
TEMPLATES = {
    "touch": (
        "touch the {color} ball with your {hand} hand",
        "reach for the {color} ball with your {hand} hand",
        "put your {hand} hand on the {color} ball",
    ),
    "point": ("point at the {color} ball with your {hand} hand",),
    "raise": ("raise your {hand} arm",),
}


_HEAD_VIEW = mujoco.MjvOption()
# The table, balls and hand proxies only: no meshes, no floor (its texture alone costs two
# thirds of the frame time in software rendering).
_HEAD_VIEW.geomgroup[:] = [0, 1, 0, 0, 0, 0]

HELD_OUT = frozenset({("red", "left"), ("blue", "right")})
"""The (colour, hand) pairs kept out of training data, for tests of compositional transfer:
every colour and every hand still appears in training, never these two together."""
SPLITS = {
    "held-out": HELD_OUT,
    "train": frozenset((c, h) for c in COLORS for h in HANDS) - HELD_OUT,
}


def parse_compositions(items: tuple[str, ...] | list[str]) -> frozenset[tuple[str, str]] | None:
    """``("train",)``, ``("held-out",)`` or pairs like ``("red:left", "blue:right")`` -> a set of
    (colour, hand) pairs; empty -> None (every pair)."""
    if not items:
        return None
    if len(items) == 1 and items[0] in SPLITS:
        return SPLITS[items[0]]
    pairs = set()
    for item in items:
        color, _, hand = item.partition(":")
        if color not in COLORS or hand not in HANDS:
            raise UserError(
                f"--compositions {item!r}: expected COLOR:HAND with COLOR in "
                f"{', '.join(COLORS)} and HAND in {', '.join(HANDS)}, or one of "
                f"{', '.join(SPLITS)}"
            )
        pairs.add((color, hand))
    return frozenset(pairs)


@dataclass(frozen=True)
class ReachConfig(G1Config):
    episode_s: float = 4.0
    num_balls: tuple[int, int] = (2, 4)
    ball_radius: float = 0.04
    workspace_low: tuple[float, float] = (0.18, -0.14)
    workspace_high: tuple[float, float] = (0.32, 0.14)
    """Where ball centres lie on the table (x forward, y left, metres from the pelvis axis)."""
    table_top: float = 0.90
    min_separation: float = 0.1
    success_radius: float = 0.05
    hold_s: float = 0.2
    """An episode ends this long after the success test first holds, and succeeds if it still
    holds then: the hand must arrive and stay, and the expert's demonstrations go on to the
    ball's centre instead of stopping at the edge of the 5 cm ball (which taught a policy to
    stop right at the threshold)."""
    task_weights: tuple[float, float, float] = (0.7, 0.15, 0.15)
    """Probabilities of touch, point and raise instructions."""
    image_size: int = 64
    camera_pitch_deg: float = 65.0
    camera_fovy_deg: float = 60.0

    def __post_init__(self) -> None:
        super().__post_init__()
        lo, hi = self.num_balls
        if not 1 <= lo <= hi <= len(COLORS):
            raise UserError(
                f"num_balls must be (low, high) with 1 <= low <= high <= {len(COLORS)}, "
                f"got {tuple(self.num_balls)}"
            )
        for name in ("ball_radius", "success_radius", "image_size", "camera_fovy_deg"):
            check_positive(name, getattr(self, name))
        check_positive("hold_s", self.hold_s, allow_zero=True)
        check_positive("min_separation", self.min_separation, allow_zero=True)
        for axis in range(2):
            check_range(
                f"workspace_low/high[{axis}]",
                (self.workspace_low[axis], self.workspace_high[axis]),
                -math.inf,
            )
        w = self.task_weights
        if not all(math.isfinite(x) and x >= 0 for x in w) or sum(w) <= 0:
            raise UserError(f"task_weights must be >= 0 with a positive sum, got {tuple(w)}")

    @property
    def hold_steps(self) -> int:
        return int(round(self.hold_s / self.ctrl_dt))


class G1Reach(G1Env):
    name = "g1-reach"
    config_type = ReachConfig
    cfg: ReachConfig
    action_limit = 3.0

    def __init__(
        self,
        num_envs: int = 1,
        seed: int = 0,
        config: ReachConfig | None = None,
        nthread: int | None = None,
        templates: dict[str, tuple[str, ...]] | None = None,
        compositions: set[tuple[str, str]] | None = None,
    ):
        """``templates`` replace the instruction templates (for paraphrase tests);
        ``compositions`` restricts (color, hand) pairs of touch/point instructions."""
        self.templates = templates or TEMPLATES
        self.compositions = compositions
        super().__init__(num_envs, seed, config, nthread)

    # -- layout -------------------------------------------------------------------------------
    def _edit_scene(self, spec: mujoco.MjSpec) -> None:
        cfg = self.cfg
        world = spec.worldbody
        for name, rgba in COLORS.items():
            body = world.add_body(name=f"ball_{name}", mocap=True, pos=[0, 0, -5])
            body.add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[cfg.ball_radius, 0, 0],
                rgba=rgba,
                contype=0,
                conaffinity=0,
                group=1,
            )
        for side in HANDS:  # what the camera sees of the hands
            hand = spec.body(f"{side}_wrist_yaw_link")
            palm = spec.site(f"{side}_palm")
            hand.add_geom(
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.035, 0, 0],
                pos=palm.pos,
                rgba=[0.1, 0.1, 0.1, 1],
                contype=0,
                conaffinity=0,
                group=1,
            )
            spec.add_sensor(
                name=f"{side}_palm_pos",
                type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                objtype=mujoco.mjtObj.mjOBJ_SITE,
                objname=f"{side}_palm",
            )
        world.add_geom(  # the table top (visual only: the arms pass through it)
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.16, 0.32, 0.01],
            pos=[0.26, 0.0, cfg.table_top - 0.01],
            rgba=[0.45, 0.38, 0.3, 1],
            contype=0,
            conaffinity=0,
            group=1,
        )
        phi = np.deg2rad(cfg.camera_pitch_deg)
        spec.body("torso_link").add_camera(
            name="head",
            pos=[0.08, 0.0, 0.42],
            xyaxes=[0, -1, 0, np.sin(phi), 0, np.cos(phi)],
            fovy=cfg.camera_fovy_deg,
        )
        # Pelvis welded in place: the legs cannot stand by PD alone (see the docstring).
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD, name1="pelvis", objtype=mujoco.mjtObj.mjOBJ_BODY
        )

    def _actuated(self) -> np.ndarray:
        return np.array([self.robot.joint_names.index(j) for j in LEFT_ARM + RIGHT_ARM])

    def _setup(self) -> None:
        m, n = self.robot.model, self.num_envs
        self.arm_idx = {
            "left": self.act_idx[: len(LEFT_ARM)],
            "right": self.act_idx[len(LEFT_ARM) :],
        }
        self.palm_adr = {h: self.robot.sensor_adr[f"{h}_palm_pos"] for h in HANDS}
        self.ball_mocap = np.array([m.body_mocapid[m.body(f"ball_{c}").id] for c in COLORS])
        self.shoulder = {"left": np.array([0.0, 0.1, 1.077]), "right": np.array([0.0, -0.1, 1.077])}
        self.reached = np.full(n, -1, dtype=np.int64)
        """The step at which each env's success test first held (-1: not yet)."""
        self.ball_pos = np.zeros((n, len(COLORS), 3))
        self.ball_active = np.zeros((n, len(COLORS)), dtype=bool)
        self.kind = np.array(["touch"] * n, dtype=object)
        self.color = np.array(["red"] * n, dtype=object)
        self.hand = np.array(["left"] * n, dtype=object)
        self.instructions = [""] * n

    def _obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {"policy": (14 + 14 + 6,), "privileged": (len(COLORS) * 4 + 3,)}

    def _spec_extras(self) -> dict[str, Any]:
        return {"image_shape": (self.cfg.image_size, self.cfg.image_size, 3)}

    # -- episodes -----------------------------------------------------------------------------
    def _reset_task(self, idx: np.ndarray) -> None:
        cfg = self.cfg
        self.reached[idx] = -1
        colors = list(COLORS)
        lo, hi = np.array(cfg.workspace_low), np.array(cfg.workspace_high)
        for i in idx:
            # The instruction first: which kind, hand and colour; then the scene around it.
            kind = self.rng.choice(list(self.templates), p=self._kind_probs())
            if self.compositions is not None and kind != "raise":
                pairs = sorted(self.compositions)
                color, hand = pairs[self.rng.integers(len(pairs))]
            else:
                color = colors[self.rng.integers(len(colors))]
                hand = HANDS[self.rng.integers(2)]
            k = self.rng.integers(cfg.num_balls[0], cfg.num_balls[1] + 1)
            others = [c for c in range(len(colors)) if colors[c] != color]
            active = [colors.index(color), *self.rng.choice(others, size=k - 1, replace=False)]
            self.ball_active[i] = False
            self.ball_active[i, active] = True
            placed: list[np.ndarray] = []
            for b in range(len(colors)):
                if not self.ball_active[i, b]:
                    self.ball_pos[i, b] = (0.0, 0.0, -5.0)
                    continue
                for _ in range(100):
                    p = np.append(self.rng.uniform(lo, hi), cfg.table_top + cfg.ball_radius)
                    if all(np.linalg.norm(p - q) > cfg.min_separation for q in placed):
                        break
                placed.append(p)
                self.ball_pos[i, b] = p
            template = self.templates[kind][self.rng.integers(len(self.templates[kind]))]
            self.kind[i], self.color[i], self.hand[i] = kind, color, hand
            self.instructions[i] = template.format(color=color, hand=hand)

    def _kind_probs(self) -> np.ndarray:
        kinds = list(self.templates)
        w = np.array(
            [
                dict(zip(("touch", "point", "raise"), self.cfg.task_weights, strict=True))[k]
                for k in kinds
            ]
        )
        return w / w.sum()

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        at_goal = self.success()
        first = at_goal & (self.reached < 0)
        self.reached[first] = self.elapsed[first]
        # Done once the hold time has passed since the goal was first reached (not a failure;
        # ``success`` says which); out of time otherwise.
        terminated = (self.reached >= 0) & (self.elapsed - self.reached >= self.cfg.hold_steps)
        dist = self._target_distance()
        info: dict[str, Any] = {
            "success": terminated & at_goal,
            "metrics": {"target_distance_m": dist},
            "instructions": list(self.instructions),
        }
        return -dist + 1.0 * at_goal, terminated, info

    # -- geometry -----------------------------------------------------------------------------
    def palms(self) -> dict[str, np.ndarray]:
        sd = self.sim.sensordata
        return {h: sd[:, a] for h, a in self.palm_adr.items()}

    def target_point(self) -> np.ndarray:
        """[N, 3] where the named palm should go for each env's instruction."""
        colors = list(COLORS)
        out = np.zeros((self.num_envs, 3))
        for i in range(self.num_envs):
            sh = self.shoulder[self.hand[i]]
            if self.kind[i] == "raise":
                out[i] = sh + np.array([0.05, 0.0, 0.35])
                continue
            ball = self.ball_pos[i, colors.index(self.color[i])]
            if self.kind[i] == "touch":
                out[i] = ball
            else:  # point: out along the shoulder -> ball line, short of the ball
                d = ball - sh
                out[i] = sh + d / np.linalg.norm(d) * np.clip(np.linalg.norm(d) - 0.07, 0.21, 0.38)
        return out

    def _target_distance(self) -> np.ndarray:
        palms = self.palms()
        palm = np.stack([palms[h][i] for i, h in enumerate(self.hand)])
        return np.linalg.norm(palm - self.target_point(), axis=1)

    def success(self) -> np.ndarray:
        palms = self.palms()
        colors = list(COLORS)
        ok = np.zeros(self.num_envs, dtype=bool)
        for i in range(self.num_envs):
            palm, sh = palms[self.hand[i]][i], self.shoulder[self.hand[i]]
            if self.kind[i] == "raise":
                ok[i] = palm[2] > sh[2] + 0.25
                continue
            ball = self.ball_pos[i, colors.index(self.color[i])]
            if self.kind[i] == "touch":
                ok[i] = np.linalg.norm(palm - ball) < self.cfg.success_radius
            else:
                a, b = palm - sh, ball - sh
                cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-9)
                ok[i] = cos > np.cos(np.deg2rad(15.0)) and np.linalg.norm(a) > 0.2
        return ok

    def _obs(self) -> Obs:
        r = self.robot
        q = self.sim.qpos[:, r.qpos_adr[self.act_idx]] - r.default_joints[self.act_idx]
        qd = self.sim.qvel[:, r.qvel_adr[self.act_idx]] * 0.1
        palms = self.palms()
        pelvis = np.array([0.0, 0.0, r.default_qpos[2]])
        policy = np.concatenate([q, qd, palms["left"] - pelvis, palms["right"] - pelvis], 1)
        target = np.zeros((self.num_envs, 3))
        target[:, 0] = [("touch", "point", "raise").index(k) for k in self.kind]
        target[:, 1] = [list(COLORS).index(c) for c in self.color]
        target[:, 2] = [HANDS.index(h) for h in self.hand]
        privileged = np.concatenate(
            [self.ball_pos.reshape(self.num_envs, -1), self.ball_active.astype(float), target], 1
        )
        return {"policy": policy.astype(np.float32), "privileged": privileged.astype(np.float32)}

    # -- camera -------------------------------------------------------------------------------
    def _place_objects(self, data: mujoco.MjData, index: int) -> None:
        data.mocap_pos[self.ball_mocap] = self.ball_pos[index]

    def camera_images(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Head-camera RGB images [len(idx), S, S, 3] uint8 (MUJOCO_GL=egl without a display)."""
        m, s = self.robot.model, self.cfg.image_size
        view = self._view(s, s, "head")
        idx = np.arange(self.num_envs) if idx is None else np.asarray(idx)
        out = np.zeros((len(idx), s, s, 3), dtype=np.uint8)
        for j, i in enumerate(idx):
            d = self._pose(view, i)
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            out[j] = self._draw(view, "head", _HEAD_VIEW)
        return out

    def render(self, index: int = 0) -> np.ndarray:
        return self.camera_images(np.array([index]))[0]

    def render_scene(self, index: int = 0, size: int = 240) -> np.ndarray:
        """A view from in front of the robot, full meshes, for videos (slow in software:
        a few tens of frames/s)."""
        view = self._view(size, size)
        camera = mujoco.MjvCamera()
        camera.lookat[:] = (0.15, 0.0, 0.95)
        camera.distance, camera.azimuth, camera.elevation = 1.7, 150.0, -20.0
        mujoco.mj_forward(self.robot.model, self._pose(view, index))
        return self._draw(view, camera, reflections=True)


class ReachExpert:
    """Scripted expert for ``g1-reach``: damped least-squares inverse kinematics on the named
    arm's 7-joint chain (MuJoCo site Jacobians at the measured configuration). The error is
    measured at the real palm and integrated into the commanded joint targets, which removes
    the sag that gravity leaves under a pure PD loop; the step is capped, so trajectories are
    smooth. The other arm returns to its default pose."""

    def __init__(self, env: G1Reach, max_step_m: float = 0.02, damping: float = 0.05):
        self.env, self.max_step, self.damping = env, max_step_m, damping
        m = env.robot.model
        self.data = mujoco.MjData(m)
        self.cmd = np.zeros((env.num_envs, 14))
        self.site = {h: m.site(f"{h}_palm").id for h in HANDS}
        r = env.robot
        self.dofs = {h: r.qvel_adr[env.arm_idx[h]] for h in HANDS}
        self.cols = {"left": slice(0, 7), "right": slice(7, 14)}
        self.low = r.joint_low[env.act_idx] - r.default_joints[env.act_idx]
        self.high = r.joint_high[env.act_idx] - r.default_joints[env.act_idx]

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        env, m, d = self.env, self.env.robot.model, self.data
        self.cmd[env.elapsed == 0] = 0.0  # a new episode starts from the default pose
        targets = env.target_point()
        jac = np.zeros((3, m.nv))
        for i in range(env.num_envs):
            hand = env.hand[i]
            other = "right" if hand == "left" else "left"
            d.qpos[:] = env.sim.qpos[i]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            err = targets[i] - d.site_xpos[self.site[hand]]
            norm = np.linalg.norm(err)
            if norm > self.max_step:
                err *= self.max_step / norm
            mujoco.mj_jacSite(m, d, jac, None, self.site[hand])
            j = jac[:, self.dofs[hand]]
            dq = j.T @ np.linalg.solve(j @ j.T + self.damping**2 * np.eye(3), err)
            self.cmd[i, self.cols[hand]] += dq
            self.cmd[i, self.cols[other]] *= 0.9
        self.cmd = np.clip(self.cmd, self.low, self.high)
        return self.cmd.copy()
