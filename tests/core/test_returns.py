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
    # Two steps, gamma = 0.5, lambda = 0.5, no episode end, bootstrap V(s_2) = 4.
    r, v = T([1.0, 1.0]), T([2.0, 3.0])
    nv = T([3.0, 4.0])
    no = T([False, False])
    adv = gae(r, v, nv, no, no, 0.5, 0.5)
    d1 = 1.0 + 0.5 * 4.0 - 3.0  # 0
    d0 = 1.0 + 0.5 * 3.0 - 2.0  # 0.5
    assert adv.tolist() == pytest.approx([d0 + 0.25 * d1, d1])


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
