"""PPO's loss: its terms by hand, and what happens when a term or a layer has no closed form."""

import dataclasses

import pytest
import torch
from torch import nn

from physiflow.envs.base import ActionSpace
from physiflow.errors import UserError
from physiflow.rl import analytic
from physiflow.rl.config import PPOConfig
from physiflow.rl.models import ActorCritic, ModelSpec, _orthogonal
from physiflow.rl.ppo import PPO, LossInputs, LossTerm, ppo_loss_terms, total_loss
from physiflow.rl.storage import Batch, RolloutStorage

SPEC = ModelSpec(
    obs_shapes={"policy": (4,)}, action_space=ActionSpace("discrete", n=2), hidden_sizes=(16,)
)
CFG = PPOConfig(num_envs=4, num_steps=16, minibatch_size=64, epochs=2, lr_schedule="constant")


def _inputs(log_probs, old_log_probs, values, returns, advantages, entropy, **kw) -> LossInputs:
    n = len(log_probs)
    batch = Batch(
        obs={"policy": torch.zeros(n, 4)},
        actions=torch.zeros(n, dtype=torch.long),
        log_probs=old_log_probs,
        values=torch.zeros(n),
        advantages=advantages,
        returns=returns,
    )
    return LossInputs(
        batch=batch,
        actor_out=torch.zeros(n, 2),
        log_probs=log_probs,
        entropy=entropy,
        values=values,
        advantages=advantages,
        clip_eps=kw.pop("clip_eps", 0.2),
        old_values=kw.pop("old_values", None),
    )


def test_total_loss_by_hand_in_both_paths():
    """total = -L^CLIP + c_v L^VF - c_e H on two samples, with eps = 0.2, c_v = 0.5, c_e = 0.1.

    Sample 1: pi/pi_old = 0.55/0.5, r = 1.1 (inside [0.8, 1.2]), A = 2: min(2.2, 1.1 * 2) = 2.2.
    Sample 2: r = 0.25/0.5 = 0.5, A = -1: min(-0.5, 0.8 * -1) = -0.8, the clipped term.
    L^CLIP = (2.2 - 0.8) / 2 = 0.7.  V = (1, 0), R = (3, 1): L^VF = (4 + 1) / 2 = 2.5.
    H = (0.6, 0.4), mean 0.5.  total = -0.7 + 0.5 * 2.5 - 0.1 * 0.5 = 0.5.
    (A flipped sign gives 1.9, -2.0 or 0.6.)

    Derivatives: d/d log pi = -r A / n where the term is live, 0 where clipped: (-1.1, 0);
    d/dV = c_v 2 (V - R) / n = (-1, -0.5); d/dH = -c_e / n = (-0.05, -0.05).
    """
    cfg = dataclasses.replace(CFG, value_coef=0.5, entropy_coef=0.1)
    algo = PPO(ActorCritic(SPEC), cfg, None, 1, torch.Generator())
    terms, active = algo.terms, algo.active_terms()
    leaves = {
        "log_probs": torch.log(torch.tensor([0.55, 0.25])).requires_grad_(),
        "values": torch.tensor([1.0, 0.0], requires_grad=True),
        "entropy": torch.tensor([0.6, 0.4], requires_grad=True),
    }
    fixed = {
        "old_log_probs": torch.log(torch.tensor([0.5, 0.5])),
        "returns": torch.tensor([3.0, 1.0]),
        "advantages": torch.tensor([2.0, -1.0]),
    }
    expected_grads = {
        "log_probs": torch.tensor([-1.1, 0.0]),
        "values": torch.tensor([-1.0, -0.5]),
        "entropy": torch.tensor([-0.05, -0.05]),
    }

    # autograd: the terms' functions, summed by total_loss
    x = _inputs(**leaves, **fixed)
    loss = total_loss(active, {t.name: t.fn(x) for t in terms})
    assert loss.item() == pytest.approx(0.5)
    loss.backward()
    for name, leaf in leaves.items():
        torch.testing.assert_close(leaf.grad, expected_grads[name], msg=name)

    # the closed forms: the same value and derivatives
    x = _inputs(**{k: v.detach() for k, v in leaves.items()}, **fixed)
    values, grads = analytic.output_grads(terms, active, x)
    assert total_loss(active, values).item() == pytest.approx(0.5)
    assert grads.keys() == expected_grads.keys()
    for name, g in grads.items():
        torch.testing.assert_close(g, expected_grads[name], msg=name)


def test_closed_form_derivatives_by_hand():
    # L^CLIP: r = 0.5, 1.0, 1.5 with A = 1, -1, 1 and eps 0.2: the first keeps its gradient
    # (A > 0 and r below the range: the min takes the unclipped term), the second is inside,
    # the third is locked (A > 0, r > 1 + eps). dL/d log r = r A / n = 0.5/3, -1/3, 0.
    x = _inputs(
        log_probs=torch.log(torch.tensor([0.5, 1.0, 1.5])),
        old_log_probs=torch.zeros(3),
        values=torch.zeros(3),
        returns=torch.zeros(3),
        advantages=torch.tensor([1.0, -1.0, 1.0]),
        entropy=torch.zeros(3),
    )
    objective, grads = analytic.clipped_surrogate(x)
    # min(0.5, 0.8) + min(-1, -1) + min(1.5, 1.2) = 0.5 - 1 + 1.2, over 3
    assert objective.item() == pytest.approx(0.7 / 3)
    torch.testing.assert_close(grads["log_probs"], torch.tensor([0.5, -1.0, 0.0]) / 3)

    # L^VF: V = 1, R = 0 and V = 0, R = 1: 2 (V - R) / n = (1, -1). With old values 0.5 and
    # clip 0.2 the clipped values are 0.7 and 0.3, errors 0.7 < 1 both: the unclipped ones count.
    def vf(values, returns, old_values=None):
        n = len(values)
        zeros = torch.zeros(n)
        x = _inputs(zeros, zeros, values, returns, zeros, zeros, old_values=old_values)
        return analytic.value_loss(x)

    loss, grads = vf(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]))
    assert loss.item() == pytest.approx(1.0)
    torch.testing.assert_close(grads["values"], torch.tensor([1.0, -1.0]))
    _, grads = vf(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0]), torch.tensor([0.5, 0.5]))
    torch.testing.assert_close(grads["values"], torch.tensor([1.0, -1.0]))
    # V = 1 moved from V_old = 0 towards R = 2: the clipped value 0.2 errs more (1.8^2 > 1) and
    # is held at its bound, so no gradient.
    loss, grads = vf(torch.tensor([1.0]), torch.tensor([2.0]), torch.tensor([0.0]))
    assert loss.item() == pytest.approx(1.8**2)
    torch.testing.assert_close(grads["values"], torch.tensor([0.0]))


def test_closed_forms_match_autograd_on_random_batches():
    torch.manual_seed(0)
    n = 1000
    leaves = {
        "log_probs": torch.randn(n).requires_grad_(),
        "values": torch.randn(n).requires_grad_(),
        "entropy": torch.rand(n).requires_grad_(),
    }
    fixed = {"old_log_probs": torch.randn(n), "returns": torch.randn(n)}
    fixed["advantages"] = torch.randn(n)
    for old_values in (None, torch.randn(n)):
        cfg = dataclasses.replace(CFG, entropy_coef=0.01, clip_value=old_values is not None)
        terms = ppo_loss_terms(cfg, ActorCritic(SPEC))
        for term in terms:
            for leaf in leaves.values():
                leaf.grad = None
            x = _inputs(**leaves, **fixed, old_values=old_values)
            reference = term.fn(x)
            reference.backward()
            x = _inputs(
                **{k: v.detach() for k, v in leaves.items()}, **fixed, old_values=old_values
            )
            value, grads = term.closed_form(x)
            torch.testing.assert_close(value, reference.detach(), msg=term.name)
            for name, leaf in leaves.items():
                expected = torch.zeros(n) if leaf.grad is None else leaf.grad
                torch.testing.assert_close(grads.get(name, torch.zeros(n)), expected)


def _filled_storage(model: ActorCritic, seed: int = 0) -> tuple[RolloutStorage, dict]:
    gen = torch.Generator().manual_seed(seed)
    storage = RolloutStorage(16, 4, {"policy": (4,)}, (), True, torch.device("cpu"))
    with torch.no_grad():
        for _ in range(16):
            obs = {"policy": torch.randn(4, 4, generator=gen)}
            action, log_prob, value = model.act(obs)
            reward = torch.randn(4, generator=gen)
            done = torch.zeros(4, dtype=torch.bool)
            storage.add(obs, action, log_prob, value, reward, done, done)
    return storage, {"policy": torch.randn(4, 4, generator=gen)}


def _l2_term(weight: float) -> LossTerm:
    # an L2 penalty on the logits, with no closed form
    return LossTerm("actor_l2", weight, lambda x: (x.actor_out**2).mean())


def test_a_term_without_closed_form_trains_under_the_default_config():
    torch.manual_seed(0)
    model = ActorCritic(SPEC)
    _orthogonal(model.actor[-1], 3.0)  # logits of order 1, so the penalty has work to do
    storage, last_obs = _filled_storage(model)
    assert CFG.gradients == "auto"
    cfg = dataclasses.replace(CFG, lr=1e-2)
    algo = PPO(model, cfg, storage, 100, torch.Generator(), extra_terms=[_l2_term(2.0)])
    assert algo.closed_form is None
    assert algo.gradient_path == "autograd (loss term 'actor_l2' has no closed form)"

    # the term's gradient is in the parameters: with it, minus without it (the default loss,
    # by the closed form), is 2.0 times the penalty's own gradient
    algo.compute_returns(last_obs)
    mb = next(storage.minibatches(None, torch.Generator()))
    plain = PPO(model, cfg, storage, 100, torch.Generator())
    assert plain.closed_form is not None
    grads = []
    for a in (algo, plain):
        model.zero_grad(set_to_none=True)
        a._gradients(mb, 0.2, a.active_terms())
        grads.append([p.grad.clone() for p in model.actor.parameters()])
    model.zero_grad(set_to_none=True)
    (2.0 * (model.actor_output(mb.obs) ** 2).mean()).backward()
    for with_term, without, penalty in zip(*grads, model.actor.parameters(), strict=True):
        assert penalty.grad.abs().max() > 1e-3
        torch.testing.assert_close(with_term - without, penalty.grad, rtol=1e-4, atol=1e-6)

    first = algo.update()["loss/actor_l2"]
    for _ in range(10):
        last = algo.update()["loss/actor_l2"]
    assert first > 0.3 and last < 0.5 * first, (first, last)


def test_a_layer_without_closed_form_trains_under_the_default_config():
    torch.manual_seed(0)
    model = ActorCritic(SPEC)
    norm = nn.LayerNorm(16)
    model.actor.insert(1, norm)  # Linear, LayerNorm, Tanh, Linear
    with torch.no_grad():  # the forward pass goes through it: a zero gain makes every input
        norm.weight.zero_()  # look alike, so the logits are the same for all
        out = model.actor_output({"policy": torch.randn(5, 4)})
        assert torch.allclose(out, out[:1].expand(5, 2))
        norm.weight.fill_(1.0)
    storage, last_obs = _filled_storage(model)
    algo = PPO(model, dataclasses.replace(CFG, lr=1e-2), storage, 100, torch.Generator())
    assert algo.closed_form is None
    assert algo.gradient_path == "autograd (layer LayerNorm in the actor has no closed form)"
    algo.compute_returns(last_obs)
    before = norm.weight.detach().clone()
    first = algo.update()
    assert norm.weight.grad is not None and norm.weight.grad.abs().max() > 0
    for _ in range(5):
        last = algo.update()
    assert not torch.equal(norm.weight, before)
    # on a fixed rollout the policy's loss -L^CLIP falls from about 0 (r = 1, A centred)
    assert abs(first["loss/policy"]) < 0.01
    assert last["loss/policy"] < -0.03, last["loss/policy"]

    with pytest.raises(UserError, match="--gradients analytic: layer LayerNorm") as err:
        PPO(model, dataclasses.replace(CFG, gradients="analytic"), storage, 1, torch.Generator())
    assert "\n" not in str(err.value)


def test_the_closed_form_is_chosen_where_it_applies():
    model = ActorCritic(SPEC)
    auto = PPO(model, CFG, None, 1, torch.Generator())
    forced = PPO(model, dataclasses.replace(CFG, gradients="analytic"), None, 1, None)
    off = PPO(model, dataclasses.replace(CFG, gradients="autograd"), None, 1, None)
    assert auto.closed_form is not None and forced.closed_form is not None
    assert off.closed_form is None
    assert [a.gradient_path for a in (auto, forced, off)] == [
        "closed form (physiflow.rl.analytic)",
        "closed form (physiflow.rl.analytic)",
        "autograd",
    ]
    # the mirror loss has no closed form
    with_mirror = dataclasses.replace(CFG, symmetry_coef=0.5)
    reason = analytic.unsupported(model, ppo_loss_terms(with_mirror, model))
    assert reason == "loss term 'symmetry' has no closed form"
    # a zero-weight term needs none: it is only logged
    assert analytic.unsupported(model, [*ppo_loss_terms(CFG, model), _l2_term(0.0)]) is None
