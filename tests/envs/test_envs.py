"""The batched env contract: CartPole matches Gymnasium, autoreset, registry, adapter."""

import gymnasium as gym
import numpy as np
import pytest

from physiflow.envs import BatchedEnv, make, registered
from physiflow.envs.cartpole import CartPole
from physiflow.errors import UserError


def test_cartpole_matches_gymnasium_step_for_step():
    ref = gym.make("CartPole-v1").unwrapped
    env = CartPole(num_envs=1, seed=0)
    rng = np.random.default_rng(1)
    for episode in range(5):
        env.reset(seed=episode)
        ref.reset()
        ref.state = env.state[0].copy()
        for _ in range(500):
            a = int(rng.integers(2))
            ref_obs, ref_r, ref_term, _, _ = ref.step(a)
            obs, r, term, trunc, info = env.step(np.array([a]))
            got = info["final_obs"]["policy"][0] if (term[0] or trunc[0]) else obs["policy"][0]
            np.testing.assert_allclose(got, ref_obs, rtol=1e-6, atol=1e-6)
            assert r[0] == ref_r
            assert bool(term[0]) == ref_term
            if ref_term:
                break


def test_cartpole_autoreset_and_time_limit():
    env = CartPole(num_envs=3, seed=0, max_episode_steps=5)
    env.reset()
    for _t in range(5):
        obs, r, term, trunc, info = env.step(np.zeros(3, dtype=np.int64))
    # Pushing left for 5 steps does not topple the pole: all three hit the time limit.
    assert trunc.all() and not term.any()
    assert "final_obs" in info
    assert (np.abs(obs["policy"]) <= 0.05).all()  # fresh episodes
    assert (env.elapsed == 0).all()


def test_cartpole_state_roundtrip():
    a, b = CartPole(num_envs=2, seed=3), CartPole(num_envs=2, seed=99)
    a.reset()
    for _ in range(10):
        a.step(np.ones(2, dtype=np.int64))
    b.load_state_dict(a.state_dict())
    for _ in range(50):
        oa = a.step(np.ones(2, dtype=np.int64))[0]["policy"]
        ob = b.step(np.ones(2, dtype=np.int64))[0]["policy"]
        np.testing.assert_array_equal(oa, ob)


def test_cartpole_render_is_rgb():
    env = CartPole(num_envs=1)
    env.reset()
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8


@pytest.mark.parametrize("name", registered())
def test_every_registered_env_steps(name):
    env = make(name, num_envs=2, seed=0)
    assert isinstance(env, BatchedEnv)
    obs = env.reset()
    for group, shape in env.spec.obs_shapes.items():
        assert obs[group].shape == (2, *shape)
    space = env.spec.action_space
    for _ in range(3):
        if space.kind == "discrete":
            action = np.zeros(2, dtype=np.int64)
        else:
            action = np.zeros((2, *space.shape), dtype=np.float32)
        obs, r, term, trunc, info = env.step(action)
        assert r.shape == term.shape == trunc.shape == (2,)
    env.close()


def test_gymnasium_adapter_continuous_and_truncation():
    env = make("Pendulum-v1", num_envs=2, seed=0)
    assert env.spec.action_space.kind == "continuous"
    assert env.spec.max_episode_steps == 200
    env.reset()
    for _t in range(200):
        obs, r, term, trunc, info = env.step(np.full((2, 1), 5.0, dtype=np.float32))
    assert trunc.all() and not term.any()
    assert info["final_obs"]["policy"].shape == (2, 3)


def test_gymnasium_adapter_refuses_nan_actions():
    env = make("Pendulum-v1", num_envs=2, seed=0)
    env.reset()
    for _ in range(3):
        env.step(np.zeros((2, 1)))
    with pytest.raises(UserError, match="action for env 1 at episode step 3 is nan"):
        env.step(np.array([[0.0], [np.nan]]))
    with pytest.raises(UserError, match=r"action has shape \(2, 2\), expected \(2, 1\)"):
        env.step(np.zeros((2, 2)))


def test_unknown_env_is_a_user_error():
    with pytest.raises(UserError, match="unknown env id 'NoSuchEnv-v0'"):
        make("NoSuchEnv-v0")
