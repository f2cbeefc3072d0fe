"""PhysiFlow's System 2 and System 1 as one trainable model (text §4.2.2).

- **System 2** (neocortical, 5-10 Hz): the SigLIP-trained ViT's patch tokens, the instruction's
  token features, the state and the step being carried out, fused by a small transformer
  into K condition vectors c_1..c_K (K learned query tokens that attend over the fused tokens,
  rather than one average of them); from each the
  CVAE's prior gives one semantic-motion latent vector, z = (z_1..z_K) (the prior's mean at
  run time), and three heads say whether the step is done, whether the instruction can be
  carried out at all, and how many steps it has (as Psi_0's System 2 does).
- **System 1** (basal-ganglionic, 50 Hz): ``LatentFlow``, a chunk of motion targets from z
  and the state of now.

Training is the CVAE's objective with System 1's flow loss as its reconstruction term:

    L = L_flow(motion | z ~ q(z | motion, c), state) + beta(step) KL(q || p(z | c))
        + w_prior L_flow(motion | z = mean of p(z | c), state)
        + w_goal (|G z_q - goal|^2 + |G mean(p) - goal|^2)
        + aux (L_done + L_refuse + L_count)

The third term (``prior_flow``, 0 by default) is the "GSNN" half of Sohn et al. 2015's hybrid
objective: System 1 also trained on the z it is given at run time, the prior's mean. Without
it the posterior, which reads the demonstrated motion itself, carries what the prior cannot:
on 493 training frames System 1's flow loss was 0.018 with a posterior draw and 0.064 with
the prior's mean; with ``prior_flow`` 1, 0.023 and 0.029. Success on 50 validation scenes
did not move (0.46 and 0.46, docs/results/assemblies.md), and a step costs 1.4 times as much.

The fourth (``goal``, 1 by default) is a linear readout G of z trained to give the arm
targets held at the end of the demonstrated step: z is asked to say where the motion ends.

``latent="deterministic"`` is the ablation without the KL: z = the prior's mean, trained
through the flow loss alone (a plain encoder).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import torch
import tyro
from torch import Tensor, nn
from torch.nn import functional as F

from physiflow.errors import UserError
from physiflow.motion.cvae import SemanticCVAE
from physiflow.motion.latent_flow import LatentFlow, LatentFlowConfig
from physiflow.motion.siglip import SigLIP, ViT
from physiflow.vla.blocks import Block, attention_pool, sinusoidal


@dataclass(frozen=True)
class PhysiFlowConfig:
    """The architecture. Fields fixed by the data are filled in by the trainer."""

    state_dim: Annotated[int, tyro.conf.Suppress] = 0
    motion_dim: Annotated[int, tyro.conf.Suppress] = 0
    image_size: Annotated[int, tyro.conf.Suppress] = 64
    lang_dim: Annotated[int, tyro.conf.Suppress] = 768
    max_steps: Annotated[int, tyro.conf.Suppress] = 0
    chunk: int = 50
    """H: motion frames per chunk (50 Hz)."""
    patch: int = 8
    width: int = 96
    heads: int = 4
    vit_depth: int = 2
    depth: int = 2
    """System 2's fusion layers over image, words, state and step."""
    embed: int = 64
    """SigLIP's embedding width (image and text towers)."""
    latent: int = 32
    """Width of each semantic-motion latent vector System 2 sends."""
    latent_tokens: int = 4
    """K: how many latent vectors (each read from the fused tokens by its own learned query).
    One vector averaged over the fused tokens reached 0.20 of held-out scenes, four read by
    queries 0.39 (docs/results/assemblies.md)."""
    film: bool = False
    """Condition the ViT's patch embeddings on the clause of the step being carried out
    (FiLM through ``vla.blocks.attention_pool``, as Psi_0's VLA does), so that "is this patch the
    named ball?" is asked of every patch from the first layer on. Starts as the identity, so a
    SigLIP-trained ViT starts as it was trained."""
    posterior_depth: int = 1
    flow_depth: int = 3
    flow_steps: int = 10
    latent_mode: Literal["cvae", "deterministic"] = "cvae"
    """``cvae``: posterior in training, prior at run time, KL between them; ``deterministic``:
    the ablation with z = the prior's mean and no KL."""
    prior_flow: float = 0.0
    """w_prior: the weight of System 1's flow loss with z = the prior's mean (what it reads at
    run time), beside the posterior's; 0 is the plain CVAE objective. At 1 (70 min,
    ``training/physiflow-prior``) it closed the flow loss's gap between the two z but not the
    success rate's gap to Psi_0, at 1.4 times the cost of a step."""
    goal: float = 1.0
    """The weight of the goal readout: a linear map from z (the posterior's draw and the
    prior's mean) to the arm targets the demonstration held at the end of the step, trained
    by squared error. It asks z to say where the motion ends, which System 1 can compare with
    the state of now; without it, with z fixed at its first value, System 1 brought the palm
    to 4.5 cm of the ball and then away to 25 cm. At 1, 70 min: 0.55 of 100 held-out
    single-step scenes against 0.39 without (docs/results/assemblies.md). 0: no readout (the
    plain CVAE; checkpoints from before the readout load as 0)."""
    goal_travel: bool = False
    """On walking demonstrations (arm targets, then base velocity, torso and height), the
    goal readout's base-velocity columns ask z for the travel left to the end of the step
    (``VLAData.goal_travel``) rather than the velocity held there, which is standing still in
    every one of them: z is asked how far the walk still goes, so that System 1, which does
    not see the image, can tell when to stop. Measured on ``g1-reach-wholebody`` (35 min
    on from ``training/physiflow-walk3``): 0.58 of 100 held-out scenes, against 0.62 without
    (docs/results/hierarchy.md): no gain shown."""
    refuse_over_steps: bool = False
    """Train the refuse head on the largest of its answers over an impossible multi-step
    instruction's steps, each read with its own step (the clause FiLM picks), rather than on
    the step the sample is at: an instruction is refused when one of its steps cannot be
    carried out, which is how System 2 asks at run time (``refusal_of_later_steps``). Without
    it the head must say "refuse" while reading a step that can be carried out."""
    aux_coef: float = 1.0

    def __post_init__(self) -> None:
        positive = ("chunk", "patch", "width", "heads", "vit_depth", "depth", "latent", "embed",
                    "latent_tokens")  # fmt: skip
        for name in (*positive, "flow_depth", "flow_steps", "posterior_depth"):
            if getattr(self, name) < 1:
                raise UserError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.width % self.heads or (self.width // self.heads) % 2:
            raise UserError(
                f"--width {self.width} must be --heads {self.heads} times an even head width "
                "(rotary positions rotate pairs)"
            )
        if self.image_size % self.patch:
            raise UserError(
                f"image size {self.image_size} must be a multiple of --patch {self.patch}"
            )
        if self.prior_flow < 0:
            raise UserError(f"--prior-flow must be >= 0, got {self.prior_flow}")
        if self.goal < 0:
            raise UserError(f"--goal must be >= 0, got {self.goal}")
        if self.latent_mode not in ("cvae", "deterministic"):
            raise UserError(
                f"--latent-mode must be cvae or deterministic, got {self.latent_mode!r}"
            )

    @property
    def flow(self) -> LatentFlowConfig:
        return LatentFlowConfig(
            latent=self.latent,
            latent_tokens=self.latent_tokens,
            state_dim=self.state_dim,
            motion_dim=self.motion_dim,
            chunk=self.chunk,
            width=self.width,
            heads=self.heads,
            depth=self.flow_depth,
            flow_steps=self.flow_steps,
        )


IMAGE, LANGUAGE, STATE, STEP = range(4)


class PhysiFlowModel(nn.Module):
    def __init__(self, cfg: PhysiFlowConfig):
        super().__init__()
        if cfg.state_dim < 1 or cfg.motion_dim < 1:
            raise ValueError(f"PhysiFlowConfig needs state_dim and motion_dim >= 1, got {cfg}")
        self.cfg = c = cfg
        w = c.width
        vit = ViT(c.image_size, c.patch, w, c.heads, c.vit_depth)
        self.siglip = SigLIP(vit, c.lang_dim, c.embed)
        self.lang_proj = nn.Linear(c.lang_dim, w)
        self.state_mlp = nn.Sequential(nn.Linear(c.state_dim, w), nn.ReLU(), nn.Linear(w, w))
        self.step_embed = nn.Embedding(max(c.max_steps, 1), w)
        self.modality = nn.Embedding(4, w)
        self.fusion = nn.ModuleList(Block(w, c.heads) for _ in range(c.depth))
        self.queries = nn.Parameter(0.02 * torch.randn(c.latent_tokens, w))
        if c.film:
            self.film = nn.Linear(c.lang_dim, 2 * w)
            self.film_key = nn.Linear(c.lang_dim, w, bias=False)
            self.film_query = nn.Embedding(max(c.max_steps, 1), w)
            for p in (self.film.weight, self.film.bias, self.film_query.weight):
                nn.init.zeros_(p)
        self.cvae = SemanticCVAE(w, c.latent, c.motion_dim, c.heads, c.posterior_depth)
        self.done_head = nn.Sequential(nn.Linear(3 * w, w), nn.GELU(), nn.Linear(w, 1))
        self.refuse_head = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, 1))
        self.count_head = nn.Linear(w, max(c.max_steps, 1))
        self.system1 = LatentFlow(c.flow)
        if c.goal > 0:
            self.goal_head = nn.Linear(c.latent_tokens * c.latent, c.motion_dim)

    # -- System 2 -------------------------------------------------------------------------
    def condition(
        self, image: Tensor, lang: Tensor, lang_mask: Tensor, state: Tensor, step: Tensor
    ):
        """c [B, K, W]: the K query tokens after the fusion layers over image [B, 3, S, S] in
        [0, 1], lang [B, L, lang_dim] with its mask, state [B, state_dim] and step [B] (the
        step being carried out)."""
        b, k = image.shape[0], self.cfg.latent_tokens
        film = None
        if self.cfg.film:
            clause = attention_pool(lang, lang_mask, self.film_key(lang), self.film_query(step))
            film = self.film(clause).chunk(2, dim=-1)
        parts = [
            self.siglip.vit.tokens(image, film) + self.modality.weight[IMAGE],
            self.lang_proj(lang) + self.modality.weight[LANGUAGE],
            (self.state_mlp(state) + self.modality.weight[STATE])[:, None],
            (self.step_embed(step) + self.modality.weight[STEP])[:, None],
        ]
        h = torch.cat(parts, 1)
        h = h + sinusoidal(torch.arange(h.shape[1], device=h.device), self.cfg.width)
        h = torch.cat([h, self.queries.expand(b, -1, -1)], 1)

        def ones(n: int) -> Tensor:
            return torch.ones(b, n, dtype=torch.bool, device=h.device)

        keep = torch.cat([ones(parts[0].shape[1]), lang_mask.bool(), ones(2 + k)], 1)
        mask = None if bool(keep.all()) else keep[:, None, None, :]
        for blk in self.fusion:
            h, _ = blk(h, mask)
        return h[:, -k:]

    def heads(self, c: Tensor, state: Tensor, query: Tensor):
        """Logits of "step ``query`` is done" [B], "cannot be carried out" [B], and the step
        count [B, max_steps], from the mean of c's K vectors."""
        c = c.mean(1)
        done = self.done_head(torch.cat([c, self.state_mlp(state), self.step_embed(query)], -1))
        return done[:, 0], self.refuse_head(c)[:, 0], self.count_head(c)

    def refuse_over_steps(self, batch: dict[str, Tensor], refuse: Tensor) -> Tensor:
        """The refuse logits [B] with each impossible row of a multi-step instruction raised
        to the largest of its steps' logits, every other step's condition computed from the
        row's image, instruction and state with that step
        (``PhysiFlowConfig.refuse_over_steps``)."""
        steps = (batch["count"] + 1).tolist()
        impossible = (batch["refuse"] > 0.5).tolist()
        pairs = [
            (i, k)
            for i, (n, own) in enumerate(zip(steps, batch["step"].tolist(), strict=True))
            if impossible[i] and n > 1
            for k in range(n)
            if k != own
        ]
        if not pairs:
            return refuse
        rows, other = torch.tensor(pairs, device=refuse.device).T
        c = self.condition(
            batch["image"][rows], batch["lang"][rows], batch["lang_mask"][rows],
            batch["state"][rows], other,
        )  # fmt: skip
        others = self.heads(c, batch["state"][rows], other)[1]
        return refuse.scatter_reduce(0, rows, others, reduce="amax", include_self=True)

    def intent(self, c: Tensor) -> Tensor:
        """z [B, K, latent] at run time: the prior's mean."""
        return self.cvae.prior(c)[0]

    # -- System 1 -------------------------------------------------------------------------
    def sample(self, z: Tensor, state: Tensor, generator=None, noise=None) -> Tensor:
        return self.system1.sample(z, state, generator, noise)

    # -- training -------------------------------------------------------------------------
    def loss(self, batch: dict[str, Tensor], beta: float, generator=None) -> dict[str, Tensor]:
        """``batch``: image, lang, lang_mask, state, actions [B, H, D] (the motion, unit
        range), and the step labels (step, query, done, refuse, count) of multi-step data."""
        step = batch["step"]
        c = self.condition(batch["image"], batch["lang"], batch["lang_mask"], batch["state"], step)
        out: dict[str, Tensor] = {}
        if self.cfg.latent_mode == "cvae":
            eps = torch.randn(*c.shape[:2], self.cfg.latent, generator=generator).to(c)
            z, kl, prior_mean = self.cvae.loss_terms(batch["actions"], c, eps)
        else:
            z, kl, prior_mean = self.intent(c), torch.zeros(c.shape[0], device=c.device), None
        # System 1 never acts on an instruction System 2 refuses: no motion loss for those.
        weight = 1.0 - batch["refuse"]
        norm = weight.sum().clamp(min=1.0)

        def flow(z: Tensor) -> Tensor:
            per = self.system1.flow_loss(z, batch["state"], batch["actions"], generator)
            return (per * weight).sum() / norm

        out["flow"] = flow(z)
        out["kl"] = (kl * weight).sum() / norm
        done, refuse, count = self.heads(c, batch["state"], batch["query"])
        if self.cfg.refuse_over_steps:
            refuse = self.refuse_over_steps(batch, refuse)
        out["done"] = F.binary_cross_entropy_with_logits(done, batch["done"])
        out["refuse"] = F.binary_cross_entropy_with_logits(refuse, batch["refuse"])
        out["count"] = F.cross_entropy(count, batch["count"])
        aux = out["done"] + out["refuse"] + out["count"]
        out["loss"] = out["flow"] + beta * out["kl"] + self.cfg.aux_coef * aux
        if prior_mean is not None and self.cfg.prior_flow > 0:
            out["flow_prior"] = flow(prior_mean)
            out["loss"] = out["loss"] + self.cfg.prior_flow * out["flow_prior"]
        if self.cfg.goal > 0:

            def goal(z: Tensor) -> Tensor:
                per = (self.goal_head(z.flatten(1)) - batch["goal"]).pow(2).mean(-1)
                return (per * weight).sum() / norm

            # Deterministic: z is the prior's mean, read once.
            out["goal_prior"] = goal(z if prior_mean is None else prior_mean)
            added = out["goal_prior"]
            if prior_mean is not None:
                out["goal_posterior"] = goal(z)
                added = added + out["goal_posterior"]
            out["loss"] = out["loss"] + self.cfg.goal * added
        return out
