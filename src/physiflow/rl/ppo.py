"""PPO-Clip (Schulman et al. 2017, https://arxiv.org/abs/1707.06347), text §3.2.3.

The algorithm owns the model, optimizer and storage: ``act`` during sampling,
``process_env_step`` after each env step, ``compute_returns`` (GAE, step 2 of the text's flow)
and ``update`` (steps 3 and 4: maximise L^CLIP, minimise L^VF) once per rollout.

The loss is ``ppo_loss_terms``: -L^CLIP + c_v L^VF - c_e H (+ c_s times the mirror loss), one
named term each, summed and differentiated by autograd. Where every term and every layer has a
closed form, ``physiflow.rl.analytic`` computes the same gradient faster (``--gradients``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from physiflow.core import clipped_surrogate, importance_ratio, value_loss
from physiflow.envs.base import Mirror
from physiflow.errors import UserError
from physiflow.rl import analytic
from physiflow.rl.config import PPOConfig
from physiflow.rl.models import ActorCritic
from physiflow.rl.optim import Adam
from physiflow.rl.storage import Batch, RolloutStorage


@dataclass(frozen=True)
class LossInputs:
    """What a loss term reads: a minibatch and the model's outputs for it."""

    batch: Batch
    actor_out: Tensor
    """The actor head: logits, or the Gaussian mean."""
    log_probs: Tensor
    """log pi_theta(a_t|s_t) of the stored actions."""
    entropy: Tensor
    """H(pi_theta(.|s_t))."""
    values: Tensor
    """V(s_t)."""
    advantages: Tensor
    """A_t, normalised as --advantage-norm says."""
    clip_eps: float
    old_values: Tensor | None
    """V(s_t) at collection time, for the value clip; None without it."""


@dataclass(frozen=True)
class LossTerm:
    """One term of the loss: ``weight * fn(inputs)``, logged as ``loss/<name>``."""

    name: str
    weight: float
    fn: Callable[[LossInputs], Tensor]
    actor: bool = True
    """Whether the term trains the policy; such terms wait out the critic warm-up."""
    closed_form: Callable[[LossInputs], tuple[Tensor, analytic.Grads]] | None = None
    """(the term, its derivative in the model's outputs), for ``physiflow.rl.analytic``."""


def clip_objective(x: LossInputs) -> Tensor:
    """L^CLIP, the objective to maximise."""
    ratio = importance_ratio(x.log_probs, x.batch.log_probs)
    return clipped_surrogate(ratio, x.advantages, x.clip_eps)


def value_error(x: LossInputs) -> Tensor:
    """L^VF = E[(V(s_t) - R_t)^2], clipped around the collection-time values if asked."""
    return value_loss(x.values, x.batch.returns, x.old_values, x.clip_eps)


def mean_entropy(x: LossInputs) -> Tensor:
    """H, the exploration bonus."""
    return x.entropy.mean()


def mean_out_of_bounds(x: LossInputs, center: Tensor, half: Tensor) -> Tensor:
    """sum_i max(|mu_i - c_i| / h_i - 1, 0)^2, averaged over samples: how far the Gaussian's
    mean lies outside the action box, in half-ranges."""
    excess = torch.relu((x.actor_out - center).abs() / half - 1.0)
    return (excess * excess).sum(-1).mean()


def mirror_loss(model: ActorCritic, obs: dict[str, Tensor], mirror: Mirror) -> Tensor:
    """||mu(M_s s) - M_a mu(s)||^2, averaged over samples and action dimensions, for
    normalised observations ``obs``; gradients flow through both actor passes."""
    out = model.actor_output(obs)
    mirrored = model.actor_output(model.mirror_obs(obs, mirror))
    return ((mirrored - mirror.action(out)) ** 2).mean()


def ppo_loss_terms(
    cfg: PPOConfig, model: ActorCritic, mirror: Mirror | None = None
) -> list[LossTerm]:
    """total = -L^CLIP + c_v L^VF - c_e H (+ c_s L^sym)."""
    terms = [
        LossTerm("policy", -1.0, clip_objective, closed_form=analytic.clipped_surrogate),
        LossTerm(
            "value", cfg.value_coef, value_error, actor=False, closed_form=analytic.value_loss
        ),
        LossTerm("entropy", -cfg.entropy_coef, mean_entropy, closed_form=analytic.mean_entropy),
    ]
    if cfg.symmetry_coef > 0:

        def symmetry(x: LossInputs) -> Tensor:
            return mirror_loss(model, x.batch.obs, mirror)

        terms.append(LossTerm("symmetry", cfg.symmetry_coef, symmetry))
    if cfg.bound_coef > 0:
        if not model.spec.action_space.bounded or model.squash:
            what = "--action-bounds tanh, whose mean is squashed into the box"
            if not model.squash:
                what = "discrete actions" if model.discrete else "an unbounded box"
            raise UserError(
                "--bound-coef needs a continuous action box with finite bounds, clipped "
                f"(--action-bounds clip or env); got {what}"
            )
        center, half = model.act_center, model.act_half

        def bounds(x: LossInputs) -> Tensor:
            return mean_out_of_bounds(x, center, half)

        def bounds_closed_form(x: LossInputs) -> tuple[Tensor, analytic.Grads]:
            return analytic.out_of_bounds(x, center, half)

        terms.append(LossTerm("bounds", cfg.bound_coef, bounds, closed_form=bounds_closed_form))
    return terms


def total_loss(active: Sequence[LossTerm], values: dict[str, Tensor]) -> Tensor | None:
    """The loss: the sum of each active term's value times its weight (None if none is)."""
    loss = None
    for t in active:
        loss = t.weight * values[t.name] if loss is None else loss + t.weight * values[t.name]
    return loss


class PPO:
    def __init__(
        self,
        model: ActorCritic,
        cfg: PPOConfig,
        storage: RolloutStorage,
        num_updates: int,
        generator: torch.Generator,
        mirror: Mirror | None = None,
        extra_terms: Sequence[LossTerm] = (),
    ):
        """``mirror`` is the env's left-right symmetry, for the mirror loss; ``extra_terms``
        are added to the loss as they are."""
        self.model, self.cfg, self.storage = model, cfg, storage
        self.terms = [*ppo_loss_terms(cfg, model, mirror), *extra_terms]
        self.optimizer = Adam(model.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
        self.num_updates = max(num_updates, 1)
        self.generator = generator
        self.lr = cfg.lr
        self.clip_eps = cfg.clip_eps
        self.updates_done = 0
        self.adv_var, self.adv_var_count = 0.0, 0  # for advantage_norm="running"
        self.world = 1  # ranks whose gradients are averaged (torchrun)
        self.closed_form = self._closed_form()

    def _closed_form(self) -> analytic.ClosedForm | None:
        """The accelerator if --gradients allows it and it covers this loss and model."""
        mode = self.cfg.gradients
        reason = analytic.unsupported(self.model, self.terms)
        if mode == "analytic" and reason is not None:
            raise UserError(
                f"--gradients analytic: {reason}; use --gradients auto (autograd where the "
                "closed form does not apply) or autograd"
            )
        if mode == "autograd" or reason is not None:
            self.gradient_path = "autograd" + ("" if reason is None else f" ({reason})")
            return None
        self.gradient_path = "closed form (physiflow.rl.analytic)"
        return analytic.ClosedForm(self.model)

    # -- sampling -----------------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        return self.model.act(obs)

    @torch.no_grad()
    def bootstrap_truncated(self, t: int, final_obs: dict[str, Tensor], truncated: Tensor) -> None:
        """Store V(final observation) for envs cut by the time limit at step t."""
        if truncated.any():
            idx = truncated.nonzero(as_tuple=True)[0]
            value = self.model.value({g: x[idx] for g, x in final_obs.items()})
            self.storage.bootstrap[t, idx] = value

    @torch.no_grad()
    def compute_returns(self, last_obs: dict[str, Tensor]) -> None:
        if self.cfg.advantage == "mc":
            self.storage.compute_mc_returns(self.cfg.gamma)
        else:
            last_values = self.model.value(last_obs)
            self.storage.compute_gae(last_values, self.cfg.gamma, self.cfg.gae_lambda)
            if self.cfg.advantage_norm == "rollout":
                self.storage.normalize_advantages()
            elif self.cfg.advantage_norm == "running":
                # the mean of every rollout's advantage variance so far
                var, n = self.storage.advantage_variance(), self.adv_var_count
                self.adv_var = var if n == 0 else (self.adv_var * n + var) / (n + 1)
                self.adv_var_count = n + 1
                self.storage.normalize_advantages(std=self.adv_var**0.5)

    # -- learning -----------------------------------------------------------------------------
    def _schedule(self) -> None:
        if self.cfg.lr_schedule == "linear":
            frac = 1.0 - self.updates_done / self.num_updates
            self.lr = self.cfg.lr * frac
            if self.cfg.anneal_clip:
                self.clip_eps = self.cfg.clip_eps * frac
        self.optimizer.lr = self.lr

    def update(self) -> dict[str, float]:
        """K epochs of minibatch gradient steps on the stored rollout; returns mean statistics."""
        cfg = self.cfg
        self._schedule()
        clip_eps = max(self.clip_eps, 1e-8)
        losses = []  # per minibatch: every term's value
        epoch_stats = []  # per epoch: approx KL, clip fraction
        active = self.active_terms()
        for _ in range(cfg.epochs):
            log_ratios = []
            for mb in self.storage.minibatches(cfg.minibatch_size, self.generator):
                self.optimizer.zero_grad()
                log_probs, values = self._gradients(mb, clip_eps, active)
                self._all_reduce_grads()
                if cfg.max_grad_norm is not None:
                    nn.utils.clip_grad_norm_(self.optimizer.params, cfg.max_grad_norm)
                self.optimizer.step()
                # Statistics are reduced once per epoch: per minibatch they would cost as
                # much as a layer's gradient.
                losses.append(torch.stack([values[t.name] for t in self.terms]))
                log_ratios.append(log_probs - mb.log_probs)
            with torch.no_grad():
                log_ratio = torch.cat(log_ratios)
                ratio_1 = log_ratio.exp() - 1.0
                # KL(old || new) ~ E[(r - 1) - log r] over the epoch's samples
                epoch_kl = (ratio_1 - log_ratio).mean()
                epoch_stats.append(
                    torch.stack([epoch_kl, (ratio_1.abs() > clip_eps).float().mean()])
                )
            # One sync per epoch, not per minibatch; all ranks take the same decision.
            if self.world > 1:
                import torch.distributed as dist

                dist.all_reduce(epoch_kl)
                epoch_kl = epoch_kl / self.world
            mean_kl = float(epoch_kl)
            if cfg.lr_schedule == "kl" and not self.warming_up:
                # During the critic warm-up the actor does not move, so KL = 0 would only
                # inflate the step size for the first real update.
                self._adapt_lr(mean_kl)
            if cfg.target_kl is not None and mean_kl > cfg.target_kl:
                break
        self.updates_done += 1
        names = [t.name for t in self.terms]
        means = dict(zip(names, torch.stack(losses).mean(0).tolist(), strict=True))
        kl, clip_frac = torch.stack(epoch_stats).mean(0).tolist()
        stats = {f"loss/{name}": value for name, value in means.items()}
        # logged as they always were: the policy's loss -L^CLIP, and the entropy itself
        stats["loss/policy"] = -means["policy"]
        stats["entropy"] = stats.pop("loss/entropy")
        return stats | {
            "approx_kl": kl,
            "clip_fraction": clip_frac,
            "epochs": float(len(epoch_stats)),
            "lr": self.lr,
            "clip_eps": clip_eps,
        }

    def active_terms(self) -> list[LossTerm]:
        """The terms of this update's loss: those with a weight, and during the critic warm-up
        (the actor waits for a useful critic) only those that do not train the policy."""
        return [t for t in self.terms if t.weight != 0 and not (self.warming_up and t.actor)]

    @property
    def warming_up(self) -> bool:
        return self.updates_done < self.cfg.critic_warmup_iterations

    def _advantages(self, mb: Batch, values: Tensor) -> Tensor:
        if self.cfg.advantage == "mc":
            return mb.returns - values.detach()
        advantages = mb.advantages  # normalised over the rollout, if at all
        if self.cfg.advantage_norm == "minibatch":
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        return advantages

    def _inputs(self, mb: Batch, clip_eps: float, out, log_probs, entropy, values) -> LossInputs:
        return LossInputs(
            batch=mb,
            actor_out=out,
            log_probs=log_probs,
            entropy=entropy,
            values=values,
            advantages=self._advantages(mb, values),
            clip_eps=clip_eps,
            old_values=mb.values if self.cfg.clip_value else None,
        )

    def _gradients(
        self, mb: Batch, clip_eps: float, active: list[LossTerm]
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Set every parameter's ``.grad`` to d loss/d theta, loss = the sum of the ``active``
        terms, each times its weight; return log pi(a|s) and every term's value, detached."""
        if self.closed_form is not None:
            return self.closed_form.gradients(
                mb, self.terms, active, lambda *out: self._inputs(mb, clip_eps, *out)
            )
        out, values = self.model.heads(mb.obs)
        log_probs, entropy = self.model.log_prob_entropy(out, mb.actions)
        x = self._inputs(mb, clip_eps, out, log_probs, entropy, values)
        values = {t.name: t.fn(x) for t in active}
        with torch.no_grad():  # the others are only logged: no graph for them
            values.update({t.name: t.fn(x) for t in self.terms if t.name not in values})
        loss = total_loss(active, values)
        if loss is not None:
            loss.backward()
        return log_probs.detach(), {name: v.detach() for name, v in values.items()}

    def _adapt_lr(self, kl: float) -> None:
        # rsl_rl's rule: shrink fast when the policy moved too far, grow when it barely moved.
        if kl > 2.0 * self.cfg.desired_kl:
            self.lr = max(1e-5, self.lr / 1.5)
        elif kl < self.cfg.desired_kl / 2.0:
            self.lr = min(1e-2, self.lr * 1.5)
        self.optimizer.lr = self.lr

    def _all_reduce_grads(self) -> None:
        if self.world == 1:
            return
        import torch.distributed as dist

        grads = [p.grad for p in self.optimizer.params if p.grad is not None]
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()
