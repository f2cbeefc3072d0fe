"""Distributions, models, optimizer and normaliser against torch's reference implementations."""

import json

import numpy as np
import pytest
import torch
from torch import distributions as D

from physiflow.envs.base import ActionSpace
from physiflow.rl.distributions import Categorical, DiagGaussian
from physiflow.rl.models import ActorCritic, ModelSpec
from physiflow.rl.normalizer import RunningNorm
from physiflow.rl.optim import Adam


def test_categorical_matches_torch():
    logits = torch.randn(5, 3)
    actions = torch.tensor([0, 1, 2, 1, 0])
    ref = D.Categorical(logits=logits)
    torch.testing.assert_close(Categorical.log_prob(logits, actions), ref.log_prob(actions))
    torch.testing.assert_close(Categorical.entropy(logits), ref.entropy())


def test_categorical_samples_follow_the_softmax():
    torch.manual_seed(0)
    logits = torch.tensor([[0.0, 1.0, -1.0]]).expand(200_000, 3)
    counts = torch.bincount(Categorical.sample(logits), minlength=3).double()
    # 200k draws: the standard error of each frequency is below 0.0011
    torch.testing.assert_close(
        counts / counts.sum(), torch.softmax(logits[0].double(), 0), atol=0.004, rtol=0
    )


def test_gaussian_matches_torch():
    mean, log_std = torch.randn(4, 2), torch.randn(2)
    actions = torch.randn(4, 2)
    ref = D.Normal(mean, log_std.exp())
    torch.testing.assert_close(
        DiagGaussian.log_prob(mean, log_std, actions), ref.log_prob(actions).sum(-1)
    )
    torch.testing.assert_close(DiagGaussian.entropy(mean, log_std), ref.entropy().sum(-1))


def test_shared_layout_is_the_texts_network():
    spec = ModelSpec(
        obs_shapes={"policy": (4,)},
        action_space=ActionSpace("discrete", n=2),
        layout="shared",
        hidden_sizes=(128,),
        activation="relu",
    )
    model = ActorCritic(spec)
    linears = [m for m in model.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(4, 128), (128, 2), (128, 1)]
    action, log_prob, value = model.act({"policy": torch.randn(7, 4)})
    assert action.shape == log_prob.shape == value.shape == (7,)


def test_gaussian_policy_has_state_independent_log_std():
    spec = ModelSpec(
        obs_shapes={"policy": (3,)},
        action_space=ActionSpace("continuous", shape=(2,)),
        init_log_std=-0.5,
    )
    model = ActorCritic(spec)
    assert model.log_std.shape == (2,)
    assert torch.allclose(model.log_std, torch.full((2,), -0.5))


def test_asymmetric_critic_reads_privileged_obs():
    spec = ModelSpec(
        obs_shapes={"policy": (3,), "privileged": (5,)},
        action_space=ActionSpace("continuous", shape=(2,)),
        critic_obs=("policy", "privileged"),
    )
    model = ActorCritic(spec)
    assert model.critic[0].in_features == 8 and model.actor[0].in_features == 3


def test_the_critic_can_be_wider_than_the_actor():
    """--critic-hidden-sizes builds the critic alone wider, survives the checkpoint's spec
    and config, and is an error with a shared trunk."""
    from physiflow.rl.config import ConfigError, PPOConfig, TrainConfig, from_dict, to_dict

    spec = ModelSpec(
        obs_shapes={"policy": (3,)},
        action_space=ActionSpace("continuous", shape=(2,)),
        hidden_sizes=(16, 16),
        critic_hidden_sizes=(32, 32),
    )
    model = ActorCritic(spec)

    def widths(mlp):
        return [m.out_features for m in mlp if isinstance(m, torch.nn.Linear)]

    assert widths(model.actor) == [16, 16, 2] and widths(model.critic) == [32, 32, 1]
    assert ModelSpec.from_dict(spec.to_dict()) == spec
    cfg = TrainConfig(ppo=PPOConfig(critic_hidden_sizes=(256, 256)))
    assert from_dict(to_dict(cfg)).ppo.critic_hidden_sizes == (256, 256)
    assert from_dict(to_dict(TrainConfig())).ppo.critic_hidden_sizes is None
    with pytest.raises(ConfigError, match="--layout separate"):
        PPOConfig(layout="shared", critic_hidden_sizes=(32,))


def _train_steps(net, opt, steps, seed, bias_waits=0):
    gen = torch.Generator().manual_seed(seed)
    for t in range(steps):
        x = torch.randn(8, 4, generator=gen)
        opt.zero_grad()
        out = net(x) if t >= bias_waits else x @ net.weight.T
        (out**2).mean().backward()
        opt.step()


def test_adam_state_round_trips_for_an_exact_resume():
    """Saving after 5 steps (the bias has not stepped yet: it waits, as the actor does in the
    critic warm-up) and loading into a fresh optimizer continues exactly as the original."""
    torch.manual_seed(0)
    a, b = torch.nn.Linear(4, 3), torch.nn.Linear(4, 3)
    opt_a = Adam(a.parameters(), lr=1e-2, eps=1e-5)
    _train_steps(a, opt_a, 5, seed=1, bias_waits=10)
    state = {k: v.clone() for k, v in opt_a.state_tensors().items()}
    assert float(state["adam.step.0"]) == 5 and float(state["adam.step.1"]) == 0
    assert int(state["adam.steps"]) == 5
    b.load_state_dict(a.state_dict())
    opt_b = Adam(b.parameters(), lr=1e-2, eps=1e-5)
    opt_b.load_state_tensors(state)
    for net, opt in ((a, opt_a), (b, opt_b)):
        _train_steps(net, opt, 20, seed=2, bias_waits=3)
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p, q)


def test_adam_loads_checkpoints_with_one_shared_step_count():
    """Checkpoints from before per-parameter counts hold only ``adam.steps``: every moment
    resumes with that count, so the next step's bias correction is that of step 4."""
    p = torch.nn.Parameter(torch.zeros(2))
    opt = Adam([p], lr=0.1)
    m, v = torch.tensor([0.1, -0.2]), torch.tensor([0.01, 0.04])
    opt.load_state_tensors(
        {"adam.steps": torch.tensor(3), "adam.exp_avg.0": m, "adam.exp_avg_sq.0": v}
    )
    p.grad = torch.tensor([1.0, 1.0])
    opt.step()
    # step 4: m = 0.9 m + 0.1 g, v = 0.999 v + 0.001 g^2, p -= lr m/(1 - 0.9^4) /
    # (sqrt(v/(1 - 0.999^4)) + eps)
    m4, v4 = 0.9 * m + 0.1, 0.999 * v + 0.001
    expected = -0.1 * (m4 / (1 - 0.9**4)) / ((v4 / (1 - 0.999**4)).sqrt() + 1e-8)
    torch.testing.assert_close(p.detach(), expected)


def test_running_norm_matches_numpy():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 2)) for n in (5, 17, 64)]
    norm = RunningNorm((2,))
    for c in chunks:
        norm.observe(torch.from_numpy(c))
        norm.commit()
    data = np.concatenate(chunks)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-10)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-10)
    assert norm(torch.from_numpy(data)).mean().abs() < 1e-6


def test_running_norm_is_frozen_until_commit():
    norm = RunningNorm((1,))
    norm.observe(torch.ones(4, 1))
    norm.commit()
    before = norm(torch.tensor([[3.0]]))
    norm.observe(torch.full((100, 1), 50.0))
    assert norm(torch.tensor([[3.0]])) == pytest.approx(before.item())


def test_init_from_ppo_widens_the_actor_exactly(tmp_path):
    """A ``policy`` actor warm-starts a ``policy`` + ``privileged`` teacher: same actions and
    values at first, since the new input columns start at zero weight."""
    import dataclasses
    from pathlib import Path

    from physiflow.rl.config import preset
    from physiflow.rl.runner import PPORunner
    from physiflow.utils.loaders import load_policy

    shipped = Path(__file__).parents[2] / "checkpoints" / "g1-stand"
    old = load_policy(shipped).model
    base = preset("g1-stand", "g1-stand")
    cfg = dataclasses.replace(
        base,
        init_actor=shipped,
        ppo=dataclasses.replace(
            base.ppo, num_envs=2, minibatch_size=64, actor_obs=("policy", "privileged")
        ),
    )
    new = PPORunner(cfg, tmp_path).model
    obs = {g: torch.randn(4, *s) for g, s in old.spec.obs_shapes.items()}
    torch.testing.assert_close(new.policy(obs), old.policy(obs))
    norm_obs = old.normalize(obs)
    torch.testing.assert_close(new.value(norm_obs), old.value(norm_obs))
    assert new.actor[0].weight.shape[1] > old.actor[0].weight.shape[1]
    with pytest.raises(Exception, match="the body must match"):
        bad = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, hidden_sizes=(32,)))
        PPORunner(bad, tmp_path / "bad")


def test_mirror_loss_makes_the_deployed_policy_symmetric():
    """Minimising the mirror loss alone (on normalised observations, with statistics that are
    themselves not symmetric) gives a policy for which pi(M_s x) = M_a pi(x) on raw inputs,
    the path deployment takes; before, it was far from that."""
    from physiflow.envs.base import Mirror, Reflection
    from physiflow.rl.models import _orthogonal
    from physiflow.rl.ppo import mirror_loss

    torch.manual_seed(0)
    spec = ModelSpec(
        obs_shapes={"policy": (4,)},
        action_space=ActionSpace("continuous", shape=(2,)),
        normalize_obs=True,
    )
    model = ActorCritic(spec)
    _orthogonal(model.actor[-1], 1.0)  # outputs of order 1, so asymmetry shows
    scale, shift = torch.tensor([1.0, 2.0, 3.0, 0.5]), torch.tensor([1.0, -1.0, 0.5, 2.0])
    model.obs_norm["policy"].observe(torch.randn(4096, 4) * scale + shift)
    model.obs_norm["policy"].commit()
    # dims 0 and 1 swap, dim 2 changes sign; the two actions swap, the second negated
    mirror = Mirror(
        obs={"policy": Reflection((1, 0, 2, 3), (1.0, 1.0, -1.0, 1.0))},
        action=Reflection((1, 0), (-1.0, -1.0)),
    )
    m_obs, m_act = mirror.obs["policy"], mirror.action

    def asymmetry(x):
        with torch.no_grad():
            return model.policy({"policy": m_obs(x)}) - m_act(model.policy({"policy": x}))

    test_x = torch.randn(512, 4) * scale + shift
    before = asymmetry(test_x).abs().mean()
    opt = Adam(model.actor.parameters(), lr=3e-3)
    for _ in range(400):
        raw = torch.randn(256, 4) * scale + shift
        loss = mirror_loss(model, model.normalize({"policy": raw}), mirror)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = asymmetry(test_x).abs().mean()
    assert before > 0.3 and after < 0.05 * before, (float(before), float(after))


def test_running_norm_inverse_undoes_forward():
    norm = RunningNorm((3,))
    x = torch.randn(100, 3, dtype=torch.float64) * 3 + 1
    torch.testing.assert_close(norm.inverse(norm(x)), x)  # identity before any statistics
    norm.observe(x)
    norm.commit()
    torch.testing.assert_close(norm.inverse(norm(x)), x)


@pytest.mark.parametrize(
    ("kind", "layout", "activation", "options"),
    [
        ("discrete", "separate", "tanh", {}),
        ("discrete", "shared", "relu", {"entropy_coef": 0.01}),
        ("discrete", "separate", "elu", {"clip_value": True, "advantage": "mc"}),
        ("continuous", "separate", "tanh", {"entropy_coef": 0.01, "clip_value": True}),
        ("continuous", "separate", "elu", {"advantage_norm": "minibatch", "asymmetric": True}),
        ("continuous", "shared", "tanh", {"entropy_coef": 0.02}),
        ("continuous", "separate", "relu", {"warming_up": True}),
        ("discrete", "shared", "tanh", {"warming_up": True, "clip_value": True}),
        ("continuous", "separate", "tanh", {"bounds": "clip", "entropy_coef": 0.01}),
        ("continuous", "shared", "elu", {"bounds": "clip", "clip_value": True}),
        ("continuous", "separate", "tanh", {"bounds": "tanh"}),
        ("continuous", "separate", "tanh", {"bounds": "clip", "critic_hidden": (24, 20)}),
        ("continuous", "separate", "tanh", {"bounds": "clip", "bound_coef": 0.5}),
        ("continuous", "shared", "elu", {"bounds": "env", "box": True, "bound_coef": 2.0}),
    ],
)
def test_analytic_gradients_match_autograd(kind, layout, activation, options):
    """PPO's closed-form gradients equal autograd's for every network, distribution and loss
    option they serve, with ratios and value changes on both sides of the clip."""
    from physiflow.rl.config import PPOConfig
    from physiflow.rl.ppo import PPO
    from physiflow.rl.storage import Batch

    options = dict(options)
    warming_up = options.pop("warming_up", False)
    asymmetric = options.pop("asymmetric", False) and layout == "separate"
    bounds = options.pop("bounds", "env")
    critic_hidden = options.pop("critic_hidden", None)
    with_box = options.pop("box", False) or bounds != "env"
    torch.manual_seed(0)
    discrete = kind == "discrete"
    shapes = {"policy": (5,), "privileged": (3,)}
    # a box small enough that about half the samples of the clipped policy land on a bound
    box = {"low": (-0.5, -1.0), "high": (0.5, 0.8)} if with_box else {}
    spec = ModelSpec(
        obs_shapes=shapes,
        action_space=ActionSpace("discrete", n=3)
        if discrete
        else ActionSpace("continuous", shape=(2,), **box),
        action_bounds=bounds,
        critic_obs=("policy", "privileged") if asymmetric else ("policy",),
        layout=layout,
        hidden_sizes=(16, 8),
        critic_hidden_sizes=critic_hidden,
        activation=activation,
        init_log_std=-0.3,
    )
    model = ActorCritic(spec)
    if options.get("bound_coef"):  # means spread well beyond the box, and some inside it
        with torch.no_grad():
            last = model.actor if layout == "shared" else model.actor[-1]
            last.weight.mul_(40.0)
    cfg = PPOConfig(
        num_envs=1,
        num_steps=32,
        minibatch_size=32,
        value_coef=0.7,
        critic_warmup_iterations=1 if warming_up else 0,
        **options,
    )
    algo = PPO(model, cfg, storage=None, num_updates=1, generator=torch.Generator())
    assert algo.closed_form is not None  # "auto" picks the closed form for these
    closed_form = algo.closed_form
    n = 32
    obs = {g: torch.randn(n, *s) * 2 for g, s in shapes.items()}
    with torch.no_grad():
        actions, log_probs, values = model.act(obs)
    if bounds == "clip":
        on_bound = (actions == model.act_low) | (actions == model.act_high)
        assert 0.2 < on_bound.float().mean() < 0.8
    mb = Batch(
        obs=obs,
        actions=actions,
        # old policies 0.3 nats away and values 0.3 away: about half the ratios and value
        # changes fall outside a clip of 0.2
        log_probs=log_probs + 0.3 * torch.randn(n),
        values=values + 0.3 * torch.randn(n),
        advantages=torch.randn(n),
        returns=torch.randn(n),
    )
    results = {}
    for name, path in (("autograd", None), ("analytic", closed_form)):
        algo.closed_form = path
        model.zero_grad(set_to_none=True)
        out = algo._gradients(mb, 0.2, algo.active_terms())
        results[name] = (
            [None if p.grad is None else p.grad.clone() for p in model.parameters()],
            out,
        )
    (auto, auto_out), (ours, our_out) = results["autograd"], results["analytic"]
    ratio = (auto_out[0] - mb.log_probs).exp()
    assert ((ratio - 1).abs() > 0.2).float().mean() > 0.2  # the clip is exercised
    for name, a, b in zip([k for k, _ in model.named_parameters()], auto, ours, strict=True):
        assert (a is None) == (b is None), name
        if a is not None:
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6, msg=name)
    torch.testing.assert_close(our_out[0], auto_out[0])
    assert our_out[1].keys() == auto_out[1].keys()
    for name, value in auto_out[1].items():
        torch.testing.assert_close(our_out[1][name], value, msg=name)
    if warming_up:  # the actor waits: autograd leaves it without gradients, and so must we
        assert all(p.grad is None for p in model.actor.parameters())
    if options.get("bound_coef"):
        assert 0.0 < float(our_out[1]["bounds"]) < float("inf")


def test_bound_loss_by_hand():
    """Box centre 0 and half-range (1, 2): means (1.5, 0.2) and (-3, 2.5) lie 0.5 and
    (2, 0.25) half-ranges outside, so the loss is (0.25 + 4.0625) / 2 = 2.15625 and its
    derivative 2 e sign(mu) / (h n): (0.5, 0) and (-2, 0.125)."""
    from physiflow.rl import analytic
    from physiflow.rl.ppo import LossInputs, mean_out_of_bounds

    mean = torch.tensor([[1.5, 0.2], [-3.0, 2.5]], requires_grad=True)
    center, half = torch.zeros(2), torch.tensor([1.0, 2.0])
    x = LossInputs(None, mean, None, None, None, None, 0.2, None)
    loss = mean_out_of_bounds(x, center, half)
    loss.backward()
    assert loss.item() == pytest.approx(2.15625)
    expected = torch.tensor([[0.5, 0.0], [-2.0, 0.125]])
    torch.testing.assert_close(mean.grad, expected)
    detached = LossInputs(None, mean.detach(), None, None, None, None, 0.2, None)
    value, grads = analytic.out_of_bounds(detached, center, half)
    assert value.item() == pytest.approx(2.15625)
    torch.testing.assert_close(grads["actor_out"], expected)


def test_bound_loss_refused_without_a_clipped_box():
    from physiflow.errors import UserError
    from physiflow.rl.config import PPOConfig
    from physiflow.rl.ppo import PPO

    spec = ModelSpec(
        obs_shapes={"policy": (3,)},
        action_space=ActionSpace("continuous", shape=(2,), low=(-1, -1), high=(1, 1)),
        action_bounds="tanh",
    )
    with pytest.raises(UserError, match="--bound-coef needs .* got --action-bounds tanh"):
        PPO(ActorCritic(spec), PPOConfig(bound_coef=0.1), None, 1, torch.Generator())


def test_running_norm_follows_every_change_of_its_statistics():
    """The normaliser caches shift and scale; every way the statistics change (a commit, a
    checkpoint load, a direct write, a move) must reach the next call."""
    norm = RunningNorm((2,))
    x = torch.tensor([[1.0, -2.0], [3.0, 5.0]])

    def reference(n):
        std = torch.sqrt(n.var + n.eps).float()
        return torch.clamp((x - n.mean.float()) / std, -n.clip, n.clip)

    torch.testing.assert_close(norm(x), x)  # identity before any statistics
    norm.observe(x * 2)
    torch.testing.assert_close(norm(x), x)  # observed, not committed
    norm.commit()
    torch.testing.assert_close(norm(x), reference(norm))
    other = RunningNorm((2,))
    other.observe(torch.randn(50, 2) + 7)
    other.commit()
    norm.load_state_dict(other.state_dict())
    torch.testing.assert_close(norm(x), reference(other))
    norm.mean[0] = -4.0
    norm.var.copy_(torch.tensor([0.25, 9.0], dtype=torch.float64))
    torch.testing.assert_close(norm(x), reference(norm))
    norm.count.fill_(0.0)
    torch.testing.assert_close(norm(x), x)


def test_configs_from_before_the_merged_advantage_norm_still_load():
    """Old config.json files hold ``normalize_advantages`` beside ``advantage_norm`` and
    ``gradients: analytic``, which then meant "closed form unless a term needs autograd"."""
    from pathlib import Path

    from physiflow.rl.config import from_dict, preset, to_dict

    def old(**ppo):
        d = to_dict(preset("debug"))
        d["ppo"] = {k: v for k, v in d["ppo"].items() if k != "advantage_norm"} | ppo
        return from_dict(d).ppo

    p = old(normalize_advantages=False, advantage_norm="minibatch", gradients="analytic")
    assert (p.advantage_norm, p.gradients) == ("none", "auto")
    assert old(normalize_advantages=True, advantage_norm="running").advantage_norm == "running"
    assert old(normalize_advantages=True).advantage_norm == "rollout"  # the old default
    assert old(gradients="analytic").gradients == "analytic"  # a new config means it
    assert from_dict(to_dict(preset("default"))) == preset("default")
    for run in ("g1-stand", "g1-balance"):
        path = Path(__file__).parents[2] / "checkpoints" / run / "config.json"
        cfg = from_dict(json.loads(path.read_text()))
        assert cfg.ppo.advantage_norm == "rollout" and cfg.ppo.gradients == "auto"
