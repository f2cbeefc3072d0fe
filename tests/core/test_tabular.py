"""Bellman identities on a small MDP, checked numerically (text §3.1.1)."""

import numpy as np
import pytest

from physiflow.core import (
    TabularMDP,
    policy_evaluation,
    q_from_v,
    td0_update,
    td_q_update,
    v_from_q,
)


def two_state_mdp(gamma=0.9):
    # s0 --a0--> s0 reward 1; s0 --a1--> s1 reward 0; s1 --any--> s0 w.p. 0.5 reward 2, else s1.
    P = np.zeros((2, 2, 2))
    R = np.zeros((2, 2, 2))
    P[0, 0, 0] = 1.0
    R[0, 0, 0] = 1.0
    P[0, 1, 1] = 1.0
    P[1, :, 0] = 0.5
    P[1, :, 1] = 0.5
    R[1, :, 0] = 2.0
    return TabularMDP(P, R, gamma)


def test_policy_evaluation_matches_linear_solve():
    mdp = two_state_mdp()
    pi = np.array([[0.3, 0.7], [0.5, 0.5]])
    v = policy_evaluation(mdp, pi)
    # Solve V = r_pi + gamma P_pi V directly.
    p_pi = np.einsum("sa,sak->sk", pi, mdp.P)
    r_pi = np.einsum("sa,sak,sak->s", pi, mdp.P, mdp.R)
    expected = np.linalg.solve(np.eye(2) - mdp.gamma * p_pi, r_pi)
    np.testing.assert_allclose(v, expected, atol=1e-8)


def test_bellman_identities():
    mdp = two_state_mdp()
    pi = np.array([[0.3, 0.7], [0.5, 0.5]])
    v = policy_evaluation(mdp, pi)
    q = q_from_v(mdp, v)
    np.testing.assert_allclose(v_from_q(pi, q), v, atol=1e-8)  # V = E_pi[Q]
    # Q(s0, a0) = 1 + gamma V(s0) by hand.
    assert q[0, 0] == pytest.approx(1.0 + 0.9 * v[0])


def test_td_updates_by_hand():
    v = np.array([1.0, 2.0])
    out = td0_update(v, s=0, reward=1.0, s_next=1, done=False, alpha=0.5, gamma=0.9)
    assert out[0] == pytest.approx(1.0 + 0.5 * (1.0 + 1.8 - 1.0))
    q = np.zeros((2, 2))
    q2 = td_q_update(q, v, s=1, a=0, reward=2.0, s_next=0, done=False, alpha=0.1, gamma=0.9)
    assert q2[1, 0] == pytest.approx(0.1 * (2.0 + 0.9 * 1.0))
    assert q[1, 0] == 0.0  # pure: input untouched


def test_sampled_td_learning_converges_to_v_pi():
    mdp = two_state_mdp()
    pi = np.array([[0.3, 0.7], [0.5, 0.5]])
    v_true = policy_evaluation(mdp, pi)
    q_true = q_from_v(mdp, v_true)
    rng = np.random.default_rng(0)
    v = np.zeros(2)
    q = np.zeros((2, 2))
    s = 0
    for k in range(100_000):
        alpha = 0.05 if k < 70_000 else 0.005
        a = rng.choice(2, p=pi[s])
        s_next = rng.choice(2, p=mdp.P[s, a])
        r = mdp.R[s, a, s_next]
        v = td0_update(v, s, r, s_next, False, alpha, mdp.gamma)
        q = td_q_update(q, v, s, a, r, s_next, False, alpha, mdp.gamma)
        s = s_next
    np.testing.assert_allclose(v, v_true, rtol=0.05)
    np.testing.assert_allclose(q, q_true, rtol=0.05)


def test_invalid_mdp_rejected():
    with pytest.raises(ValueError, match="sum to 1"):
        TabularMDP(np.zeros((1, 1, 1)), np.zeros((1, 1, 1)), 0.9)
