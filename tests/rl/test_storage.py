"""Rollout storage and the runner's time-limit bootstrap, against numbers worked out by hand.

A time-limit truncation is not a fall: the state the episode was cut in still has a value, so
its step is bootstrapped with r + gamma V(s_final), where s_final is the true last observation
of the old episode (the env has already replaced it by the next episode's first one).
"""

import dataclasses

import numpy as np
import pytest
import torch

from physiflow.envs import register, registered
from physiflow.envs.cartpole import CartPole
from physiflow.rl.config import preset
from physiflow.rl.runner import PPORunner
from physiflow.rl.storage import RolloutStorage

T = torch.tensor


def _storage(num_steps: int, num_envs: int) -> RolloutStorage:
    return RolloutStorage(num_steps, num_envs, {"policy": (1,)}, (), True, torch.device("cpu"))


def _fill(s: RolloutStorage, rewards, values, terminated, truncated) -> None:
    for t in range(len(rewards)):
        n = len(rewards[t])
        s.add(
            {"policy": torch.zeros(n, 1)},
            torch.zeros(n, dtype=torch.long),
            torch.zeros(n),
            T(values[t]),
            T(rewards[t]),
            T(terminated[t]),
            T(truncated[t]),
        )


def test_gae_in_storage_bootstraps_a_truncation_with_the_final_value():
    # gamma = 0.5, lambda = 0.5 (gamma * lambda = 0.25), rewards all 1, V(s_3) = 8 for both envs.
    # env 0: cut by the time limit after step 0, V(s_final) = 6; V = 2, 2, 4.
    #   delta_2 = 1 + 0.5 * 8 - 4 = 1, delta_1 = 1 + 0.5 * 4 - 2 = 1,
    #   delta_0 = 1 + 0.5 * 6 - 2 = 2 (the final value, not V(s_1) = 2 of the next episode)
    #   A = (2, 1 + 0.25 * 1, 1) = (2, 1.25, 1): nothing flows back across the cut
    #   R = A + V = (4, 3.25, 5)
    # env 1: falls after step 1 (nothing bootstrapped); V = 2, 4, 4.
    #   delta_2 = 1, delta_1 = 1 - 4 = -3, delta_0 = 1 + 0.5 * 4 - 2 = 1
    #   A = (1 + 0.25 * -3, -3, 1) = (0.25, -3, 1), R = (2.25, 1, 5)
    s = _storage(3, 2)
    _fill(
        s,
        rewards=[[1.0, 1.0]] * 3,
        values=[[2.0, 2.0], [2.0, 4.0], [4.0, 4.0]],
        terminated=[[False, False], [False, True], [False, False]],
        truncated=[[True, False], [False, False], [False, False]],
    )
    s.bootstrap[0, 0] = 6.0  # V(s_final), as the runner stores it
    s.compute_gae(T([8.0, 8.0]), gamma=0.5, lam=0.5)
    torch.testing.assert_close(s.advantages, T([[2.0, 0.25], [1.25, -3.0], [1.0, 1.0]]))
    torch.testing.assert_close(s.returns, T([[4.0, 2.25], [3.25, 1.0], [5.0, 5.0]]))


def test_mc_returns_in_storage_are_normalised_discounted_sums():
    # gamma = 0.5, rewards 2, 1.5, 1 of one episode: G_2 = 1, G_1 = 1.5 + 0.5 * 1 = 2,
    # G_0 = 2 + 0.5 * 2 = 3. Mean 2, sample std sqrt((1 + 0 + 1) / 2) = 1: normalised (1, 0, -1).
    s = _storage(3, 1)
    _fill(
        s,
        rewards=[[2.0], [1.5], [1.0]],
        values=[[0.0]] * 3,
        terminated=[[False], [False], [True]],
        truncated=[[False]] * 3,
    )
    s.compute_mc_returns(gamma=0.5)
    torch.testing.assert_close(s.returns[:, 0], T([1.0, 0.0, -1.0]), atol=1e-6, rtol=0)
    s.compute_mc_returns(gamma=0.5, normalize=False)
    torch.testing.assert_close(s.returns[:, 0], T([3.0, 2.0, 1.0]))


SHORT_CARTPOLE = "CartPole-v1 cut at 3 steps (tests)"


def _short_cartpole(num_envs: int = 1, seed: int = 0, **kwargs) -> CartPole:
    return CartPole(num_envs=num_envs, seed=seed, max_episode_steps=3)


def test_runner_values_the_true_last_observation_of_a_truncated_episode(tmp_path):
    # Episodes are cut after 3 steps (CartPole cannot fall that fast from |angle| <= 0.05), so
    # every env is truncated at rollout step t = 2. Replaying the rollout's actions in a copy
    # of the env without the time limit gives the observation the episode was cut in; the
    # runner must bootstrap step 2 with V of that observation, not of the reset one that the
    # env returned in its place, and then R_2 = 1 + gamma V(s_final) (the GAE sum stops there).
    if SHORT_CARTPOLE not in registered():
        register(SHORT_CARTPOLE, _short_cartpole)
    base = preset("debug", "CartPole-v1")
    cfg = dataclasses.replace(base, env=SHORT_CARTPOLE, out=tmp_path)
    runner = PPORunner(cfg, tmp_path)
    try:
        runner._rollout()
        s, n = runner.storage, cfg.ppo.num_envs
        assert s.truncated[2].all() and not s.truncated[:2].any() and not s.terminated[:3].any()

        replay = CartPole(num_envs=n, seed=cfg.seed, max_episode_steps=1000)
        obs = replay.reset()["policy"]
        for t in range(3):
            np.testing.assert_array_equal(s.obs["policy"][t].numpy(), obs)  # same episode
            obs = replay.step(s.actions[t].numpy())[0]["policy"]
        final = {"policy": torch.from_numpy(obs)}
        reset = {"policy": s.obs["policy"][3]}
        assert not torch.equal(final["policy"], reset["policy"])

        with torch.no_grad():
            v_final = runner.model.value(runner.model.normalize(final))
            v_reset = runner.model.value(runner.model.normalize(reset))
        assert (v_final - v_reset).abs().min() > 1e-4  # the two candidates are told apart
        torch.testing.assert_close(s.bootstrap[2], v_final)
        torch.testing.assert_close(s.returns[2], 1.0 + cfg.ppo.gamma * v_final)
    finally:
        runner.close()


@pytest.mark.parametrize("steps", [1, 2])
def test_a_cut_at_the_last_step_uses_the_final_value_not_the_next_observation(steps):
    # One env, cut after every step, V = 0, final values 10: each R_t = 1 + 0.5 * 10 = 6, also
    # at the rollout's last step, where V(s_T) = 100 of the next episode's first observation
    # would give 1 + 0.5 * 100 = 51.
    s = _storage(steps, 1)
    _fill(s, [[1.0]] * steps, [[0.0]] * steps, [[False]] * steps, [[True]] * steps)
    s.bootstrap[:steps] = 10.0
    s.compute_gae(T([100.0]), gamma=0.5, lam=1.0)
    torch.testing.assert_close(s.returns[:steps, 0], torch.full((steps,), 6.0))
