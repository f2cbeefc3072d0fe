"""PhysiFlow's upper-system pieces against numbers worked out by hand: the CVAE's KL and
reparameterisation, the SigLIP loss, Gemma's blocks and RoPE."""

import math

import pytest
import torch

from physiflow.errors import UserError
from physiflow.motion.cvae import CurriculumConfig, SemanticCVAE, gaussian_kl, reparameterize
from physiflow.motion.gemma import GemmaStack, MultiQueryAttention, RMSNorm, apply_rope, rope_angles
from physiflow.motion.siglip import SigLIP, ViT, siglip_loss


def test_gaussian_kl_by_hand():
    # dim 0: N(1, 1) against N(0, 2^2): log 2 + (1 + 1) / 8 - 1/2 = 0.4431472
    # dim 1: the same Gaussian on both sides: 0
    mu_q, logvar_q = torch.tensor([1.0, 0.3]), torch.tensor([0.0, -1.0])
    mu_p, logvar_p = torch.tensor([0.0, 0.3]), torch.tensor([math.log(4.0), -1.0])
    kl = gaussian_kl(mu_q, logvar_q, mu_p, logvar_p)
    assert kl.item() == pytest.approx(math.log(2.0) + 0.25 - 0.5, abs=1e-6)
    # and against a Monte-Carlo estimate of E_q[log q - log p]
    q = torch.distributions.Normal(mu_q, (0.5 * logvar_q).exp())
    p = torch.distributions.Normal(mu_p, (0.5 * logvar_p).exp())
    z = q.sample(torch.Size([200_000]))
    mc = (q.log_prob(z) - p.log_prob(z)).sum(-1).mean()
    assert mc.item() == pytest.approx(kl.item(), abs=0.01)


def test_reparameterisation_by_hand():
    # z = mu + exp(logvar / 2) eps: [1 + 2 * 0.5, -2 + 1 * (-1)] = [2, -3];
    # dz/dmu = 1, dz/dlogvar = eps * sigma / 2 = [0.5, -0.5]
    mu = torch.tensor([1.0, -2.0], requires_grad=True)
    logvar = torch.tensor([math.log(4.0), 0.0], requires_grad=True)
    z = reparameterize(mu, logvar, torch.tensor([0.5, -1.0]))
    assert torch.allclose(z, torch.tensor([2.0, -3.0]))
    z.sum().backward()
    assert torch.allclose(mu.grad, torch.ones(2))
    assert torch.allclose(logvar.grad, torch.tensor([0.5, -0.5]))


def test_siglip_loss_on_a_two_by_two_batch_by_hand():
    # x = y = the unit vectors e1, e2; t = 1, b = 0: logits = identity.
    # Positives: log sigmoid(1) = -0.3132617 twice; negatives: log sigmoid(-(0)) = -log 2 twice.
    # L = (2 * 0.3132617 + 2 * 0.6931472) / 2 = 1.0064089
    x = torch.eye(2) * 3.0  # normalised inside
    y = torch.eye(2)
    loss = siglip_loss(x, y, torch.tensor(0.0), torch.tensor(0.0))
    assert loss.item() == pytest.approx(1.0064089, abs=1e-6)
    # At SigLIP's initialisation (t = 10, b = -10): positives at logit 0, negatives at -10.
    loss = siglip_loss(x, y, torch.tensor(math.log(10.0)), torch.tensor(-10.0))
    expect = (2 * math.log(2.0) + 2 * math.log1p(math.exp(-10.0))) / 2
    assert loss.item() == pytest.approx(expect, abs=1e-6)


def test_siglip_towers_train_towards_matching_pairs():
    torch.manual_seed(0)
    model = SigLIP(ViT(image_size=16, patch=8, width=16, heads=2, depth=1), text_dim=8, embed=8)
    image = torch.rand(4, 3, 16, 16)
    feats, mask = torch.randn(4, 3, 8), torch.ones(4, 3, dtype=torch.bool)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = model.loss(image, feats, mask).item()
    for _ in range(60):
        loss = model.loss(image, feats, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    # shared texts: explicit labels
    labels = torch.tensor([[1.0, -1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, 1.0]])
    assert model.loss(image, feats[:2], mask[:2], labels).isfinite()


def test_rmsnorm_by_hand():
    # x = [3, 4]: rms = sqrt(12.5) = 3.5355339, x / rms = [0.8485281, 1.1313708]; weight 0: scale 1
    norm = RMSNorm(2, eps=0.0)
    assert torch.allclose(norm(torch.tensor([3.0, 4.0])), torch.tensor([0.8485281, 1.1313708]))
    with torch.no_grad():
        norm.weight.fill_(1.0)  # scale 1 + w = 2
    assert torch.allclose(norm(torch.tensor([3.0, 4.0])), torch.tensor([1.6970563, 2.2627417]))


def test_rope_rotates_by_position_and_attention_sees_only_offsets():
    torch.manual_seed(0)
    d = 8
    q, k = torch.randn(d), torch.randn(d)
    cos, sin = rope_angles(torch.arange(12.0), d)

    def at(x, p):
        return apply_rope(x[None], cos[p : p + 1], sin[p : p + 1])[0]

    assert torch.allclose(at(q, 0), q)  # position 0: no rotation
    assert torch.allclose(at(q, 5).norm(), q.norm())  # a rotation
    # <rope(q, m), rope(k, n)> depends on m - n only
    for m, n, s in ((3, 1, 4), (7, 7, 2), (2, 6, 5)):
        assert torch.allclose(at(q, m) @ at(k, n), at(q, m + s) @ at(k, n + s), atol=1e-5)
    # the first pair rotates by exactly the position (frequency base^0 = 1)
    c, s_ = math.cos(3.0), math.sin(3.0)
    x = torch.tensor([1.0, 0.0] + [0.0] * (d - 2))
    assert torch.allclose(at(x, 3)[:2], torch.tensor([c, s_]), atol=1e-6)
    with pytest.raises(ValueError, match="even"):
        rope_angles(torch.arange(3.0), 5)


def test_gemma_blocks_shapes_one_kv_head_and_causality():
    torch.manual_seed(0)
    attn = MultiQueryAttention(dim=16, heads=4)
    assert attn.kv.out_features == 2 * 4  # one key head and one value head of width 16 / 4
    stack = GemmaStack(dim=16, heads=4, depth=2, causal=True)
    x = torch.randn(2, 5, 16)
    y = stack(x)
    assert y.shape == (2, 5, 16)
    x2 = x.clone()
    x2[:, 3:] += 1.0  # later tokens change: earlier outputs must not
    y2 = stack(x2)
    assert torch.allclose(y[:, :3], y2[:, :3], atol=1e-6)
    assert not torch.allclose(y[:, 3:], y2[:, 3:])
    full = GemmaStack(dim=16, heads=4, depth=1, causal=False)
    assert not torch.allclose(full(x)[:, :3], full(x2)[:, :3])


def test_the_cvae_prior_and_posterior_and_the_curriculum():
    torch.manual_seed(0)
    cvae = SemanticCVAE(width=16, latent=4, motion_dim=3, heads=2, depth=1)
    motion, c = torch.randn(2, 10, 3), torch.randn(2, 3, 16)  # K = 3 condition vectors
    z, kl, prior_mean = cvae.loss_terms(motion, c, torch.zeros(2, 3, 4))
    mu_q, logvar_q = cvae.posterior_of(motion, c)
    assert z.shape == (2, 3, 4) and torch.allclose(z, mu_q)  # eps = 0: the posterior mean
    mu_p, logvar_p = cvae.prior(c)
    assert torch.equal(prior_mean, mu_p)
    per_vector = [
        gaussian_kl(mu_q[:, k], logvar_q[:, k], mu_p[:, k], logvar_p[:, k]) for k in range(3)
    ]
    assert kl.shape == (2,) and (kl >= 0).all()
    assert torch.allclose(kl, sum(per_vector))  # summed over z's K vectors
    cur = CurriculumConfig(beta=0.1, kl_start=10, kl_warmup=20, steps_schedule=(0, 5, 50))
    assert [cur.kl_weight(s) for s in (0, 10, 20, 30, 99)] == pytest.approx([0, 0, 0.05, 0.1, 0.1])
    assert [cur.admitted_steps(s) for s in (0, 4, 5, 49, 50)] == [1, 1, 2, 2, None]
    with pytest.raises(UserError, match="steps-schedule must start at 0"):
        CurriculumConfig(steps_schedule=(1, 2))


def test_the_latent_flow_learns_a_chunk_per_latent_and_samples_it():
    """System 1: two latents, two target chunks; after a short fit the sampler (the shared
    Euler integrator of vla/flow.py) lands near each latent's chunk, and the conditioning
    tokens never read the noisy actions."""
    from physiflow.motion.latent_flow import LatentFlow, LatentFlowConfig

    torch.manual_seed(0)
    cfg = LatentFlowConfig(
        latent=2, latent_tokens=1, state_dim=3, motion_dim=2, chunk=4, width=32, heads=2, depth=1
    )
    model = LatentFlow(cfg)
    z = torch.eye(2)[:, None]  # K = 1 latent vector each
    state = torch.zeros(2, 3)
    target = torch.stack([torch.full((4, 2), 0.8), torch.full((4, 2), -0.8)])
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(400):
        zz, tt = z.repeat(16, 1, 1), target.repeat(16, 1, 1)
        loss = model.flow_loss(zz, state.repeat(16, 1), tt, generator=g).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    chunk = model.sample(z, state, generator=torch.Generator().manual_seed(2))
    assert chunk.shape == (2, 4, 2)
    assert (chunk - target).abs().mean() < 0.2, (chunk - target).abs().mean()
    assert not model.mask[:2, 2:].any() and model.mask[2:].all()


def test_system1s_onnx_graph_gives_the_modules_chunk():
    """PhysiFlow's System 1 through onnxruntime: the same chunk as ``LatentFlow.sample`` from
    the same generator; a batch falls back to the module."""
    from physiflow.motion.latent_flow import LatentFlow, LatentFlowConfig, OnnxLatentFlow

    torch.manual_seed(0)
    cfg = LatentFlowConfig(
        latent=3, latent_tokens=2, state_dim=5, motion_dim=2, chunk=6, width=16, heads=2, depth=2
    )
    flow = LatentFlow(cfg).eval()
    graph = OnnxLatentFlow(flow, threads=1)
    z, state = torch.randn(2, 2, 3), torch.randn(2, 5)
    for rows in (slice(0, 1), slice(1, 2), slice(0, 2)):
        eager = flow.sample(z[rows], state[rows], torch.Generator().manual_seed(4))
        fast = graph(z[rows], state[rows], torch.Generator().manual_seed(4))
        assert fast.shape == eager.shape
        assert torch.allclose(fast, eager, atol=1e-5), (fast - eager).abs().max()


TINY = dict(state_dim=3, motion_dim=2, image_size=16, lang_dim=8, max_steps=2, chunk=4)
TINY |= dict(patch=8, width=16, heads=2, vit_depth=1, depth=1, embed=8, latent=4)
"""A PhysiFlow model small enough to build in a test."""


def _tiny_batch(refuse: list[float], **extra) -> dict:
    """Two samples of ``TINY``'s shapes, step 0 and step 1 (the second done)."""
    return {
        "image": torch.rand(2, 3, 16, 16), "lang": torch.randn(2, 5, 8),
        "lang_mask": torch.ones(2, 5, dtype=torch.bool), "state": torch.randn(2, 3),
        "actions": torch.randn(2, 4, 2), "step": torch.tensor([0, 1]),
        "query": torch.tensor([0, 1]), "done": torch.tensor([0.0, 1.0]),
        "refuse": torch.tensor(refuse), "count": torch.tensor([1, 1]), **extra,
    }  # fmt: skip


def test_physiflow_film_starts_as_the_identity_and_reads_the_steps_clause():
    """``--film``: System 2's patch embeddings scaled and shifted from the step's clause
    (``vla.blocks.attention_pool``). At initialisation the condition is the model's without
    FiLM; once FiLM's weights move, the condition depends on the step's clause."""
    from physiflow.motion.model import PhysiFlowConfig, PhysiFlowModel

    kw = TINY
    torch.manual_seed(0)
    plain = PhysiFlowModel(PhysiFlowConfig(**kw))
    filmed = PhysiFlowModel(PhysiFlowConfig(**kw, film=True))
    filmed.load_state_dict(plain.state_dict(), strict=False)  # FiLM's own weights stay new
    image, state = torch.rand(1, 3, 16, 16), torch.randn(1, 3)
    lang, mask = torch.randn(1, 5, 8), torch.tensor([[True, True, True, True, False]])
    with torch.no_grad():
        c = plain.condition(image, lang, mask, state, torch.tensor([0]))
        assert c.shape == (1, 4, 16)  # K = 4 latent vectors of the fusion's width
        torch.testing.assert_close(filmed.condition(image, lang, mask, state, torch.tensor([0])), c)
        filmed.film.weight.normal_()
        filmed.film_query.weight[1].normal_()
        at = [filmed.condition(image, lang, mask, state, torch.tensor([k])) for k in (0, 1)]
    assert not torch.allclose(at[0], c, atol=1e-4)
    assert not torch.allclose(at[0], at[1], atol=1e-4)  # a different step reads another clause


def test_physiflow_refuse_over_steps_answers_with_the_largest_of_the_steps():
    """``refuse_over_steps``: an impossible two-step instruction's refuse logit is the larger
    of the head's answers with step 0 and with step 1 queried (FiLM reads another clause for
    each); a feasible instruction's is its own step's, as without the option."""
    from torch.nn import functional as F

    from physiflow.motion.model import PhysiFlowConfig, PhysiFlowModel

    torch.manual_seed(0)
    m = PhysiFlowModel(PhysiFlowConfig(**TINY, film=True, goal=0.0, refuse_over_steps=True))
    for p in (m.film.weight, m.film_query.weight):  # FiLM trained: the steps read differently
        torch.nn.init.normal_(p, std=0.5)
    batch = _tiny_batch(refuse=[1.0, 0.0])  # row 0 impossible at step 0, row 1 feasible

    def logit(i: int, k: int) -> torch.Tensor:
        one = {key: batch[key][i : i + 1] for key in ("image", "lang", "lang_mask", "state")}
        c = m.condition(
            one["image"], one["lang"], one["lang_mask"], one["state"], torch.tensor([k])
        )
        return m.heads(c, one["state"], torch.tensor([k]))[1]

    with torch.no_grad():
        assert abs(float(logit(0, 0) - logit(0, 1))) > 1e-3
        want = torch.cat([torch.maximum(logit(0, 0), logit(0, 1)), logit(1, 1)])
        got = m.loss(batch, beta=0.1, generator=torch.Generator().manual_seed(3))["refuse"]
    torch.testing.assert_close(got, F.binary_cross_entropy_with_logits(want, batch["refuse"]))


def test_physiflow_loss_adds_system1s_flow_on_the_priors_mean():
    """``prior_flow``: the objective gains System 1's flow loss with z = the prior's mean (what
    it reads at run time), weighted; 0 is the plain CVAE objective, and the deterministic
    ablation has no second term."""
    from physiflow.motion.model import PhysiFlowConfig, PhysiFlowModel

    kw = TINY
    batch = _tiny_batch(refuse=[0.0, 0.0])

    def loss(**extra):
        torch.manual_seed(0)
        model = PhysiFlowModel(PhysiFlowConfig(**kw, goal=0.0, **extra))
        return model.loss(batch, beta=0.1, generator=torch.Generator().manual_seed(3))

    plain, hybrid = loss(prior_flow=0.0), loss(prior_flow=0.5)
    assert "flow_prior" not in plain and hybrid["flow_prior"] > 0
    torch.testing.assert_close(plain["flow"], hybrid["flow"])  # the same draws come first
    torch.testing.assert_close(hybrid["loss"], plain["loss"] + 0.5 * hybrid["flow_prior"])
    assert "flow_prior" not in loss(latent_mode="deterministic")
    with pytest.raises(UserError, match="--prior-flow must be >= 0"):
        PhysiFlowConfig(**kw, prior_flow=-1.0)


def test_physiflow_goal_readout_by_hand():
    """``goal``: a linear readout of z (the posterior's draw and the prior's mean) trained
    towards the step's final arm targets; refused instructions carry no goal. With the readout
    at zero, each term is the mean square of the goal: row 0's (1 + 4) / 2 = 2.5, row 1
    refused."""
    from physiflow.motion.model import PhysiFlowConfig, PhysiFlowModel

    kw = TINY
    batch = _tiny_batch(refuse=[0.0, 1.0], goal=torch.tensor([[1.0, 2.0], [3.0, 4.0]]))

    def model(**extra):
        torch.manual_seed(0)
        return PhysiFlowModel(PhysiFlowConfig(**kw, **extra))

    def loss(m):
        return m.loss(batch, beta=0.1, generator=torch.Generator().manual_seed(3))

    plain, readout = model(goal=0.0), model(goal=0.5)
    assert not hasattr(plain, "goal_head")
    torch.nn.init.zeros_(readout.goal_head.weight)
    torch.nn.init.zeros_(readout.goal_head.bias)
    a, b = loss(plain), loss(readout)
    assert b["goal_prior"].item() == pytest.approx(2.5) == b["goal_posterior"].item()
    torch.testing.assert_close(b["loss"], a["loss"] + 0.5 * (2.5 + 2.5))
    # The readout trains the prior: its gradient reaches the prior's head.
    m = model(goal=1.0)
    loss(m)["goal_prior"].backward()
    assert m.cvae.prior.net[0].weight.grad.abs().sum() > 0
    det = loss(model(goal=1.0, latent_mode="deterministic"))
    assert "goal_prior" in det and "goal_posterior" not in det
    with pytest.raises(UserError, match="--goal must be >= 0"):
        PhysiFlowConfig(**kw, goal=-1.0)
