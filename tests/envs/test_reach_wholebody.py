"""g1-reach-wholebody: the reach scene under the whole-body System 0, the table out of reach."""

from pathlib import Path

import numpy as np
import pytest

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.hierarchy.assembly import AssemblyConfig, evaluate

TEACHER = Path("training/g1-wholebody-student/teacher")  # fixed: the run itself trains on


def env_with(*options, num_envs=1, seed=0):
    return make("g1-reach-wholebody", num_envs=num_envs, seed=seed, options=options)


def test_observation_is_wholebody_s_with_commands_from_above():
    env = env_with()
    obs = env.reset()
    whole = make("g1-wholebody", num_envs=1, seed=0)
    assert {k: v.shape for k, v in obs.items()} == {k: v.shape for k, v in whole.reset().items()}
    # Nothing commanded: stand still, upright, at standing height.
    assert np.allclose(env.command, 0.0) and np.allclose(env.torso_command, [0, 0, 0, 0.78])
    now, ahead = np.full((1, 14), 0.1), np.full((1, 14), 0.2)
    env.command_arms(now, ahead, obs)
    env.command_body([0.45, 0.1, -0.2], [0.1, 0.2, 0.0, 0.7], obs)
    # The columns written into obs are where the task's own observation puts them.
    start = env.spec.obs_shapes["policy"][0] - env._task_obs_dim()
    written = np.r_[start : start + 3, np.arange(-32, 0) + obs["policy"].shape[1]]
    assert np.allclose(obs["policy"][0, written], env._task_obs()[0, written - start], atol=1e-6)
    assert np.allclose(obs["policy"][0, -4:], [0.1, 0.2, 0.0, 0.7 - 0.78], atol=1e-6)
    assert np.allclose(env._passive_targets()[0, env.arm_act], env.arm_default + 0.1)
    env.step(np.zeros((1, 15)))  # kept across steps (not redrawn)
    assert np.allclose(env.command[0], [0.45, 0.1, -0.2])
    env.close()
    whole.close()


def test_body_commands_nan_refused_out_of_range_clipped():
    env = env_with()
    env.reset()
    with pytest.raises(UserError, match="NaN"):
        env.command_body([np.nan, 0.0, 0.0], [0.0, 0.0, 0.0, 0.78])
    env.command_body([3.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.2])
    assert env.command[0, 0] == 1.0 and env.torso_command[0, 3] == pytest.approx(0.58)
    env.close()


def test_slow_forward_commands_raised_to_walk_start():
    env = env_with("walk_start=0.4", num_envs=5)
    env.reset()
    velocity = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.39, 0.1, 0.2], [0.45, 0, 0]])
    env.command_body(velocity, np.tile([0.0, 0.0, 0.0, 0.78], (5, 1)))
    # Below half of 0.4 sent as it is; from half up to 0.4 raised; lateral and yaw untouched.
    assert np.allclose(env.command[:, 0], [0.0, 0.1, 0.4, 0.4, 0.45])
    assert np.allclose(env.command[3, 1:], [0.1, 0.2]) and velocity[2, 0] == 0.2
    with pytest.raises(UserError, match="NaN"):
        env.command_body(np.full((5, 3), np.nan), np.tile([0.0, 0.0, 0.0, 0.78], (5, 1)))
    env.close()
    with pytest.raises(UserError, match="walk_start"):
        env_with("walk_start=-0.1")


def test_balls_are_out_of_reach_and_the_expert_walks_then_stops():
    env = env_with("task_weights=1,0,0", num_envs=8, seed=1)
    env.reset()
    x = env.ball_pos[..., 0][env.ball_active]
    assert (x >= 0.18 + 0.4 - 1e-9).all()  # every ball 0.4 m farther than the standing scene's
    for i in range(8):
        step = env.steps[i][0]
        assert env.approach(i)[0] > 0 and not env.in_reach(i, step)
        # Arms home while walking: the expert's chunk does not go out yet.
        poses, _ = env_expert(env).plan(i, np.zeros(14), 20, step)
        assert np.abs(poses).max() == 0.0
    # Put pelvis 0 where the named ball is stand_off_m in front: no more walking.
    ball = env.step_target(0, env.steps[0][0])
    env.sim.qpos[0, 0:2] = ball[:2] - [env.cfg.stand_off_m, 0.0]
    assert env.approach(0)[0] == 0.0 and env.in_reach(0, env.steps[0][0])
    env.close()


def env_expert(env):
    from physiflow.envs.g1.reach import ReachExpert

    return ReachExpert(env, max_step_m=0.012)


def test_the_standing_scene_keeps_its_table_by_default():
    env = make("g1-reach-standing", num_envs=4, seed=0)
    env.reset()
    assert (env.ball_pos[..., 0][env.ball_active] <= 0.32).all()
    env.close()


@pytest.mark.skipif(not TEACHER.exists(), reason="needs the whole-body teacher's checkpoint")
def test_scripted_upper_systems_walk_to_the_table_and_touch():
    """The whole triple system on the walking scene: scripted System 2 / 1 (the expert's
    walk and reach as chunk rows), the whole-body policy as System 0."""
    cfg = AssemblyConfig(name="psi0", vla=None, system0=TEACHER, scene="g1-reach-wholebody")
    r = evaluate(cfg, 2, seed=10000, progress=False, options=("task_weights=1,0,0",))
    assert r["falls"] == 0 and r["success_rate"] == 1.0
    # A touch needs the walk: the standing robot's System 0 does not get there.
    standing = AssemblyConfig(name="psi0", vla=None, timings=cfg.timings)
    far = ("task_weights=1,0,0", "table_distance=0.4", "episode_s=3")
    r = evaluate(standing, 1, seed=10000, progress=False, options=far)
    assert r["success_rate"] == 0.0 and r["falls"] == 0


def test_demonstrations_record_the_walk_with_the_arms():
    from physiflow.hierarchy.demos import _frame, features

    assert features("g1-reach-wholebody")["action"].shape == (21,)
    assert features("g1-reach-standing")["action"].shape == (14,)
    env = env_with("arm_source=expert", "expert_targets=plan", "task_weights=1,0,0")
    env.reset()
    action = _frame(env, None, None)["action"]
    assert action.shape == (1, 21) and action[0, 14] > 0  # the expert walks to the table first
    # The expert's own slow walks are raised to walk_start, as commands from above are.
    env.sim.qpos[0, 0] = env.step_target(0, env.steps[0][0])[0] - env.cfg.stand_off_m - 0.1
    assert 0.2 <= env.approach(0)[0] < 0.4
    env.step(np.zeros((1, 15)))
    assert env.command[0, 0] == pytest.approx(env.cfg.walk_start)
    assert np.allclose(action[0, 17:], [0, 0, 0, 0.78])
    env.close()


def test_an_unknown_scene_is_a_one_line_error():
    with pytest.raises(UserError, match="--scene must be one of"):
        AssemblyConfig(scene="g1-reach-far")


def test_a_system0_of_the_other_scene_is_a_one_line_error():
    assert AssemblyConfig(scene="g1-reach-wholebody").system0 == Path("checkpoints/g1-wholebody")
    cfg = AssemblyConfig(
        name="psi0", vla=None, scene="g1-reach-wholebody", system0=Path("checkpoints/system0-reach")
    )
    with pytest.raises(UserError, match="needs a g1-wholebody System 0"):
        evaluate(cfg, 1, progress=False)


def test_upper_systems_that_send_no_walk_are_a_one_line_error():
    cfg = AssemblyConfig(name="psi0", vla=Path("checkpoints/psi0-vla"), scene="g1-reach-wholebody")
    with pytest.raises(UserError, match="sends arm targets only"):
        evaluate(cfg, 1, progress=False)


def test_the_walking_scene_bends_the_legs_under_the_posture_prior():
    """``posture_prior=true`` in the scene: its PD targets are the scene's (the arms from the
    upper systems) plus g1-wholebody's posture offsets; without it, the scene's alone."""
    prior, plain = env_with("posture_prior=true"), env_with()
    for env in (prior, plain):
        env.reset()
        env.command_body(velocity=[0.0, 0.0, 0.0], torso=[0.0, 0.2, 0.0, 0.66])
    offsets = prior.posture_offsets()
    assert np.abs(offsets).max() > 0.5  # the knees, for 12 cm down
    np.testing.assert_allclose(prior._passive_targets(), plain._passive_targets() + offsets)
    assert prior.spec.action_space.reference == "posture_prior=true"
    assert plain.spec.action_space.reference == ""
