"""The policy-gradient objectives and the text's "two-way safety lock"."""

import pytest
import torch

from physiflow.core import (
    clipped_surrogate,
    importance_ratio,
    reinforce_surrogate,
    value_loss,
)


def test_importance_ratio():
    r = importance_ratio(torch.log(torch.tensor([0.3])), torch.log(torch.tensor([0.6])))
    assert r.item() == pytest.approx(0.5)


def _clip_grad(ratio_value: float, advantage: float, eps: float = 0.2) -> float:
    ratio = torch.tensor([ratio_value], requires_grad=True)
    clipped_surrogate(ratio, torch.tensor([advantage]), eps).backward()
    return ratio.grad.item()


def test_clip_value_by_hand():
    # r = 1.5, A = 2, eps = 0.2: min(3.0, 1.2 * 2) = 2.4; r = 0.5, A = -2: min(-1, -1.6) = -1.6.
    assert clipped_surrogate(torch.tensor([1.5]), torch.tensor([2.0]), 0.2).item() == pytest.approx(
        2.4
    )
    assert clipped_surrogate(
        torch.tensor([0.5]), torch.tensor([-2.0]), 0.2
    ).item() == pytest.approx(-1.6)


def test_positive_advantage_locks_above_one_plus_eps():
    assert _clip_grad(1.3, 1.0) == 0.0  # no more push up once r > 1 + eps
    assert _clip_grad(1.1, 1.0) == pytest.approx(1.0)  # inside: gradient A
    assert _clip_grad(0.5, 1.0) == pytest.approx(1.0)  # below: still pushed back up


def test_negative_advantage_locks_below_one_minus_eps():
    assert _clip_grad(0.7, -1.0) == 0.0  # no more push down once r < 1 - eps
    assert _clip_grad(0.9, -1.0) == pytest.approx(-1.0)
    assert _clip_grad(1.5, -1.0) == pytest.approx(-1.0)  # above: still pulled back down


def test_reinforce_surrogate_gradient_is_score_times_return():
    logits = torch.zeros(2, requires_grad=True)
    log_p = torch.log_softmax(logits, -1)
    reinforce_surrogate(log_p[:1], torch.tensor([3.0])).backward()
    # d/dlogits log softmax(l)_0 = e_0 - p = [0.5, -0.5], times G = 3.
    assert logits.grad.tolist() == pytest.approx([1.5, -1.5])


def test_value_loss_and_its_clip():
    v, ret = torch.tensor([1.0, 3.0]), torch.tensor([2.0, 2.0])
    assert value_loss(v, ret).item() == pytest.approx(1.0)
    # Old value 0, eps 0.5: the clipped prediction is 0.5, error 1.5^2 > 1^2, so it counts.
    clipped = value_loss(torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([0.0]), 0.5)
    assert clipped.item() == pytest.approx(2.25)
