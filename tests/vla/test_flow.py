"""Flow matching by hand: which way Euler runs in tau, and what the flow loss regresses on.

The text's convention: tau = 0 is noise w, tau = 1 the action chunk a, a^tau = tau a + (1 - tau) w,
target u = a - w. A field that ignores tau cannot tell the direction of integration, and a loss
checked only for being finite cannot tell u = a - w from w - a; these tests can.
"""

import pytest
import torch

from physiflow.vla.flow import euler
from physiflow.vla.model import VLA
from tests.vla.test_vla import _tiny


def _tau_field(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    return tau.view(-1, *([1] * (x.dim() - 1))).expand_as(x)


def test_euler_runs_tau_from_zero_to_one():
    # v(x, tau) = tau, K = 10: x_K = x_0 + (1/10) * (0 + 0.1 + ... + 0.9) = x_0 + 0.1 * 4.5
    # = x_0 + 0.45 (left Riemann sum of the integral 1/2). Running tau from 1 down to 0.1
    # would give 0.1 * 5.5 = 0.55.
    noise = torch.zeros(2, 3, 1, dtype=torch.float64)
    seen = []

    def field(x, tau):
        seen.append(tau.tolist())
        return _tau_field(x, tau)

    out = euler(field, noise, steps=10)
    torch.testing.assert_close(out, torch.full_like(noise, 0.45))
    assert [t[0] for t in seen] == pytest.approx([k / 10 for k in range(10)])
    assert all(t[0] == t[1] for t in seen)  # one tau for every chunk of the batch


def test_euler_steps_from_the_current_point():
    # v(x, tau) = x, K = 10: each step multiplies by 1 + 1/10, so x_K = 1.1^10 x_0
    # = 2.5937424601 x_0 (the continuous flow would give e x_0).
    noise = torch.tensor([[[1.0], [-2.0]]], dtype=torch.float64)
    out = euler(lambda x, tau: x, noise, steps=10)
    torch.testing.assert_close(out, 2.5937424601 * noise)


def test_euler_follows_the_straight_path_to_the_action():
    # The conditional field of a^tau = tau a + (1 - tau) w is v(x, tau) = (a - x) / (1 - tau):
    # at x = a^tau it equals a - w, so from x_0 = w every step lands on the path,
    # x_k = (k/K) a + (1 - k/K) w, and x_K = a. It divides by 1 - tau, so tau = 1 must never be
    # evaluated (a sampler starting at tau = 1 returns inf/nan).
    g = torch.Generator().manual_seed(0)
    a = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    w = torch.randn(3, 4, 2, generator=g, dtype=torch.float64)
    out = euler(lambda x, tau: (a - x) / (1.0 - _tau_field(x, tau)), w, steps=10)
    torch.testing.assert_close(out, a)


def _tiny_flow_model() -> VLA:
    return _tiny("flow")


def _batch(b: int = 3) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {
        "image": torch.rand(b, 3, 16, 16, generator=g),
        "lang": torch.randn(b, 4, 8, generator=g),
        "lang_mask": torch.ones(b, 4, dtype=torch.bool),
        "state": torch.randn(b, 5, generator=g),
        "actions": torch.randn(b, 4, 3, generator=g, dtype=torch.float64),
    }


@pytest.mark.parametrize("offset", [0.0, 1.0])
def test_flow_loss_regresses_on_action_minus_noise(monkeypatch, offset):
    # Replace the expert by the exact field of the straight path plus a constant:
    # v(a^tau, tau) = (a - a^tau) / (1 - tau) + c = a - w + c. Against u = a - w the loss is
    # mean(c^2) = c^2: 0 for c = 0 and 1 for c = 1, whatever noise and tau were drawn. Against a
    # flipped target u = w - a it would be mean((2 (a - w) + c)^2), about 8 + c^2 for unit
    # Gaussian a and w.
    model = _tiny_flow_model()
    batch = _batch()
    a = batch["actions"]

    def exact_velocity(kvs, keep, x_tau, tau, mask=None):
        return (a - x_tau) / (1.0 - _tau_field(x_tau, tau)) + offset

    monkeypatch.setattr(model, "velocity", exact_velocity)
    out = model.loss(batch, generator=torch.Generator().manual_seed(2))
    assert out["flow"].item() == pytest.approx(offset**2, abs=1e-6)
