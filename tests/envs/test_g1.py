"""The G1 model, batched physics and the g1-stand task."""

import mujoco
import numpy as np
import pytest

from physiflow.envs import make
from physiflow.envs.bench import bench_env
from physiflow.envs.g1.balance import ARM_JOINTS
from physiflow.envs.g1.math import gravity_in_body, rotate_inverse
from physiflow.envs.g1.robot import JOINT_GROUPS, G1Model
from physiflow.envs.g1.stand import G1Stand, PushConfig, Randomization, StandConfig
from physiflow.errors import UserError

CALM = StandConfig(
    push=PushConfig(enabled=False), randomization=Randomization(enabled=False), init_noise=0.0
)


def test_quaternion_helpers_by_hand():
    identity = np.array([[1.0, 0, 0, 0]])
    np.testing.assert_allclose(gravity_in_body(identity), [[0, 0, -1]])
    # Pitched forward by 90 degrees about y: world -z appears along body -x... check with v = x.
    half = np.sqrt(0.5)
    pitch = np.array([[half, 0, half, 0]])
    np.testing.assert_allclose(
        rotate_inverse(pitch, np.array([[1.0, 0, 0]])), [[0, 0, 1]], atol=1e-12
    )
    np.testing.assert_allclose(gravity_in_body(pitch), [[1, 0, 0]], atol=1e-12)


def test_robot_model_and_joint_groups():
    g = G1Model.build(0.002)
    assert g.model.nu == 29 and g.model.opt.timestep == 0.002
    assert sum(len(v) for v in JOINT_GROUPS.values()) == 29
    assert len(g.group_indices("legs")) + len(g.group_indices("waist")) == 15
    kp = g.model.actuator_gainprm[:, 0]
    assert kp[g.joint_names.index("left_knee_joint")] == 150.0
    assert (g.joint_low < g.default_joints).all() and (g.default_joints < g.joint_high).all()


def test_left_and_right_are_mirror_images():
    """Mirroring the robot through its sagittal plane swaps left and right and negates roll and
    yaw angles, so each right joint's range (and PD target range) is its left twin's, negated
    for roll and yaw; the home pose is symmetric the same way."""
    g = G1Model.build(0.002)
    m = g.model
    for i, name in enumerate(g.joint_names):
        if not name.startswith("left_"):
            continue
        j = g.joint_names.index(name.replace("left_", "right_"))
        if "roll" in name or "yaw" in name:
            expect = (-g.joint_high[i], -g.joint_low[i], -g.default_joints[i])
        else:
            expect = (g.joint_low[i], g.joint_high[i], g.default_joints[i])
        got = (g.joint_low[j], g.joint_high[j], g.default_joints[j])
        np.testing.assert_allclose(got, expect, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(m.actuator_ctrlrange[j], expect[:2], atol=1e-6, err_msg=name)


def test_one_khz_physics_is_selectable():
    env = G1Stand(num_envs=1, config=StandConfig(sim_dt=0.001, actuated="all"))
    assert env.spec.action_space.shape == (29,)
    assert env.sim.substeps == 20 and env.robot.model.opt.timestep == 0.001
    with pytest.raises(UserError, match="multiple of sim_dt"):
        StandConfig(sim_dt=0.003)


def test_observation_groups_and_reward_terms():
    env = G1Stand(num_envs=3, seed=0)
    obs = env.reset()
    assert env.spec.action_space.shape == (15,)  # legs + waist
    assert obs["policy"].shape == (3, 3 + 3 + 29 + 29 + 15) and obs["privileged"].shape == (3, 12)
    _, reward, _, _, info = env.step(np.zeros((3, 15)))
    terms = info["reward_terms"]
    assert {"upright", "height", "pose", "alive", "fall"} <= set(terms)
    np.testing.assert_allclose(sum(terms.values()), reward, rtol=1e-5)


def test_velocity_group_is_the_true_base_velocity_plus_estimator_noise():
    import dataclasses

    calm = G1Stand(num_envs=2, seed=0, config=CALM)
    calm.reset()
    obs, *_ = calm.step(np.zeros((2, 15)))
    # Without randomisation it is exactly the critic's body-frame linear velocity.
    np.testing.assert_array_equal(obs["velocity"], obs["privileged"][:, :3])
    quiet = Randomization(
        obs_noise=0.0,
        velocity_noise=0.1,
        friction=(1, 1),
        mass_scale=(1, 1),
        motor_strength=(1, 1),
        action_delay_steps=(0, 0),
    )
    noisy = G1Stand(num_envs=8, seed=0, config=dataclasses.replace(CALM, randomization=quiet))
    obs = noisy.reset()
    errors = []
    for _ in range(40):
        errors.append(obs["velocity"] - obs["privileged"][:, :3])
        obs, *_ = noisy.step(np.zeros((8, 15)))
    err = np.concatenate(errors)
    assert abs(err.std() - 0.1) < 0.01 and abs(err.mean()) < 0.01


def test_pd_only_falls_and_terminates_without_success():
    env = G1Stand(num_envs=2, seed=0, config=CALM)
    env.reset()
    for _ in range(300):
        obs, _, term, trunc, info = env.step(np.zeros((2, 15)))
        if term.any():
            break
    assert term.all() and not trunc.any()  # the home pose is not passively stable
    assert not info["success"].any()
    assert "final_obs" in info


def test_time_limit_truncates_with_success():
    cfg = StandConfig(
        episode_s=0.2, push=PushConfig(enabled=False), randomization=Randomization(enabled=False)
    )
    env = G1Stand(num_envs=2, seed=0, config=cfg)
    env.reset()
    for _ in range(cfg.max_steps):
        _, _, term, trunc, info = env.step(np.zeros((2, 15)))
    assert trunc.all() and not term.any() and info["success"].all()
    assert (env.elapsed == 0).all()


def test_pushes_hit_the_torso():
    cfg = StandConfig(push=PushConfig(interval_s=(0.02, 0.02), force_n=(80.0, 80.0)))
    env = G1Stand(num_envs=2, seed=0, config=cfg)
    env.reset()
    env.step(np.zeros((2, 15)))
    force = env.disturb.xfrc[:, env.robot.torso_body, :3]
    np.testing.assert_allclose(np.linalg.norm(force, axis=1), 80.0)
    assert np.abs(env.disturb.xfrc).sum() == pytest.approx(np.abs(force).sum())


def test_randomisation_gives_each_env_its_own_physics():
    env = G1Stand(num_envs=3, seed=0)
    env.reset()
    masses = [m.body_mass[1] for m in env.sim.models]
    assert len(set(masses)) == 3
    calm = G1Stand(num_envs=2, seed=0, config=CALM)
    assert calm.sim.models[0] is calm.sim.models[1]


@pytest.mark.parametrize("name", ["g1-wholebody", "g1-reach"])
def test_the_physics_model_without_meshes_steps_as_the_full_one_to_the_bit(name):
    import copy

    a, b = make(name, num_envs=3, seed=4), make(name, num_envs=3, seed=4)
    full = b.robot.visual
    assert a.robot.model.nmesh == 0 and full.nmesh > 0 and a.robot.model.nbuffer < 1e6
    assert (a.robot.model.ngeom, a.robot.model.nbody) == (full.ngeom, full.nbody)
    b.sim.models = [copy.copy(full) for _ in b.sim.models]  # b steps the model with meshes
    b.sim._datas = [mujoco.MjData(full) for _ in b.sim._datas]
    oa, ob = a.reset(seed=1), b.reset(seed=1)
    for ma, mb in zip(a.sim.models, b.sim.models, strict=True):  # the same randomised physics
        mb.geom_friction[:], mb.body_mass[:] = ma.geom_friction, ma.body_mass
    rng = np.random.default_rng(0)
    for _ in range(60):
        action = rng.normal(0.0, 0.5, size=(3, a.spec.action_space.dim))
        oa, ra = a.step(action)[:2]
        ob, rb = b.step(action)[:2]
    np.testing.assert_array_equal(a.sim.state, b.sim.state)
    np.testing.assert_array_equal(a.sim.sensordata, b.sim.sensordata)
    np.testing.assert_array_equal(ra, rb)
    for group in oa:
        np.testing.assert_array_equal(oa[group], ob[group])
    assert a.render().std() > 0  # drawn with the meshes


def test_same_seed_same_trajectory():
    a, b = make("g1-stand", num_envs=2, seed=5), make("g1-stand", num_envs=2, seed=5)
    a.reset(), b.reset()
    action = np.full((2, 15), 0.1)
    for _ in range(20):
        oa, ob = a.step(action)[0], b.step(action)[0]
    np.testing.assert_array_equal(oa["policy"], ob["policy"])


def test_bench_env_reports_both_rates():
    result = bench_env("g1-stand", num_envs=4, seconds=0.2)
    assert result["control_steps_per_s"] > 0 and result["raw_control_steps_per_s"] > 0
    assert result["ratio"] == pytest.approx(
        result["control_steps_per_s"] / result["raw_control_steps_per_s"], rel=1e-2
    )


def test_balance_arms_follow_references_the_policy_can_see():
    from physiflow.envs.g1.balance import G1Balance

    env = G1Balance(num_envs=4, seed=1)
    obs = env.reset()
    assert env.spec.action_space.shape == (15,)
    assert obs["policy"].shape == (4, 3 + 3 + 29 + 29 + 15 + 28)
    np.testing.assert_allclose(env.arm_reference(np.zeros(4)), np.tile(env.arm_default, (4, 1)))
    later = env.arm_reference(np.full(4, 3.0))
    assert (np.abs(later - env.arm_default).max(1) > 0.05).all()  # the arms really move
    assert (later >= env.arm_low).all() and (later <= env.arm_high).all()
    for _ in range(25):
        _, _, _, _, info = env.step(np.zeros((4, 15)))
    err = info["metrics"]["arm_tracking_error_rad"]
    assert err.shape == (4,) and (err < 0.2).all()


def test_mirrored_state_gives_mirrored_observation():
    """Reflect a generic g1-balance state through the world's xz-plane (base y and velocity
    flipped, quaternion (w, -x, y, -z), body angular velocity (-wx, wy, -wz), joints by
    ``joint_reflection``) along with the last action and the arms' reference motion: the
    observation the env then builds is the spec's mirror of the original one."""
    from physiflow.envs.g1.balance import BalanceConfig, G1Balance
    from physiflow.envs.g1.robot import joint_reflection

    calm = BalanceConfig(
        push=PushConfig(enabled=False), randomization=Randomization(enabled=False), gesture_prob=0
    )
    env = G1Balance(num_envs=2, seed=3, config=calm)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(40):  # a generic state: leaning, moving, arms under way
        env.step(rng.normal(0.0, 0.2, (2, 15)))
    assert (env.elapsed == 40).all()  # nobody fell and reset
    r, m = env.robot, env.spec.mirror
    joints, arms = joint_reflection(r.joint_names), joint_reflection(ARM_JOINTS)
    q, v = env.sim.qpos[0].copy(), env.sim.qvel[0].copy()
    mq, mv = q.copy(), v.copy()
    mq[1], mq[3:7] = -q[1], q[3:7] * [1, -1, 1, -1]
    mq[r.qpos_adr] = joints(q[r.qpos_adr])
    mv[1], mv[3:6] = -v[1], v[3:6] * [-1, 1, -1]
    mv[r.qvel_adr] = joints(v[r.qvel_adr])
    env.sim.set_state(np.array([1]), mq, mv)
    env.last_action[1] = m.action(env.last_action[0])
    env.amp[1] = arms(env.amp[0])  # reference(t) is linear in amp; freq and phase just move
    env.freq[1] = env.freq[0][:, list(arms.perm)]
    env.phase[1] = env.phase[0][:, list(arms.perm)]
    obs = env._obs()
    for group in ("policy", "velocity"):
        np.testing.assert_allclose(obs[group][1], m.obs[group](obs[group][0]), atol=1e-5)
    assert np.abs(obs["policy"][0] - obs["policy"][1]).max() > 0.1  # the two really differ


def test_walk_declares_no_mirror():
    assert make("g1-walk", num_envs=1).spec.mirror is None  # its gait clock has no mirror yet


def test_eval_reports_task_metrics():
    from physiflow.rl.evaluate import evaluate, zero_action

    env = make("g1-balance", num_envs=1)
    result = evaluate(zero_action(env.spec), "g1-balance", episodes=2)
    assert {"success_rate", "arm_tracking_error_rad", "mean_return"} <= set(result)


def test_walk_command_clock_and_tracking_terms():
    from physiflow.envs.g1.walk import G1Walk, WalkConfig

    env = G1Walk(num_envs=3, seed=2, config=WalkConfig(resample_s=0.1))
    obs = env.reset()
    assert obs["policy"].shape == (3, 3 + 3 + 29 + 29 + 15 + 7)
    np.testing.assert_allclose(obs["policy"][:, -7:-4], env.command, atol=0.06)  # + obs noise
    first = env.command.copy()
    for _ in range(6):
        _, reward, _, _, info = env.step(np.zeros((3, 15)))
    # Feet still on the floor after 0.12 s: their height is the rest height.
    feet_z = env.sim.sensordata[:, env.foot_adr[0]][:, 2]
    np.testing.assert_allclose(feet_z, env.foot_rest_z, atol=0.01)
    assert not np.allclose(first, env.command)  # redrawn every resample_s
    assert {"tracking_lin_vel", "feet_phase", "tracking_ang_vel"} <= set(info["reward_terms"])
    assert "lin_vel" not in info["reward_terms"]  # moving is the point here
    phase = env._phase()
    np.testing.assert_allclose((phase[:, 1] - phase[:, 0]) % 1.0, 0.5)


def test_reward_terms_and_scales_must_agree():
    from physiflow.envs.g1.rewards import scaled
    from physiflow.envs.g1.stand import RewardScales

    with pytest.raises(KeyError, match="disagree"):
        scaled(RewardScales(), {"upright": np.ones(2)})


@pytest.mark.parametrize(
    ("options", "expected"),
    [
        (("push.force_n=-5,100",), r"push.force_n must be finite \(low, high\) with 0.0 <= low"),
        (("push.interval_s=0,3",), r"push.interval_s must be finite \(low, high\) with 0.0 < low"),
        (("push.force_n=100,30",), "push.force_n must be"),
        (("randomization.friction=0,1",), "randomization.friction must be"),
        (("randomization.action_delay_steps=0,3",), r"within \[0, 1\] control steps"),
        (("sim_dt=-0.002",), "sim_dt must be finite and > 0, got -0.002"),
        (("push.nope=1",), "PushConfig has no option 'nope'; expected one of enabled,"),
        (("push.force_n=1",), "expected 2 comma-separated values"),
        (("push.enabled=maybe",), "'maybe' is not a bool"),
        (("push",), "expected PATH=VALUE"),
        (("episode_s=inf",), "episode_s must be finite and > 0, got inf"),
        (("push.interval_s=inf,inf",), "push.interval_s must be finite"),
        (("episode_s=0.001",), "episode_s 0.001 must be at least one control step"),
    ],
)
def test_task_options_out_of_range_are_one_line_errors(options, expected):
    with pytest.raises(UserError, match=expected) as e:
        make("g1-stand", num_envs=1, options=options)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize(
    ("env", "option", "expected"),
    [
        ("g1-walk", "command_vx=1,-1", r"command_vx must be finite \(low, high\)"),
        ("g1-walk", "resample_s=0", "resample_s must be finite and > 0"),
        ("g1-reach", "ctrl_dt=0", "ctrl_dt must be finite and > 0"),
        ("g1-reach", "num_balls=0,0", r"num_balls must be \(low, high\) with 1 <= low"),
        ("g1-reach", "num_balls=5,9", "<= high <= 4"),
        ("g1-reach", "task_weights=0,0,0", "task_weights must be >= 0 with a positive sum"),
        ("g1-reach", "hold_s=-1", "hold_s must be finite and >= 0"),
    ],
)
def test_walk_and_reach_options_are_checked(env, option, expected):
    with pytest.raises(UserError, match=expected):
        make(env, num_envs=1, options=(option,))


def test_envs_without_a_task_config_refuse_options(monkeypatch):
    from physiflow.envs import registry

    monkeypatch.setitem(registry._REGISTRY, "plain-env", lambda num_envs=1, seed=0: None)
    with pytest.raises(UserError, match="env 'plain-env' has no task options"):
        make("plain-env", options=("push.enabled=false",))


def test_task_options_set_nested_fields():
    env = make("g1-balance", options=("push.force_n=40,120", "randomization.enabled=false"))
    assert env.cfg.push.force_n == (40.0, 120.0) and not env.cfg.randomization.enabled
    assert env.cfg.gesture_prob == 0.3  # the rest stays the task's default
    with pytest.raises(UserError, match="has no task options"):
        make("CartPole-v1", options=("push.enabled=false",))


def test_zero_envs_is_a_user_error():
    with pytest.raises(UserError, match="num_envs must be >= 1, got 0"):
        make("g1-stand", num_envs=0)


def test_a_scene_that_fails_to_compile_is_a_one_line_error():
    def broken(spec):
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname="no_such_mesh")

    with pytest.raises(UserError, match="G1 scene failed to compile: .*no_such_mesh") as e:
        G1Model.build(edit=broken)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("name", ["g1-stand", "g1-reach"])
def test_nan_actions_name_the_env_and_step_and_leave_the_state(name):
    env = make(name, num_envs=3, seed=0)
    env.reset()
    dim = env.spec.action_space.shape[0]
    for _ in range(4):
        env.step(np.zeros((3, dim)))
    before = env.sim.state.copy()
    action = np.zeros((3, dim))
    action[2, 1] = np.nan
    with pytest.raises(UserError, match="action for env 2 at episode step 4 is nan"):
        env.step(action)
    np.testing.assert_array_equal(env.sim.state, before)  # nothing was stepped
    with pytest.raises(UserError, match=r"action has shape \(3, 2\), expected \(3, "):
        env.step(np.zeros((3, 2)))


def test_sensor_readings_after_a_reset_do_not_depend_on_the_scratch_data():
    """A reset computes the new state's sensor readings in an MjData that threaded rollouts
    also step, so what it held before depends on which thread stepped which env. The contact
    solver warm-starts from it: unless it starts clean, the foot forces right after a reset
    (in ``privileged``) differ from run to run."""
    env = G1Stand(num_envs=2, seed=0, config=CALM)
    env.reset()
    qpos, qvel = env.sim.qpos.copy(), env.sim.qvel.copy()
    fresh = env.sim.sensordata.copy()
    scratch = env.sim._datas[0]
    scratch.qacc_warmstart[:] = np.random.default_rng(0).normal(0.0, 50.0, scratch.model.nv)
    env.sim.set_state(np.arange(2), qpos, qvel)
    np.testing.assert_array_equal(env.sim.sensordata, fresh)
