"""g1-reach-standing: the free-standing reach scene, multi-step and impossible instructions."""

import numpy as np
import pytest

from physiflow.envs import make
from physiflow.envs.g1.reach import parse_instruction
from physiflow.utils.loaders import load_policy

SYSTEM0 = "checkpoints/g1-balance"


def env_with(*options, num_envs=1, seed=0, **kwargs):
    return make("g1-reach-standing", num_envs=num_envs, seed=seed, options=options, **kwargs)


def test_drawn_instructions_read_back_as_their_steps():
    env = env_with("num_steps=1,3", "impossible_prob=0.3", num_envs=32, seed=4)
    env.reset()
    for i, text in enumerate(env.instructions):
        steps, reason = parse_instruction(text)
        if env.possible[i] or "no " in env.refusal[i]:
            assert [(k, h) for k, _, h in steps] == [(k, h) for k, _, h in env.steps[i]], text
        if not env.possible[i] and "no " in env.refusal[i]:
            # the colour named is the one not on the table
            color = env.refusal[i].split()[3]
            assert not env.ball_active[i, ["red", "green", "blue", "yellow"].index(color)]
        if not env.possible[i] and "not something" in env.refusal[i]:
            assert reason
    assert len({len(s) for s in env.steps}) > 1  # several lengths drawn
    env.close()


def test_arm_commands_reach_the_pd_targets_and_system0s_observation():
    env = env_with("push.enabled=false")
    obs = env.reset()
    now, ahead = np.full((1, 14), 0.1), np.full((1, 14), 0.2)
    env.command_arms(now, ahead, obs)
    assert np.allclose(obs["policy"][0, -28:-14], 0.1) and np.allclose(obs["policy"][0, -14:], 0.2)
    targets = env._passive_targets()[0, env.arm_act]
    assert np.allclose(targets, env.arm_default + 0.1)
    env.close()


@pytest.mark.parametrize("targets", ["closed_loop", "plan"])
def test_two_steps_in_order_on_the_free_standing_robot(targets):
    """The scripted expert's chunks for the arms, the shipped g1-balance policy under them."""
    env = env_with(
        "arm_source=expert", f"expert_targets={targets}", "push.enabled=false", "episode_s=8"
    )
    obs = env.reset(seed=3)
    env.set_instruction(0, "touch the red ball with your left hand, then raise your right arm")
    assert env.steps[0] == [("touch", "red", "left"), ("raise", "red", "right")]
    act = load_policy(SYSTEM0).actor(env)
    done_steps = []
    for _ in range(400):
        active = int(env.active[0])
        if targets == "plan":  # what is sent down is the chunk's target of this step
            k = env.elapsed[0] - env.plan_start[0]
            assert np.array_equal(env.arm_now[0], env.plan[0, k])
        obs, _, term, trunc, info = env.step(act(obs))
        if info["step_done"][0]:
            done_steps.append(active)
        if term[0] or trunc[0]:
            break
    assert done_steps == [0, 1] and info["success"][0] and not info["fell"][0]
    env.close()


@pytest.mark.parametrize(
    "text, why",
    [
        ("kick the red ball", "not something"),
        ("touch the purple ball with your left hand", "no purple"),
    ],
)
def test_impossible_instructions_are_marked_and_succeed_by_staying_put(text, why):
    env = env_with("arm_source=expert", "push.enabled=false", "refuse_s=0.5")
    obs = env.reset(seed=1)
    env.set_instruction(0, text)
    assert not env.possible[0] and why in env.refusal[0]
    act = load_policy(SYSTEM0).actor(env)
    for _ in range(100):
        obs, _, term, trunc, info = env.step(act(obs))
        if term[0] or trunc[0]:
            break
    assert term[0] and info["success"][0]  # the arms stayed where they were
    env.close()


def test_palms_in_the_head_cameras_frame():
    """palm_frame=head: arm_state's palms are R_cam^T (p_palm - p_cam), the camera's own frame,
    so they move with the image when the body sways; the joint part is unchanged."""
    import mujoco

    e = make("g1-reach-standing", num_envs=1, seed=2, options=("palm_frame=head",))
    world = make("g1-reach-standing", num_envs=1, seed=2)
    e.reset(), world.reset()  # (sensors of a reset are computed at its state exactly)
    m = e.robot.model
    d = mujoco.MjData(m)
    d.qpos[:] = e.sim.qpos[0]
    mujoco.mj_forward(m, d)
    cam = m.camera("head").id
    state = e.arm_state()[0]
    for k, side in enumerate(("left", "right")):
        p = d.site_xpos[m.site(f"{side}_palm").id]
        want = d.cam_xmat[cam].reshape(3, 3).T @ (p - d.cam_xpos[cam])
        np.testing.assert_allclose(state[28 + 3 * k : 31 + 3 * k], want, atol=1e-9)
    np.testing.assert_allclose(state[:28], world.arm_state()[0, :28], atol=1e-9)
    e.close(), world.close()


def test_an_unknown_expert_targets_is_a_one_line_error():
    from physiflow.errors import UserError

    with pytest.raises(UserError, match="'expert_targets=pd': expected one of closed_loop, plan"):
        env_with("expert_targets=pd")


def test_the_next_instruction_in_place_replans_from_where_the_arms_are():
    """``on_done="next"`` with the expert's chunk targets: a new instruction is planned at the
    next step from the row of the chunk the arms were on, and the episode goes on."""
    env = env_with("arm_source=expert", "expert_targets=plan", "on_done=next", "push.enabled=false")
    obs = env.reset(seed=3)
    env.set_instruction(0, "raise your right arm")
    act = load_policy(SYSTEM0).actor(env)
    for _ in range(300):
        obs, _, term, trunc, info = env.step(act(obs))
        if info["metrics"]["instructions_done"][0] >= 1:
            break
    assert info["metrics"]["instructions_done"][0] == 1 and not term[0]
    # Replanned at once: the new chunk starts at this step.
    assert env.plan_start[0] == env.elapsed[0] and not env.replan[0]
    env.close()
