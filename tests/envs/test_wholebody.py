"""g1-wholebody: commands, their measurement, the curriculum."""

from dataclasses import replace

import numpy as np
import pytest

from physiflow.envs import make
from physiflow.envs.g1.wholebody import Curriculum, G1WholeBody, WholeBodyConfig, WindowMean
from physiflow.errors import UserError


@pytest.fixture(scope="module")
def env():
    e = G1WholeBody(num_envs=3, seed=0)
    e.reset()
    return e


def _quat(axis: str, angle: float) -> np.ndarray:
    q = np.zeros(4)
    q[0] = np.cos(angle / 2)
    q["xyz".index(axis) + 1] = np.sin(angle / 2)
    return q


def test_torso_angles_by_hand(env):
    """Waist joints bent on an upright pelvis: the torso's pitch, roll and yaw are theirs."""
    r = env.robot
    names = ("waist_pitch_joint", "waist_roll_joint", "waist_yaw_joint")
    for name, column in zip(names, (1, 0, 2), strict=True):
        qpos = np.tile(r.default_qpos, (3, 1))
        qpos[:, 3:7] = (1.0, 0.0, 0.0, 0.0)
        for n in names:
            qpos[:, r.qpos_adr[r.joint_names.index(n)]] = 0.0
        qpos[:, r.qpos_adr[r.joint_names.index(name)]] = [0.1, 0.2, -0.3]
        env.sim.set_state(np.arange(3), qpos, np.zeros((3, r.model.nv)))
        angles = env.torso_angles()
        np.testing.assert_allclose(angles[:, column], [0.1, 0.2, -0.3], atol=1e-6, err_msg=name)
        others = [c for c in range(3) if c != column]
        np.testing.assert_allclose(angles[:, others], 0.0, atol=1e-6, err_msg=name)
    # The torso's yaw is measured against the pelvis's heading, not the world's.
    qpos[:, 3:7] = _quat("z", 1.0)
    env.sim.set_state(np.arange(3), qpos, np.zeros((3, r.model.nv)))
    np.testing.assert_allclose(env.torso_angles()[:, 2], [0.1, 0.2, -0.3], atol=1e-6)
    env.reset()


def test_commands_lie_within_the_curriculum_level(env):
    cfg = env.cfg
    assert env.level == cfg.curriculum.start
    for _ in range(5):
        env._draw_commands(np.arange(3))
        lvl = env.level
        roll, pitch, yaw, height = env.torso_command.T
        assert (np.abs(roll) <= lvl * 0.3 + 1e-12).all()
        assert ((pitch >= lvl * -0.2 - 1e-12) & (pitch <= lvl * 0.5 + 1e-12)).all()
        assert (np.abs(yaw) <= lvl * 0.5 + 1e-12).all()
        assert ((height >= 0.78 - lvl * 0.2 - 1e-12) & (height <= 0.78)).all()
        assert (np.abs(env.command[:, 0]) <= lvl * 1.0 + 1e-12).all()
    obs = env._obs()["policy"]
    expected = env.torso_command - (0.0, 0.0, 0.0, 0.78)
    np.testing.assert_allclose(obs[:, -4:], expected, atol=0.06)  # + observation noise


def test_the_curriculum_widens_after_good_blocks_and_narrows_after_falls(env):
    c = Curriculum(start=0.2, step=0.1, episodes=4, promote=0.75, demote=0.5)
    e = G1WholeBody(num_envs=1, seed=1, config=WholeBodyConfig(curriculum=c))
    assert e.level == 0.2
    e._block = [(True, True)] * 3 + [(False, False)]
    e._update_level()
    assert e.level == pytest.approx(0.3)
    e._block = [(True, True)] * 8
    e._update_level()
    assert e.level == pytest.approx(0.5) and e._block == []
    e._block = [(False, False)] * 3 + [(True, True)]
    e._update_level()
    assert e.level == pytest.approx(0.4)
    # (lasted, tracked well): half the block fell but tracked while it stood: the tracking
    # gate promotes, the lasted-and-tracking gate (the first teacher's) holds
    half = [(False, True)] * 2 + [(True, True)] * 2
    e._block = list(half)
    e._update_level()
    assert e.level == pytest.approx(0.5)
    strict = G1WholeBody(
        num_envs=1,
        seed=1,
        config=WholeBodyConfig(curriculum=replace(c, gate="lasted_and_tracking")),
    )
    strict._block = list(half)
    strict._update_level()
    assert strict.level == pytest.approx(0.2)
    for x in (strict, e):  # lasted, tracked badly: neither gate promotes
        x._block = [(True, False)] * 4
        x._update_level()
    assert strict.level == pytest.approx(0.2) and e.level == pytest.approx(0.5)
    e.level = 0.4
    state = e.state_dict()
    fresh = G1WholeBody(num_envs=1, seed=2, config=WholeBodyConfig(curriculum=c))
    fresh.load_state_dict(state)
    assert fresh.level == pytest.approx(0.4)
    # Episodes feed it: a fall scores as not lasted
    e._block = []
    e.reset()
    e.elapsed[:] = 10
    e._score[:] = 10.0
    e._reset(np.array([0]))
    assert e._block == [(False, True)]  # tracked while it stood


def test_a_curriculum_that_starts_high_falls_to_its_minimum_not_below():
    c = Curriculum(start=0.6, minimum=0.45, step=0.1, episodes=2)
    e = G1WholeBody(num_envs=1, seed=1, config=WholeBodyConfig(curriculum=c))
    levels = []
    for _ in range(3):
        e._block = [(False, False)] * 2
        e._update_level()
        levels.append(round(e.level, 6))
    assert levels == [0.5, 0.45, 0.45]
    floor = G1WholeBody(
        num_envs=1, seed=1, config=WholeBodyConfig(curriculum=replace(c, minimum=None))
    )
    floor._block = [(False, False)] * 2
    floor._update_level()
    assert floor.level == 0.6  # without a minimum, the start is the floor
    with pytest.raises(UserError, match="curriculum.minimum must lie in"):
        WholeBodyConfig(curriculum=replace(c, minimum=0.7))


def test_reward_terms_and_metrics_are_named(env):
    _, _, _, _, info = env.step(np.zeros((3, 15)))
    assert {"tracking_lin_vel", "torso", "height", "feet_phase"} <= set(info["reward_terms"])
    assert "upright" not in info["reward_terms"]
    metrics = {"lin_vel_error", "yaw_rate_error", "torso_error_rad", "height_error_m"}
    assert metrics | {"arm_tracking_error_rad", "curriculum_level"} <= set(info["metrics"])
    assert env.cfg.sim_dt == 0.001 and env.cfg.substeps == 20


def test_window_mean_by_hand():
    w = WindowMean(2, 3)
    assert w.mean().tolist() == [0.0, 0.0]  # nothing pushed yet
    for x in (1.0, 2.0, 3.0, 4.0):
        w.push(np.array([x, -x]))
    assert w.mean().tolist() == [3.0, -3.0]  # (2 + 3 + 4) / 3: the 1 has left the window
    w.reset(np.array([1]))
    w.push(np.array([5.0, 6.0]))
    assert w.mean().tolist() == [4.0, 6.0]  # (3 + 4 + 5) / 3; env 1: one value since reset


def test_heading_rate_error_is_the_yaw_rate_error_averaged_over_a_second():
    e = G1WholeBody(num_envs=2, seed=1)
    e.reset()
    signed = []
    for _ in range(60):  # past the 50-step window
        _, _, term, trunc, info = e.step(np.zeros((2, 15)))
        assert not (term | trunc).any()
        signed.append(e.command[:, 2] - e.sim.qvel[:, 5])
        assert np.allclose(np.abs(signed[-1]), info["metrics"]["yaw_rate_error"])
    expected = np.abs(np.mean(signed[-50:], axis=0))
    assert np.allclose(info["metrics"]["heading_rate_error"], expected)


def test_bad_command_ranges_are_one_line_errors():
    with pytest.raises(UserError, match="command_height"):
        WholeBodyConfig(command_height=(0.3, 0.78))
    with pytest.raises(UserError, match="curriculum start"):
        WholeBodyConfig(curriculum=Curriculum(start=0.0))
    with pytest.raises(UserError, match="curriculum.gate must be tracking"):
        WholeBodyConfig(curriculum=Curriculum(gate="always"))


def test_reaching_motions_go_out_hold_and_come_back(env):
    """A reaching env's arm reference: home for 0.5 s, out to the cycle's library pose by a
    smoothstep (no jump between control steps), held, back home, one hand at a time; the
    library's poses put the palm in front of the robot, towards the drawn points."""
    import mujoco

    from physiflow.envs.g1.balance import ARM_JOINTS

    i = 0
    env.reaching[:] = False
    env.reaching[i] = True
    env.reach_hand[i, 0], env.reach_pose[i, 0] = 1, 5  # right hand, pose 5
    env.reach_out[i], env.reach_hold[i] = 0.8, 0.4
    ts = np.arange(0.0, 0.5 + 3 * 0.8 + 0.4, 0.02)
    refs = np.stack([env.arm_reference(np.full(3, t))[i] - env.arm_default for t in ts])
    np.testing.assert_allclose(refs[ts <= 0.5], 0.0, atol=1e-12)  # home first
    pose = env.reach_library[1, 5]
    held = (ts >= 0.5 + 0.8) & (ts <= 0.5 + 0.8 + 0.4)
    np.testing.assert_allclose(refs[held][:, 7:], np.tile(pose, (held.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(refs[:, :7], 0.0)  # the other hand stays home
    back = (ts >= 0.5 + 2 * 0.8 + 0.4) & (ts < 0.5 + 3 * 0.8 + 0.4)
    np.testing.assert_allclose(refs[back], 0.0, atol=1e-9)  # home again before the next reach
    assert np.abs(np.diff(refs, axis=0)).max() < 0.1  # smooth: at most 0.1 rad a control step
    # Forward kinematics of library poses: the right palm moves forward of where it was.
    m, r = env.robot.model, env.robot
    d = mujoco.MjData(m)
    cols = r.qpos_adr[[r.joint_names.index(j) for j in ARM_JOINTS[7:]]]
    site = m.site("right_palm").id
    d.qpos[:] = r.default_qpos
    mujoco.mj_kinematics(m, d)
    home = d.site_xpos[site].copy()
    ahead = []
    for p in env.reach_library[1]:
        d.qpos[:] = r.default_qpos
        d.qpos[cols] += p
        mujoco.mj_kinematics(m, d)
        ahead.append(d.site_xpos[site][0] - home[0])
    assert np.median(ahead) > 0.1, np.median(ahead)


def test_the_walk_and_balance_views_are_their_tasks_observations():
    """g1-walk's and g1-balance's policies run on g1-wholebody episodes through
    ``policy_view``: proprioception, then the walk task's command and gait clock, or the
    arm references now and ahead, column for column."""
    from physiflow.envs.g1.balance import G1Balance
    from physiflow.envs.g1.walk import G1Walk

    e = make("g1-wholebody", num_envs=2, seed=4, options=("randomization.obs_noise=0",))
    obs = e.reset()["policy"]
    for _ in range(3):
        obs = e.step(np.zeros((2, e.spec.action_space.dim)))[0]["policy"]
    common = obs.shape[1] - e._task_obs_dim()
    walk, arms = obs[:, e.policy_view("g1-walk")], obs[:, e.policy_view("g1-balance")]
    np.testing.assert_array_equal(walk[:, :common], obs[:, :common])
    np.testing.assert_allclose(walk[:, common:], G1Walk._task_obs(e), atol=1e-6)
    np.testing.assert_allclose(arms[:, common:], G1Balance._task_obs(e), atol=1e-6)
    with pytest.raises(UserError, match="no view for 'g1-stand'"):
        e.policy_view("g1-stand")


def test_commands_from_above_are_kept_clipped_to_the_trained_range_with_a_warning(caplog):
    e = G1WholeBody(num_envs=2, seed=1)
    e.reset()
    with caplog.at_level("WARNING", logger="physiflow"):
        e.set_commands(velocity=[2.0, 0.0, -3.0], torso=[0.0, 0.1, 0.0, 0.7])
    assert "command_vx to [-0.5, 1]" in caplog.text and "command_yaw to [-0.8, 0.8]" in caplog.text
    assert "torso" not in caplog.text  # in range: no warning
    np.testing.assert_allclose(e.command, [[1.0, 0.0, -0.8]] * 2)
    np.testing.assert_allclose(e.torso_command, [[0.0, 0.1, 0.0, 0.7]] * 2)
    with caplog.at_level("WARNING", logger="physiflow"):
        caplog.clear()
        e.set_commands(velocity=[2.0, 0.0, 0.0])
    assert "command_vx" not in caplog.text  # logged once a field
    # Kept at the time the drawn commands are redrawn; dropped when the env resets. Env 1
    # as if only its torso command had been given: its velocity is redrawn.
    e.elapsed[:] = int(round(e.cfg.resample_s / e.cfg.ctrl_dt))
    e.external[1, 0] = False
    e.step(np.zeros((2, *e.spec.action_space.shape)))
    np.testing.assert_allclose(e.command[0], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(e.torso_command, [[0.0, 0.1, 0.0, 0.7]] * 2)
    assert not np.allclose(e.command[1], [1.0, 0.0, 0.0])  # redrawn
    e._reset(np.array([0]))
    assert not e.external[0].any() and e.external[1, 1]
    e.close()


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"velocity": [np.nan, 0.0, 0.0]}, "velocity command has NaN or infinite values"),
        ({"torso": [0.0, 0.0, np.inf, 0.7]}, "torso command has NaN or infinite values"),
        ({"velocity": [0.1, 0.2]}, r"expected shape \(2, 3\) or \(3,\), got \(2,\)"),
        ({"velocity": ["fast", 0.0, 0.0]}, "velocity command: expected numbers, got"),
        ({}, "needs a velocity or a torso command"),
    ],
)
def test_nan_or_misshapen_commands_are_refused_before_anything_changes(kw, match):
    e = G1WholeBody(num_envs=2, seed=1)
    e.reset()
    before = (e.command.copy(), e.torso_command.copy(), e.sim.qpos.copy(), e.elapsed.copy())
    with pytest.raises(UserError, match=match):
        e.set_commands(**kw, **({"torso": [0.0, 0.0, 0.0, 0.7]} if "velocity" in kw else {}))
    # (a valid torso command beside a bad velocity: neither is taken)
    after = (e.command, e.torso_command, e.sim.qpos, e.elapsed)
    for b, a in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not e.external.any()
    e.close()


@pytest.fixture(scope="module")
def prior_env():
    e = make(
        "g1-wholebody", num_envs=2, seed=0, options=("posture_prior=true", "push.enabled=false")
    )
    e.reset()
    return e


def test_the_posture_prior_lowers_the_pelvis_with_flat_feet_under_the_hips(prior_env):
    """Each row of the crouch table, posed on a fixed upright pelvis: the sole is as much
    higher against the pelvis as the row's drop, flat, and as far forward as standing."""
    import mujoco

    env = prior_env
    r, m = env.robot, env.robot.model
    d = mujoco.MjData(m)
    table = env.crouch
    assert table[0].tolist() == [0.0, 0.0, 0.0, 0.0] and table[-1, 0] > 0.15
    assert np.all(np.diff(table[:, 0]) > 0)  # more knee, lower pelvis
    ankle = r.joint_names.index("left_ankle_pitch_joint")
    assert r.default_joints[ankle] + table[-1, 3] >= r.joint_low[ankle]  # within the limit
    site = m.site("left_foot").id

    def sole(offsets):
        d.qpos[:] = r.default_qpos
        d.qpos[r.qpos_adr] += offsets
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[site] - d.qpos[:3], d.site_xmat[site].reshape(3, 3)

    (x0, _, z0), _ = sole(np.zeros(len(r.joint_names)))
    for drop in (0.05, 0.12):
        env.torso_command[:] = (0.0, 0.0, 0.0, env.cfg.command_height[1] - drop)
        offsets = env.posture_offsets()
        np.testing.assert_array_equal(offsets[0], offsets[1])
        (x, _, z), rot = sole(offsets[0])
        assert z - z0 == pytest.approx(drop, abs=2e-3)  # the table is interpolated
        assert x == pytest.approx(x0, abs=2e-3)
        np.testing.assert_allclose(rot[:, 2], (0.0, 0.0, 1.0), atol=1e-6)  # flat sole
    env.torso_command[:] = (0.1, 0.2, -0.3, env.cfg.command_height[1])  # upright: no crouch
    offsets = env.posture_offsets()
    legs = [r.joint_names.index(f"{s}_knee_joint") for s in ("left", "right")]
    np.testing.assert_array_equal(offsets[:, legs], 0.0)
    waist = [r.joint_names.index(f"waist_{j}_joint") for j in ("roll", "pitch", "yaw")]
    np.testing.assert_allclose(offsets[:, waist], [[0.1, 0.2, -0.3]] * 2)


def test_the_posture_prior_crouches_the_pd_loop_and_names_itself_in_the_spec(prior_env):
    """Zero actions, a height command 14 cm below standing: the PD loop alone brings the
    pelvis down with the prior and keeps it up without; the spec says which."""
    plain = make("g1-wholebody", num_envs=2, seed=0, options=("push.enabled=false",))
    heights = []
    for env in (prior_env, plain):
        env.reset()
        env.set_commands(velocity=[0.0, 0.0, 0.0], torso=[0.0, 0.0, 0.0, 0.64])
        for _ in range(25):  # 0.5 s
            env.step(np.zeros((2, 15)))
        heights.append(env.sim.qpos[:, 2].mean())
    assert heights[1] - heights[0] > 0.06
    assert prior_env.spec.action_space.reference == "posture_prior=true"
    assert plain.spec.action_space.reference == ""


def test_the_prior_without_the_waist_bends_the_legs_only_and_says_so(prior_env):
    """``posture_waist=false``: the same legs, the waist at its default whatever the torso
    command, and a reference that differs from the full prior's (a policy of one is refused
    by the other)."""
    from physiflow.utils.loaders import check_actions

    legs_only = make(
        "g1-wholebody", num_envs=2, seed=0, options=("posture_prior=true", "posture_waist=false")
    )
    r = legs_only.robot
    waist = [r.joint_names.index(f"waist_{j}_joint") for j in ("roll", "pitch", "yaw")]
    for env in (prior_env, legs_only):
        env.torso_command[:] = (0.1, 0.2, -0.3, 0.66)
    full, legs = prior_env.posture_offsets(), legs_only.posture_offsets()
    np.testing.assert_array_equal(legs[:, waist], 0.0)
    np.testing.assert_allclose(full[:, waist], [[0.1, 0.2, -0.3]] * 2)
    others = np.setdiff1d(np.arange(len(r.joint_names)), waist)
    np.testing.assert_array_equal(legs[:, others], full[:, others])
    assert np.abs(legs).max() > 0.3  # the knees bend
    reference = legs_only.spec.action_space.reference
    assert reference == "posture_prior=true posture_waist=false"
    with pytest.raises(UserError, match="posture_prior=true posture_waist=false"):
        check_actions(prior_env.spec, "g1-wholebody", 15, "policy", reference)
    assert (
        make("g1-wholebody", options=tuple(reference.split())).spec.action_space.reference
        == reference
    )


def test_a_policy_trained_without_the_prior_is_refused_where_it_is_on(prior_env):
    from physiflow.utils.loaders import check_actions

    plain = make("g1-wholebody", num_envs=1)
    check_actions(plain.spec, "g1-wholebody", 15, "policy")  # the same meaning: fine
    check_actions(prior_env.spec, "g1-wholebody", 15, "policy", "posture_prior=true")
    with pytest.raises(UserError, match="trained without a task option .* has --env-option "):
        check_actions(prior_env.spec, "g1-wholebody", 15, "policy")
    with pytest.raises(UserError, match="trained with --env-option posture_prior=true .* pass"):
        check_actions(plain.spec, "g1-wholebody", 15, "policy", "posture_prior=true")
