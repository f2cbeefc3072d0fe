"""The Bellman equations on a small tabular MDP (text §3.1.1).

These exist to make the text's identities checkable with numbers:
V^pi(s) = E_{a~pi}[Q^pi(s, a)] and Q^pi(s, a) = E_{s'~P}[R(s, a, s') + gamma V^pi(s')].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TabularMDP:
    """P[s, a, s'] transition probabilities, R[s, a, s'] rewards, gamma the discount."""

    P: np.ndarray
    R: np.ndarray
    gamma: float

    def __post_init__(self) -> None:
        if self.P.ndim != 3 or self.P.shape != self.R.shape:
            raise ValueError(f"P and R must both be [S, A, S], got {self.P.shape}, {self.R.shape}")
        if not np.allclose(self.P.sum(-1), 1.0):
            raise ValueError("each P[s, a, :] must sum to 1")
        if not 0.0 <= self.gamma <= 1.0:
            raise ValueError(f"gamma must lie in [0, 1], got {self.gamma}")

    @property
    def num_states(self) -> int:
        return self.P.shape[0]

    @property
    def num_actions(self) -> int:
        return self.P.shape[1]


def q_from_v(mdp: TabularMDP, v: np.ndarray) -> np.ndarray:
    """Q(s, a) = sum_{s'} P(s'|s, a) [R(s, a, s') + gamma V(s')]."""
    return np.einsum("ijk,ijk->ij", mdp.P, mdp.R + mdp.gamma * v[None, None, :])


def v_from_q(policy: np.ndarray, q: np.ndarray) -> np.ndarray:
    """V(s) = sum_a pi(a|s) Q(s, a); ``policy`` is [S, A] with rows summing to 1."""
    return (policy * q).sum(-1)


def policy_evaluation(
    mdp: TabularMDP, policy: np.ndarray, tol: float = 1e-10, max_iters: int = 100_000
) -> np.ndarray:
    """Iterative policy evaluation: repeat the Bellman expectation backup
    V(s) <- E_pi[R_{t+1} + gamma V(S_{t+1}) | S_t = s] until it stops changing."""
    v = np.zeros(mdp.num_states)
    for _ in range(max_iters):
        v_new = v_from_q(policy, q_from_v(mdp, v))
        if np.max(np.abs(v_new - v)) < tol:
            return v_new
        v = v_new
    raise RuntimeError(f"policy evaluation did not converge in {max_iters} iterations")


def td0_update(
    v: np.ndarray, s: int, reward: float, s_next: int, done: bool, alpha: float, gamma: float
) -> np.ndarray:
    """TD(0): V(s) <- V(s) + alpha [R + gamma V(s') - V(s)]; returns the updated copy."""
    v = v.copy()
    target = reward + (0.0 if done else gamma * v[s_next])
    v[s] += alpha * (target - v[s])
    return v


def td_q_update(
    q: np.ndarray,
    v: np.ndarray,
    s: int,
    a: int,
    reward: float,
    s_next: int,
    done: bool,
    alpha: float,
    gamma: float,
) -> np.ndarray:
    """The text's Q update: Q(s_t, a_t) <- Q(s_t, a_t) + alpha [R_{t+1} + gamma V(s_{t+1}) - Q]."""
    q = q.copy()
    target = reward + (0.0 if done else gamma * v[s_next])
    q[s, a] += alpha * (target - q[s, a])
    return q
