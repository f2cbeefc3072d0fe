"""``g1-reach``: language-conditioned reaching with the G1's arms.

2-4 coloured balls lie at random reachable positions on a table in front of the robot; an
instruction from templates names a hand and a ball ("touch the red ball with your left hand",
"point at the blue ball with your right hand", "raise your right arm"). Success: the named palm
within ``success_radius`` of the named ball (touch), within 15 degrees of the ball's direction
from the shoulder and at least 0.2 m out (point), or 0.25 m above the shoulder (raise);
a step is done once that has held for ``hold_s`` without a break (a hand that leaves starts
the count again), and an episode ends when its last step is done or after ``episode_s``.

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
import re
from dataclasses import dataclass
from typing import Any, Literal

import mujoco
import numpy as np

from physiflow.envs.base import Obs
from physiflow.envs.g1.base import G1Config, G1Env
from physiflow.envs.g1.robot import LEFT_ARM, RIGHT_ARM, ik_step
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
MAX_STEPS = 3
CONNECTORS = {
    2: ("{0}, then {1}", "first {0}, then {1}", "{0} and then {1}"),
    3: ("{0}, then {1}, then {2}", "first {0}, then {1}, and finally {2}"),
}
"""How the steps of a multi-step instruction are joined (the parts are step instructions)."""
UNKNOWN_ACTIONS = (
    "kick the {color} ball",
    "throw the {color} ball",
    "pick up the {color} ball with your {hand} hand",
    "juggle the {color} ball",
    "paint the {color} ball with your {hand} hand",
)
"""Actions the robot has no skill for: an instruction with one of them is refused."""
SHOULDER = {"left": np.array([0.0, 0.1, 1.077]), "right": np.array([0.0, -0.1, 1.077])}
"""Where the shoulders are with the pelvis in its home pose (the welded g1-reach)."""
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
class ReachScene:
    """The table-top scene and its instructions: what ``g1-reach`` and ``g1-reach-standing``
    share. A config class puts this after its robot-side config (``G1Config`` or
    ``BalanceConfig``) and calls ``check_scene`` from its ``__post_init__``."""

    num_balls: tuple[int, int] = (2, 4)
    ball_radius: float = 0.04
    workspace_low: tuple[float, float] = (0.18, -0.14)
    workspace_high: tuple[float, float] = (0.32, 0.14)
    """Where ball centres lie on the table (x forward, y left, metres from the pelvis axis)."""
    table_distance: float = 0.0
    """How much farther forward the table and its workspace are, metres: 0 puts every ball
    within arm's length of the standing robot; 0.3 or more (``g1-reach-wholebody``'s scenes)
    puts them beyond it (the palms reach up to 0.46 m in front), so a touch needs a walk."""
    table_top: float = 0.90
    min_separation: float = 0.1
    success_radius: float = 0.05
    hold_s: float = 0.2
    """A step is done once its success test has held this long without a break: the hand must
    arrive and stay, and a hand that leaves starts the count again when it is back. (A first
    rule failed the episode as soon as a hand that had arrived left: on the free-standing G1,
    24 of the scripted expert's 27 failures in 100 two-step episodes were palms that grazed
    the 5 cm sphere on their way to the centre.) The expert's demonstrations go on to the
    ball's centre instead of stopping at the sphere's edge (which taught a policy to stop
    right at the threshold)."""
    task_weights: tuple[float, float, float] = (0.7, 0.15, 0.15)
    """Probabilities of touch, point and raise instructions (per step)."""
    num_steps: tuple[int, int] = (1, 1)
    """(low, high) steps per instruction, at most 3: "touch the red ball with your left hand,
    then raise your right arm"."""
    impossible_prob: float = 0.0
    """Fraction of episodes whose instruction cannot be carried out: it names a colour that is
    not on the table, or an action the robot has no skill for. The right answer is a refusal
    and arms that stay where they are."""
    refuse_s: float = 1.0
    """An impossible episode ends after this long; a success if both palms stayed within
    0.1 m of where they started."""
    image_size: int = 64
    camera_pitch_deg: float = 65.0
    camera_fovy_deg: float = 60.0
    palm_frame: Literal["pelvis_home", "head"] = "pelvis_home"
    """Where ``arm_state`` gives the palms: relative to the pelvis's home position in the
    world (``pelvis_home``), or in the head camera's frame (``head``), the frame the image is
    in. On the free-standing robot the camera moves with the body (the pelvis by 3-5 cm and up
    to 18 cm, the torso tilting up to 2.5 degrees while the arms reach), so world-frame palms
    and a camera image disagree by about the reach's tolerance; in the camera's frame they
    agree whatever the posture."""

    def check_scene(self) -> None:
        lo, hi = self.num_balls
        if not 1 <= lo <= hi <= len(COLORS):
            raise UserError(
                f"num_balls must be (low, high) with 1 <= low <= high <= {len(COLORS)}, "
                f"got {tuple(self.num_balls)}"
            )
        lo, hi = self.num_steps
        if not 1 <= lo <= hi <= MAX_STEPS:
            raise UserError(
                f"num_steps must be (low, high) with 1 <= low <= high <= {MAX_STEPS}, "
                f"got {tuple(self.num_steps)}"
            )
        for name in ("ball_radius", "success_radius", "image_size", "camera_fovy_deg"):
            check_positive(name, getattr(self, name))
        for name in ("hold_s", "min_separation", "refuse_s", "table_distance"):
            check_positive(name, getattr(self, name), allow_zero=True)
        if not 0.0 <= self.impossible_prob <= 1.0:
            raise UserError(f"impossible_prob must be in [0, 1], got {self.impossible_prob}")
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
        return int(round(self.hold_s / self.ctrl_dt))  # type: ignore[attr-defined]


@dataclass(frozen=True)
class ReachConfig(G1Config, ReachScene):
    episode_s: float = 4.0

    def __post_init__(self) -> None:
        G1Config.__post_init__(self)
        self.check_scene()


Step = tuple[str, str, str]
"""(kind, colour, hand) of one step of an instruction."""


class ReachTask:
    """The scene, instructions and success tests of the reach tasks, mixed into a ``G1Env``
    (``G1Reach``: arms moved by the policy, pelvis welded; ``G1ReachStanding``: arms given
    their targets from above, legs kept under them by System 0).

    Per env: ``steps`` (the instruction's (kind, colour, hand) steps), ``active`` (the step
    being carried out), ``kind`` / ``color`` / ``hand`` (the active step's), ``possible``
    (False for an impossible instruction) and ``instructions`` (the text)."""

    cfg: Any
    templates: dict[str, tuple[str, ...]]
    connectors: dict[int, tuple[str, ...]]
    compositions: set[tuple[str, str]] | None

    def _init_task(self, templates, compositions, connectors) -> None:
        self.templates = templates or TEMPLATES
        self.compositions = compositions
        self.connectors = connectors or CONNECTORS

    # -- layout -------------------------------------------------------------------------------
    def _add_scene(self, spec: mujoco.MjSpec) -> None:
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
            spec.add_sensor(  # the same point in the head camera's frame
                name=f"{side}_palm_in_head",
                type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                objtype=mujoco.mjtObj.mjOBJ_SITE,
                objname=f"{side}_palm",
                reftype=mujoco.mjtObj.mjOBJ_CAMERA,
                refname="head",
            )
            spec.add_sensor(
                name=f"{side}_shoulder_pos",
                type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
                objtype=mujoco.mjtObj.mjOBJ_BODY,
                objname=f"{side}_shoulder_pitch_link",
            )
        world.add_geom(  # the table top (visual only: the arms pass through it)
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.16, 0.32, 0.01],
            pos=[0.26 + cfg.table_distance, 0.0, cfg.table_top - 0.01],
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

    def _setup_task(self) -> None:
        r, m, n = self.robot, self.robot.model, self.num_envs
        arms = np.array([r.joint_names.index(j) for j in LEFT_ARM + RIGHT_ARM])
        self.arm_act = arms
        self.arm_idx = {"left": arms[: len(LEFT_ARM)], "right": arms[len(LEFT_ARM) :]}
        self.palm_adr = {h: r.sensor_adr[f"{h}_palm_pos"] for h in HANDS}
        self.palm_head_adr = {h: r.sensor_adr[f"{h}_palm_in_head"] for h in HANDS}
        self.shoulder_adr = {h: r.sensor_adr[f"{h}_shoulder_pos"] for h in HANDS}
        self.ball_mocap = np.array([m.body_mocapid[m.body(f"ball_{c}").id] for c in COLORS])
        self.reached = np.full(n, -1, dtype=np.int64)
        """The step at which each env's success test (of its active step) first held."""
        self.ball_pos = np.zeros((n, len(COLORS), 3))
        self.ball_active = np.zeros((n, len(COLORS)), dtype=bool)
        self.kind = np.array(["touch"] * n, dtype=object)
        self.color = np.array(["red"] * n, dtype=object)
        self.hand = np.array(["left"] * n, dtype=object)
        self.steps: list[list[Step]] = [[("touch", "red", "left")] for _ in range(n)]
        self.active = np.zeros(n, dtype=np.int64)
        self.possible = np.ones(n, dtype=bool)
        self.refusal = [""] * n
        """Why an impossible instruction is impossible ("" where it is not)."""
        self.start_palms = np.zeros((n, 2, 3))
        self.instructions = [""] * n

    # -- instructions -------------------------------------------------------------------------
    def _draw_step(self) -> Step:
        colors = list(COLORS)
        kind = self.rng.choice(list(self.templates), p=self._kind_probs())
        if self.compositions is not None and kind != "raise":
            pairs = sorted(self.compositions)
            color, hand = pairs[self.rng.integers(len(pairs))]
        else:
            color = colors[self.rng.integers(len(colors))]
            hand = HANDS[self.rng.integers(2)]
        return str(kind), color, hand

    def _reset_task(self, idx: np.ndarray) -> None:
        cfg = self.cfg
        self.reached[idx] = -1
        self.active[idx] = 0
        colors = list(COLORS)
        lo, hi = self.workspace()
        multi = cfg.num_steps != (1, 1)
        for i in idx:
            # The instruction first: its steps (kind, hand and colour); then the scene around it.
            steps = [self._draw_step()]
            if multi:
                for _ in range(self.rng.integers(cfg.num_steps[0], cfg.num_steps[1] + 1) - 1):
                    step = self._draw_step()
                    while _same_motion(step, steps[-1]):
                        step = self._draw_step()
                    steps.append(step)
            impossible = cfg.impossible_prob > 0 and self.rng.random() < cfg.impossible_prob
            absent, unknown, reason = None, None, ""
            if impossible:
                # Which step cannot be done, and why: an absent colour or an unknown action.
                j = int(self.rng.integers(len(steps)))
                kind, _, hand = steps[j]
                keep = {
                    c for s, (kd, c, _) in enumerate(steps) if s != j and (s == 0 or kd != "raise")
                }
                # The absent colour with the step's hand stays a composition this env may
                # name: a held-out pair seen only in impossible instructions would teach that
                # the pair itself is impossible (it did: 17 "red ... left hand" instructions,
                # all impossible, and System 2 refused held-out ones).
                choices = [
                    c
                    for c in colors
                    if c not in keep
                    and (self.compositions is None or (c, hand) in self.compositions)
                ]
                if choices and self.rng.random() < 0.5:
                    absent = choices[int(self.rng.integers(len(choices)))]
                    steps[j] = ("touch" if kind == "raise" else kind, absent, hand)
                    reason = f"there is no {absent} ball on the table"
                else:
                    verb = UNKNOWN_ACTIONS[int(self.rng.integers(len(UNKNOWN_ACTIONS)))]
                    unknown = (j, verb)
                    named = self.compositions
                    if named is not None and (steps[j][1], hand) not in named:
                        # (a raise step's colour is drawn freely; the verb would name it)
                        allowed = sorted(c for c, h in named if h == hand)
                        if allowed:
                            color = allowed[int(self.rng.integers(len(allowed)))]
                            steps[j] = (kind, color, hand)
                    reason = f"'{verb.split()[0]}' is not something this robot can do"
            # Every ball a step names is on the table (the first step's colour even for a
            # raise, as single-step scenes always had it), and others up to the drawn count.
            needed = list(
                dict.fromkeys(
                    colors.index(c)
                    for s, (kd, c, _) in enumerate(steps)
                    if (s == 0 or kd != "raise") and c != absent
                )
            )
            k = max(int(self.rng.integers(cfg.num_balls[0], cfg.num_balls[1] + 1)), len(needed))
            others = [c for c in range(len(colors)) if c not in needed and colors[c] != absent]
            k = min(k, len(needed) + len(others))
            active = [*needed, *self.rng.choice(others, size=k - len(needed), replace=False)]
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
            parts = []
            for s, (kind, color, hand) in enumerate(steps):
                if unknown is not None and unknown[0] == s:
                    parts.append(unknown[1].format(color=color, hand=hand))
                    continue
                template = self.templates[kind][self.rng.integers(len(self.templates[kind]))]
                parts.append(template.format(color=color, hand=hand))
            if len(parts) > 1:
                options = self.connectors[len(parts)]
                text = options[self.rng.integers(len(options))].format(*parts)
            else:
                text = parts[0]
            self.steps[i], self.possible[i], self.refusal[i] = steps, not impossible, reason
            self.instructions[i] = text
            self._set_active(i)

    def set_instruction(self, i: int, text: str) -> None:
        """Give env ``i`` (just reset) this instruction instead of the drawn one, and put the
        balls it names on the table (for demos and hand-written tests; the policies only ever
        read the text). Colours the scene does not have, and actions the robot has no skill
        for, make it impossible, as the judge sees it."""
        steps, reason = parse_instruction(text, self.templates, self.connectors)
        colors = list(COLORS)
        for kind, color, _ in steps:
            if kind != "raise" and color not in COLORS:
                reason = reason or f"there is no {color} ball on the table"
        needed = {c for kind, c, _ in steps if kind != "raise" and c in COLORS}
        for color in sorted(needed):
            b = colors.index(color)
            if self.ball_active[i, b]:
                continue
            placed = [self.ball_pos[i, j] for j in np.flatnonzero(self.ball_active[i])]
            lo, hi = self.workspace()
            for _ in range(100):
                p = np.append(self.rng.uniform(lo, hi), self.cfg.table_top + self.cfg.ball_radius)
                if all(np.linalg.norm(p - q) > self.cfg.min_separation for q in placed):
                    break
            self.ball_active[i, b], self.ball_pos[i, b] = True, p
        steps = [(k, c if c in COLORS else "red", h) for k, c, h in steps]
        self.steps[i], self.possible[i], self.refusal[i] = steps, not reason, reason
        self.instructions[i] = " ".join(text.strip().split())
        self.active[i], self.reached[i] = 0, -1
        self._set_active(i)

    def workspace(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) [2] of the ball centres' x and y on the table, world frame."""
        shift = np.array([self.cfg.table_distance, 0.0])
        return np.array(self.cfg.workspace_low) + shift, np.array(self.cfg.workspace_high) + shift

    def _set_active(self, i: int) -> None:
        self.kind[i], self.color[i], self.hand[i] = self.steps[i][self.active[i]]

    def _kind_probs(self) -> np.ndarray:
        kinds = list(self.templates)
        w = np.array(
            [
                dict(zip(("touch", "point", "raise"), self.cfg.task_weights, strict=True))[k]
                for k in kinds
            ]
        )
        return w / w.sum()

    def _progress(self) -> dict[str, np.ndarray]:
        """After a control step: test the active step, advance the envs whose step is done.
        Returns per env ``at_goal``, ``step_done`` (a step was completed now), ``finished``
        (the last one) and, for impossible instructions, ``refuse_over`` (time is up) and
        ``refused_ok`` (and the arms stayed put) -- all bool."""
        cfg = self.cfg
        at_goal = self.success() & self.possible
        first = at_goal & (self.reached < 0)
        self.reached[first] = self.elapsed[first]
        self.reached[~at_goal] = -1  # left: the hold starts again on the way back
        step_done = at_goal & (self.elapsed - self.reached >= cfg.hold_steps)
        n_steps = np.array([len(s) for s in self.steps])
        finished = step_done & (self.active + 1 >= n_steps)
        for i in np.flatnonzero(step_done & ~finished):
            self.active[i] += 1
            self.reached[i] = -1
            self._set_active(i)
        palms = self.palms()
        first_step = self.elapsed == 1
        self.start_palms[first_step] = np.stack([palms[h][first_step] for h in HANDS], 1)
        still = (
            np.stack(
                [
                    np.linalg.norm(palms[h] - self.start_palms[:, j], axis=1)
                    for j, h in enumerate(HANDS)
                ]
            ).max(0)
            < 0.1
        )
        over = ~self.possible & (self.elapsed >= int(round(cfg.refuse_s / cfg.ctrl_dt)))
        return {
            "at_goal": at_goal,
            "step_done": step_done,
            "finished": finished,
            "refuse_over": over,
            "refused_ok": over & still,
        }

    # -- geometry -----------------------------------------------------------------------------
    def palms(self) -> dict[str, np.ndarray]:
        sd = self.sim.sensordata
        return {h: sd[:, a] for h, a in self.palm_adr.items()}

    def shoulders(self) -> dict[str, np.ndarray]:
        """[N, 3] per side: where each shoulder is (fixed for a welded pelvis)."""
        sd = self.sim.sensordata
        return {h: sd[:, a] for h, a in self.shoulder_adr.items()}

    def target_point(self) -> np.ndarray:
        """[N, 3] where the named palm should go for each env's active step."""
        out = np.zeros((self.num_envs, 3))
        shoulders = self.shoulders()
        for i in range(self.num_envs):
            step = (self.kind[i], self.color[i], self.hand[i])
            out[i] = self.step_target(i, step, shoulders[self.hand[i]][i])
        return out

    def step_target(self, i: int, step: Step, shoulder: np.ndarray | None = None) -> np.ndarray:
        """[3] where ``step``'s palm should go in env ``i``."""
        kind, color, hand = step
        sh = self.shoulders()[hand][i] if shoulder is None else shoulder
        if kind == "raise":
            return sh + np.array([0.05, 0.0, 0.35])
        ball = self.ball_pos[i, list(COLORS).index(color)]
        if kind == "touch":
            return ball
        # point: out along the shoulder -> ball line, short of the ball
        d = ball - sh
        return sh + d / np.linalg.norm(d) * np.clip(np.linalg.norm(d) - 0.07, 0.21, 0.38)

    def target_distance(self) -> np.ndarray:
        """[N] metres from each env's named palm to its active step's target point."""
        palms = self.palms()
        palm = np.stack([palms[h][i] for i, h in enumerate(self.hand)])
        return np.linalg.norm(palm - self.target_point(), axis=1)

    def success(self) -> np.ndarray:
        """Whether each env's active step's test holds now."""
        palms, shoulders = self.palms(), self.shoulders()
        colors = list(COLORS)
        ok = np.zeros(self.num_envs, dtype=bool)
        for i in range(self.num_envs):
            palm, sh = palms[self.hand[i]][i], shoulders[self.hand[i]][i]
            if self.kind[i] == "raise":
                ok[i] = palm[2] > sh[2] + 0.25
                continue
            if not self.ball_active[i, colors.index(self.color[i])]:
                continue
            ball = self.ball_pos[i, colors.index(self.color[i])]
            if self.kind[i] == "touch":
                ok[i] = np.linalg.norm(palm - ball) < self.cfg.success_radius
            else:
                a, b = palm - sh, ball - sh
                cos = a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-9)
                ok[i] = cos > np.cos(np.deg2rad(15.0)) and np.linalg.norm(a) > 0.2
        return ok

    def arm_state(self) -> np.ndarray:
        """[N, 34] what a VLA reads of the robot: arm joint offsets from the default pose,
        their velocities (x0.1) and both palms, relative to the home pelvis position or in
        the head camera's frame (``palm_frame``)."""
        r = self.robot
        adr = self.arm_act
        q = self.sim.qpos[:, r.qpos_adr[adr]] - r.default_joints[adr]
        qd = self.sim.qvel[:, r.qvel_adr[adr]] * 0.1
        if self.cfg.palm_frame == "head":
            sd = self.sim.sensordata
            left, right = (sd[:, self.palm_head_adr[h]] for h in HANDS)
        else:
            palms = self.palms()
            pelvis = np.array([0.0, 0.0, r.default_qpos[2]])
            left, right = palms["left"] - pelvis, palms["right"] - pelvis
        return np.concatenate([q, qd, left, right], 1)

    def task_labels(self) -> np.ndarray:
        """[N, 3] the active step's (kind, colour, hand) as indices: privileged information."""
        target = np.zeros((self.num_envs, 3))
        target[:, 0] = [("touch", "point", "raise").index(k) for k in self.kind]
        target[:, 1] = [list(COLORS).index(c) for c in self.color]
        target[:, 2] = [HANDS.index(h) for h in self.hand]
        return target

    # -- camera -------------------------------------------------------------------------------
    def _place_objects(self, data: mujoco.MjData, index: int) -> None:
        data.mocap_pos[self.ball_mocap] = self.ball_pos[index]

    def camera_images(self, idx: np.ndarray | None = None) -> np.ndarray:
        """Head-camera RGB images [len(idx), S, S, 3] uint8 (MUJOCO_GL=egl without a display)."""
        s = self.cfg.image_size
        view = self._view(s, s, "head")
        m = view.model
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
        mujoco.mj_forward(view.model, self._pose(view, index))
        return self._draw(view, camera, reflections=True)


def _pattern(template: str) -> re.Pattern:
    text = re.escape(template).replace(r"\{color\}", r"(?P<color>\w+)")
    return re.compile("^" + text.replace(r"\{hand\}", r"(?P<hand>\w+)") + "$")


def parse_instruction(
    text: str,
    templates: dict[str, tuple[str, ...]] = TEMPLATES,
    connectors: dict[int, tuple[str, ...]] = CONNECTORS,
) -> tuple[list[Step], str]:
    """The judge's reading of an instruction written in the scene's templates: its steps and,
    if it cannot be carried out in any scene, why (else ""). Used to set up and score given
    instructions (``set_instruction``); no policy reads it."""
    text = " ".join(text.strip().lower().split())
    splits = [[text]]
    for n in sorted(connectors, reverse=True):
        for joiner in connectors[n]:
            pattern = re.escape(joiner)
            for j in range(n):
                pattern = pattern.replace(re.escape("{" + str(j) + "}"), "(.+?)")
            m = re.match("^" + pattern + "$", text)
            if m:
                splits.insert(0, list(m.groups()))
    best: tuple[list[Step], str] | None = None
    for parts in splits:
        steps, reason = [], ""
        for part in parts:
            step = None
            for kind, options in templates.items():
                for template in options:
                    m = _pattern(template).match(part)
                    if m:
                        d = m.groupdict()
                        step = (kind, d.get("color", "red"), d.get("hand", ""))
                        break
                if step:
                    break
            if step is None or step[2] not in HANDS:
                reason = reason or f"{part!r} is not something this robot can do"
                step = ("touch", "red", "left")
            steps.append(step)
        if not reason:
            return steps, ""
        best = best or (steps, reason)
    return best


def _same_motion(a: Step, b: Step) -> bool:
    """Two steps in a row that ask for the same motion (a step that is already done)."""
    return a[0] == b[0] and a[2] == b[2] and (a[0] == "raise" or a[1] == b[1])


class G1Reach(ReachTask, G1Env):
    """The policy moves the arms; the pelvis is welded in place."""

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
        connectors: dict[int, tuple[str, ...]] | None = None,
    ):
        """``templates`` replace the instruction templates (for paraphrase tests), and
        ``connectors`` the ones that join steps; ``compositions`` restricts (color, hand) pairs
        of touch/point instructions."""
        self._init_task(templates, compositions, connectors)
        super().__init__(num_envs, seed, config, nthread)

    def _edit_scene(self, spec: mujoco.MjSpec) -> None:
        self._add_scene(spec)
        # Pelvis welded in place: the legs cannot stand by PD alone (see the docstring).
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD, name1="pelvis", objtype=mujoco.mjtObj.mjOBJ_BODY
        )

    def _actuated(self) -> np.ndarray:
        return np.array([self.robot.joint_names.index(j) for j in LEFT_ARM + RIGHT_ARM])

    def _setup(self) -> None:
        self._setup_task()
        self.arm_idx = {
            "left": self.act_idx[: len(LEFT_ARM)],
            "right": self.act_idx[len(LEFT_ARM) :],
        }

    def shoulders(self) -> dict[str, np.ndarray]:
        # The welded pelvis keeps them where the home pose has them.
        return {h: np.tile(SHOULDER[h], (self.num_envs, 1)) for h in HANDS}

    def _obs_shapes(self) -> dict[str, tuple[int, ...]]:
        return {"policy": (14 + 14 + 6,), "privileged": (len(COLORS) * 4 + 3,)}

    def _spec_extras(self) -> dict[str, Any]:
        return {"image_shape": (self.cfg.image_size, self.cfg.image_size, 3)}

    def _outcome(self) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        p = self._progress()
        # Done once the last step has held for its hold time (a success) or when an impossible
        # instruction's time is up; out of time otherwise.
        terminated = p["finished"] | p["refuse_over"]
        dist = self.target_distance()
        info: dict[str, Any] = {
            "success": p["finished"] | p["refused_ok"],
            "step_done": p["step_done"],
            "metrics": {"target_distance_m": dist},
            "instructions": list(self.instructions),
        }
        return -dist + 1.0 * p["at_goal"], terminated, info

    def _obs(self) -> Obs:
        privileged = np.concatenate(
            [
                self.ball_pos.reshape(self.num_envs, -1),
                self.ball_active.astype(float),
                self.task_labels(),
            ],
            1,
        )
        return {
            "policy": self.arm_state().astype(np.float32),
            "privileged": privileged.astype(np.float32),
        }


class ReachExpert:
    """Scripted expert for the reach tasks: damped least-squares inverse kinematics on the
    named arm's 7-joint chain (MuJoCo site Jacobians at the measured configuration). The error
    is measured at the real palm and integrated into the commanded joint targets, which
    removes the sag that gravity leaves under a pure PD loop; the step is capped, so
    trajectories are smooth. The other arm returns to its default pose. Its output is the 14
    arm targets (offsets from the default pose)."""

    def __init__(
        self,
        env: ReachTask,
        max_step_m: float = 0.02,
        damping: float = 0.05,
        rest_gain: float = 0.0,
    ):
        """``rest_gain``: the share of the way back to the default arm pose taken each step in
        the null space of the palm's Jacobian (``ik_step``'s ``rest``)."""
        self.env, self.max_step, self.damping, self.rest_gain = env, max_step_m, damping, rest_gain
        m = env.robot.model
        self.data = mujoco.MjData(m)
        self.cmd = np.zeros((env.num_envs, 14))
        self.site = {h: m.site(f"{h}_palm").id for h in HANDS}
        r = env.robot
        self.dofs = {h: r.qvel_adr[env.arm_idx[h]] for h in HANDS}
        self.qadr = r.qpos_adr[env.arm_act]
        self.cols = {"left": slice(0, 7), "right": slice(7, 14)}
        self.low = r.joint_low[env.arm_act] - r.default_joints[env.arm_act]
        self.high = r.joint_high[env.arm_act] - r.default_joints[env.arm_act]
        self.default = r.default_joints[env.arm_act]
        self.kp = m.actuator_gainprm[env.arm_act, 0]
        self.bias = np.zeros((env.num_envs, 3))
        self.key: list = [None] * env.num_envs

    def _rest(self, arm: np.ndarray) -> np.ndarray | None:
        """The null-space step towards the default pose for an arm at offsets ``arm`` [7]."""
        return None if self.rest_gain == 0.0 else -self.rest_gain * arm

    def _error(self, target: np.ndarray, hand: str) -> np.ndarray:
        err = target - self.data.site_xpos[self.site[hand]]
        norm = np.linalg.norm(err)
        return err * (self.max_step / norm) if norm > self.max_step else err

    def _pose(self, qpos: np.ndarray, arms: np.ndarray | None = None) -> None:
        d = self.data
        d.qpos[:] = qpos
        if arms is not None:
            d.qpos[self.qadr] = self.default + arms
        mujoco.mj_kinematics(self.env.robot.model, d)
        mujoco.mj_comPos(self.env.robot.model, d)

    def __call__(self, obs: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """The next arm targets [N, 14] of every env."""
        self.step(np.arange(self.env.num_envs))
        return self.cmd.copy()

    def step(self, idx: np.ndarray) -> None:
        """Advance the commanded targets ``cmd`` of envs ``idx`` by one step."""
        env, m = self.env, self.env.robot.model
        idx = np.asarray(idx)
        self.cmd[idx[env.elapsed[idx] == 0]] = 0.0  # a new episode starts from the default pose
        targets = env.target_point()
        jac = np.zeros((3, m.nv))
        for i in idx:
            if not env.possible[i]:  # nothing to do: the arms stay where they are
                continue
            hand = env.hand[i]
            other = "right" if hand == "left" else "left"
            self._pose(env.sim.qpos[i])
            dq = ik_step(
                m,
                self.data,
                jac,
                self.site[hand],
                self.dofs[hand],
                self._error(targets[i], hand),
                self.damping,
                self._rest(self.cmd[i, self.cols[hand]]),
            )
            self.cmd[i, self.cols[hand]] += dq
            self.cmd[i, self.cols[other]] *= 0.9
            self.cmd[i] = np.clip(self.cmd[i], self.low, self.high)

    def plan(
        self, i: int, start: np.ndarray, horizon: int, step: Step | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """The scripted System 1: a chunk for env ``i``, from the arm pose ``start`` [14]
        (offsets from the default) it should have now. Returns the poses [horizon, 14] the arms
        should take and the PD targets [horizon, 14] that take them there.

        The poses are ``__call__``'s steps integrated on the kinematic model (the real palm is
        not measured inside a chunk). Under a PD loop an arm settles short of its target by
        its gravity torque over the stiffness; each target adds that offset back (gravity
        feed-forward, computed at the pose), which leaves no sag to correct and no lag to
        mistake for sag. An impossible instruction's chunk holds the arms still. ``step``:
        plan for this step of the instruction rather than the env's active one."""
        env, m, d = self.env, self.env.robot.model, self.data
        poses = np.repeat(np.asarray(start, dtype=np.float64)[None], horizon, axis=0)
        if env.possible[i]:
            step = step or (env.kind[i], env.color[i], env.hand[i])
            hand = step[2]
            other = "right" if hand == "left" else "left"
            target = env.step_target(i, step)
            # What the model misses (masses, motor strength, the body's sway) shows as a
            # steady error at the real palm near the goal: integrated into the goal, replan by
            # replan, as the integral term of a PI loop.
            key = (step, env.instructions[i])
            if self.key[i] != key or env.elapsed[i] == 0:
                self.key[i], self.bias[i] = key, 0.0
            self._pose(env.sim.qpos[i])
            miss = target - d.site_xpos[self.site[hand]]
            if np.linalg.norm(miss) < 0.08:
                self.bias[i] += 0.5 * miss
                norm = np.linalg.norm(self.bias[i])
                if norm > 0.06:
                    self.bias[i] *= 0.06 / norm
            goal = target + self.bias[i]
            jac = np.zeros((3, m.nv))
            pose = poses[0].copy()
            # A scene whose ball is still out of reach (``g1-reach-wholebody``): walk first,
            # both arms easing home.
            reach = env.in_reach(i, step) if hasattr(env, "in_reach") else True
            for k in range(horizon if reach else 0):
                self._pose(env.sim.qpos[i], pose)
                # Full speed far away, an exponential approach near the goal (no overshoot).
                err = 0.3 * (goal - d.site_xpos[self.site[hand]])
                norm = np.linalg.norm(err)
                if norm > self.max_step:
                    err *= self.max_step / norm
                dq = ik_step(
                    m,
                    d,
                    jac,
                    self.site[hand],
                    self.dofs[hand],
                    err,
                    self.damping,
                    self._rest(pose[self.cols[hand]]),
                )
                pose[self.cols[hand]] += dq
                pose[self.cols[other]] *= 0.9
                poses[k] = pose = np.clip(pose, self.low, self.high)
            if not reach:
                poses[:] = poses[0] * 0.9 ** np.arange(1, horizon + 1)[:, None]
        targets = np.empty_like(poses)
        d.qvel[:] = 0.0
        dofs = np.concatenate([self.dofs["left"], self.dofs["right"]])
        for k in range(horizon):
            self._pose(env.sim.qpos[i], poses[k])
            mujoco.mj_rne(m, d, 0, d.qfrc_bias)  # gravity only: zero velocity
            targets[k] = poses[k] + d.qfrc_bias[dofs] / self.kp
        return poses, np.clip(targets, self.low, self.high)
