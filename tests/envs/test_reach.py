"""g1-reach: instructions, success tests, the scripted expert, the camera."""

import re

import numpy as np
import pytest

from physiflow.envs.g1.reach import COLORS, G1Reach, ReachExpert
from physiflow.envs.g1.robot import ik_step


def test_instructions_name_a_present_ball_and_a_hand():
    env = G1Reach(num_envs=16, seed=0)
    env.reset()
    colors = list(COLORS)
    for i, text in enumerate(env.instructions):
        assert env.hand[i] in text
        if env.kind[i] != "raise":
            assert env.color[i] in text
            assert env.ball_active[i, colors.index(env.color[i])]
    active = env.ball_active.sum(1)
    assert active.min() >= 2 and active.max() <= 4


def test_scripted_expert_succeeds_and_success_needs_the_named_hand():
    env = G1Reach(num_envs=8, seed=3)
    obs = env.reset()
    expert = ReachExpert(env)
    results = []
    while len(results) < 16:
        obs, _, term, trunc, info = env.step(expert(obs))
        results += list(info["success"][term | trunc])
    assert np.mean(results) >= 0.9
    # Put the other palm on the ball: not a success.
    env.reset()
    i = int(np.flatnonzero(env.kind == "touch")[0]) if (env.kind == "touch").any() else None
    if i is not None:
        ball = env.ball_pos[i, list(COLORS).index(env.color[i])]
        other = "right" if env.hand[i] == "left" else "left"
        env.sim.sensordata[i, env.palm_adr[other]] = ball
        env.sim.sensordata[i, env.palm_adr[env.hand[i]]] = ball + 0.3
        assert not env.success()[i]
        env.sim.sensordata[i, env.palm_adr[env.hand[i]]] = ball + 0.01
        assert env.success()[i]


def test_held_out_compositions_and_new_templates():
    allowed = {("red", "left"), ("blue", "right")}
    env = G1Reach(
        num_envs=32,
        seed=1,
        compositions=allowed,
        templates={"touch": ("tap the {color} sphere using the {hand} hand",)},
    )
    env.reset()
    for i in range(32):
        assert (env.color[i], env.hand[i]) in allowed or env.kind[i] == "raise"
        assert env.instructions[i].startswith("tap the ")


def test_impossible_instructions_name_only_allowed_compositions():
    """A held-out (colour, hand) pair never appears in a recording with the training
    compositions, not even as the absent ball of an impossible instruction (seen only there,
    it would teach that the pair is impossible)."""
    from physiflow.envs import make
    from physiflow.envs.g1.reach import HELD_OUT, SPLITS

    options = ("num_steps=1,3", "impossible_prob=1.0")
    env = make("g1-reach", num_envs=64, seed=3, options=options, compositions=SPLITS["train"])
    absent = 0
    for _ in range(3):
        env.reset()
        for i in range(env.num_envs):
            assert not env.possible[i]
            for kind, color, hand in env.steps[i]:
                assert kind == "raise" or (color, hand) not in HELD_OUT, env.instructions[i]
            # and no clause of the text names one (unknown actions name the step's pair)
            for clause in re.split(r",? (?:and )?then |, and finally ", env.instructions[i]):
                color, hand = re.search(r"the (\w+) ball", clause), re.search(r"(\w+) hand", clause)
                if color and hand:
                    assert (color[1], hand[1]) not in HELD_OUT, env.instructions[i]
            absent += "no " in env.refusal[i]
    assert absent > 0  # absent colours are still drawn


def test_camera_sees_the_balls():
    pytest.importorskip("mujoco")
    env = G1Reach(num_envs=2, seed=0)
    env.reset()
    images = env.camera_images()
    assert images.shape == (2, 64, 64, 3) and images.dtype == np.uint8
    # Saturated ball colours are in view (the floor and sky are grey).
    spread = images.max(-1).astype(int) - images.min(-1).astype(int)
    assert (spread > 100).mean() > 0.01


def test_composition_splits_and_bad_pairs():
    from physiflow.envs.g1.reach import HANDS, HELD_OUT, SPLITS, parse_compositions
    from physiflow.errors import UserError

    assert parse_compositions(()) is None
    assert parse_compositions(("held-out",)) == HELD_OUT
    train = parse_compositions(("train",))
    assert not train & HELD_OUT and len(train | HELD_OUT) == len(COLORS) * len(HANDS)
    assert {c for c, _ in SPLITS["train"]} == set(COLORS)  # every colour is still seen
    assert parse_compositions(("red:left", "green:right")) == {("red", "left"), ("green", "right")}
    with pytest.raises(UserError, match="expected COLOR:HAND"):
        parse_compositions(("purple:left",))


def test_balls_lie_on_the_table_in_the_workspace_and_the_first_state_is_fresh():
    env = G1Reach(num_envs=16, seed=2)
    obs = env.reset()
    cfg = env.cfg
    on = env.ball_pos[env.ball_active]
    np.testing.assert_allclose(on[:, 2], cfg.table_top + cfg.ball_radius)
    assert (on[:, :2] >= np.array(cfg.workspace_low)).all()
    assert (on[:, :2] <= np.array(cfg.workspace_high)).all()
    # The palms in the first observation are where the default pose puts them (sensors are
    # recomputed at reset), and an env reset after a step reads the same again.
    first = obs["policy"][:, 28:].copy()
    assert np.abs(first).min() > 0 and np.allclose(first, first[0])
    for _ in range(5):
        obs, *_ = env.step(np.full((16, 14), 0.3))
    env._reset(np.array([3]))
    np.testing.assert_allclose(env._obs()["policy"][3, 28:], first[3], atol=1e-9)


def test_a_hand_that_leaves_the_goal_starts_the_hold_again():
    """Reached for 4 steps, away for 2, back: the step is done once the goal has held for
    ``hold_steps`` without a break, counted from the return, and nothing fails meanwhile."""
    env = G1Reach(num_envs=1, seed=4)
    env.reset()
    assert env.possible[0] and env.cfg.hold_steps == 10
    seq = [True] * 4 + [False] * 2 + [True] * 12
    done = []
    for t, at_goal in enumerate(seq, start=1):
        env.elapsed[:] = t
        env.success = lambda at_goal=at_goal: np.array([at_goal])
        p = env._progress()
        assert set(p) == {"at_goal", "step_done", "finished", "refuse_over", "refused_ok"}
        if p["step_done"][0]:
            done.append(t)
            break
    assert done == [7 + 10]  # back at step 7


def test_episode_ends_hold_s_after_the_goal_is_first_reached():
    env = G1Reach(num_envs=1, seed=4)
    obs = env.reset()
    expert = ReachExpert(env)
    first = None
    for t in range(1, env.cfg.max_steps + 1):
        obs, _, term, trunc, info = env.step(expert(obs))
        if first is None and env.reached[0] >= 0:
            first = t
        if term[0] or trunc[0]:
            break
    assert first is not None and t - first == env.cfg.hold_steps == 10
    assert term[0] and info["success"][0]
    assert env.reached[0] == -1 and env.elapsed[0] == 0  # auto-reset


def test_the_rest_posture_step_does_not_move_the_palm():
    """``ik_step``'s pull towards a rest posture lies in the palm Jacobian's null space (up to
    the damping): it changes the arm's configuration, not where the palm is."""
    import mujoco

    env = G1Reach(num_envs=1, seed=0)
    env.reset()
    m = env.robot.model
    d = mujoco.MjData(m)
    d.qpos[:] = env.sim.qpos[0]
    dofs = env.robot.qvel_adr[env.arm_idx["left"]]
    d.qpos[env.robot.qpos_adr[env.arm_idx["left"]]] += np.array([-0.6, 0.3, 0.2, 0.5, 0, 0, 0])
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    site, jac = m.site("left_palm").id, np.zeros((3, m.nv))
    rest = np.full(7, 0.05)
    dq = ik_step(m, d, jac, site, dofs, np.zeros(3), 0.05, rest)
    j = jac[:, dofs]
    assert np.linalg.norm(dq) > 0.5 * np.linalg.norm(rest)  # the arm does move
    assert np.linalg.norm(j @ dq) < 0.02 * np.linalg.norm(j @ rest)  # the palm does not
    # With a task error too, the palm moves by it (to the damping's precision).
    err = np.array([0.01, -0.005, 0.0])
    dq = ik_step(m, d, jac, site, dofs, err, 0.05, rest)
    np.testing.assert_allclose(j @ dq, err, atol=2e-3)
