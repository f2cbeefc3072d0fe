"""Returns, TD and GAE against numbers worked out by hand and against the text's identities."""

import pytest
import torch

from physiflow.core import discounted_returns, gae, td_error, td_target

T = torch.tensor


def test_discounted_return_by_hand():
    # gamma = 0.5, rewards 1, 2, 4: G_2 = 4, G_1 = 2 + 0.5*4 = 4, G_0 = 1 + 0.5*4 = 3.
    g = discounted_returns(T([1.0, 2.0, 4.0]), T([False, False, True]), 0.5)
    assert g.tolist() == [3.0, 4.0, 4.0]


def test_discounted_return_restarts_at_episode_boundary():
    # Episode 1: rewards 1, 1 (ends at t=1); episode 2: rewards 2, 2 with bootstrap 10.
    g = discounted_returns(T([1.0, 1.0, 2.0, 2.0]), T([False, True, False, False]), 0.9, 10.0)
    assert g[1].item() == pytest.approx(1.0)
    assert g[0].item() == pytest.approx(1.0 + 0.9 * 1.0)
    assert g[3].item() == pytest.approx(2.0 + 0.9 * 10.0)
    assert g[2].item() == pytest.approx(2.0 + 0.9 * (2.0 + 0.9 * 10.0))


def test_td_target_and_error_by_hand():
    # R = 1, gamma = 0.9, V(s') = 2, V(s) = 0.5: target 2.8, error 2.3; terminal: target 1.
    assert td_target(T(1.0), T(2.0), T(False), 0.9).item() == pytest.approx(2.8)
    assert td_error(T(1.0), T(0.5), T(2.0), T(False), 0.9).item() == pytest.approx(2.3)
    assert td_target(T(1.0), T(2.0), T(True), 0.9).item() == pytest.approx(1.0)


def test_gae_by_hand():
    # Three steps, gamma = 0.5, lambda = 0.75 (gamma * lambda = 0.375, distinct from
    # gamma * lambda^2 = 0.28125 and gamma^2 * lambda = 0.1875), no episode end,
    # V = 1, 2, 3 and bootstrap V(s_3) = 6; every reward 1.
    #   delta_2 = 1 + 0.5 * 6 - 3 = 1
    #   delta_1 = 1 + 0.5 * 3 - 2 = 0.5
    #   delta_0 = 1 + 0.5 * 2 - 1 = 1
    #   A_2 = 1
    #   A_1 = 0.5 + 0.375 * 1 = 0.875
    #   A_0 = 1 + 0.375 * 0.875 = 1.328125
    r, v = T([1.0, 1.0, 1.0]), T([1.0, 2.0, 3.0])
    nv = T([2.0, 3.0, 6.0])
    no = T([False, False, False])
    adv = gae(r, v, nv, no, no, 0.5, 0.75)
    assert adv.tolist() == pytest.approx([1.328125, 0.875, 1.0])


def test_gae_by_hand_over_parallel_envs():
    # [T = 2, N = 2], gamma = 0.5, lambda = 0.5: env 0 runs on, env 1 falls after step 0.
    #   env 0: delta = (1 + 0.5 * 4 - 2, 1 + 0.5 * 8 - 4) = (1, 1); A = (1 + 0.25 * 1, 1)
    #   env 1: delta_0 = 2 - 2 = 0 (a fall: V(s_1) = 4 is not used), delta_1 = 3 + 0.5 * 2 - 1
    #          = 3; A_1 = 3 and A_0 = 0 (nothing crosses the fall; leaking would give 0.75)
    r = T([[1.0, 2.0], [1.0, 3.0]])
    v = T([[2.0, 2.0], [4.0, 1.0]])
    nv = T([[4.0, 4.0], [8.0, 2.0]])
    term = T([[False, True], [False, False]])
    adv = gae(r, v, nv, term, torch.zeros_like(term), 0.5, 0.5)
    torch.testing.assert_close(adv, T([[1.25, 0.0], [1.0, 3.0]]))


def test_gae_termination_does_not_bootstrap_but_truncation_does():
    r, v = T([1.0]), T([0.0])
    final_value = T([5.0])
    term = gae(r, v, final_value, T([True]), T([False]), 0.9, 0.95)
    trunc = gae(r, v, final_value, T([False]), T([True]), 0.9, 0.95)
    assert term.item() == pytest.approx(1.0)
    assert trunc.item() == pytest.approx(1.0 + 0.9 * 5.0)


def test_gae_does_not_leak_across_episodes():
    # Advantage at t=0 must not include the delta of the next episode at t=1.
    r, v = T([1.0, 100.0]), T([0.0, 0.0])
    nv = T([7.0, 0.0])
    adv = gae(r, v, nv, T([False, False]), T([True, False]), 0.9, 1.0)
    assert adv[0].item() == pytest.approx(1.0 + 0.9 * 7.0)


def _random_rollout(seed: int, steps: int = 40, envs: int = 3):
    g = torch.Generator().manual_seed(seed)
    rewards = torch.randn(steps, envs, generator=g)
    values = torch.randn(steps, envs, generator=g)
    last = torch.randn(envs, generator=g)
    terminated = torch.rand(steps, envs, generator=g) < 0.1
    return rewards, values, last, terminated


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_lambda_one_is_monte_carlo_return_minus_value(seed):
    rewards, values, last, terminated = _random_rollout(seed)
    next_values = torch.cat([values[1:], last[None]])
    no_trunc = torch.zeros_like(terminated)
    adv = gae(rewards, values, next_values, terminated, no_trunc, 0.97, 1.0)
    mc = discounted_returns(rewards, terminated, 0.97, bootstrap=last)
    torch.testing.assert_close(adv, mc - values, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gae_lambda_zero_is_td_error(seed):
    rewards, values, last, terminated = _random_rollout(seed)
    next_values = torch.cat([values[1:], last[None]])
    no_trunc = torch.zeros_like(terminated)
    adv = gae(rewards, values, next_values, terminated, no_trunc, 0.97, 0.0)
    torch.testing.assert_close(adv, td_error(rewards, values, next_values, terminated, 0.97))
