"""PPO-Clip (Schulman et al. 2017, https://arxiv.org/abs/1707.06347), text §3.2.3.

The algorithm owns the model, optimizer and storage: ``act`` during sampling,
``process_env_step`` after each env step, ``compute_returns`` (GAE, step 2 of the text's flow)
and ``update`` (steps 3 and 4: maximise L^CLIP, minimise L^VF) once per rollout.
"""

from __future__ import annotations

import torch
from torch import Tensor

from physiflow.core import (
    clipped_surrogate,
    clipped_surrogate_and_grad,
    importance_ratio,
    value_loss,
    value_loss_and_grad,
)
from physiflow.envs.base import Mirror
from physiflow.rl.config import PPOConfig
from physiflow.rl.models import ActorCritic
from physiflow.rl.optim import Adam, clip_grad_norm
from physiflow.rl.storage import RolloutStorage


def mirror_loss(model: ActorCritic, obs: dict[str, Tensor], mirror: Mirror) -> Tensor:
    """||mu(M_s s) - M_a mu(s)||^2, averaged over samples and action dimensions, for
    normalised observations ``obs``; gradients flow through both actor passes."""
    out = model.actor_output(obs)
    mirrored = model.actor_output(model.mirror_obs(obs, mirror))
    return ((mirrored - mirror.action(out)) ** 2).mean()


class PPO:
    def __init__(
        self,
        model: ActorCritic,
        cfg: PPOConfig,
        storage: RolloutStorage,
        num_updates: int,
        generator: torch.Generator,
        mirror: Mirror | None = None,
    ):
        self.model, self.cfg, self.storage = model, cfg, storage
        self.mirror = mirror  # the env's left-right symmetry, for the mirror loss
        self.optimizer = Adam(model.parameters(), lr=cfg.lr, eps=cfg.adam_eps)
        self.num_updates = max(num_updates, 1)
        self.generator = generator
        self.lr = cfg.lr
        self.clip_eps = cfg.clip_eps
        self.updates_done = 0
        self.adv_var, self.adv_var_count = 0.0, 0  # for advantage_norm="running"
        self.world = 1  # ranks whose gradients are averaged (torchrun)
        # Closed-form gradients unless a loss term needs autograd (the mirror loss).
        self.analytic = cfg.gradients == "analytic" and cfg.symmetry_coef == 0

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
            if not self.cfg.normalize_advantages:
                return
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
        device = self.storage.values.device
        zero = torch.zeros((), device=device)
        losses = []  # per minibatch: policy objective, value loss, entropy, mirror loss
        epoch_stats = []  # per epoch: approx KL, clip fraction
        warming_up = self.updates_done < cfg.critic_warmup_iterations  # the critic alone
        for _ in range(cfg.epochs):
            log_ratios = []
            for mb in self.storage.minibatches(cfg.minibatch_size, self.generator):
                self.optimizer.zero_grad()
                if self.analytic:
                    log_probs, policy_obj, v_loss, ent = self._analytic_grads(
                        mb, clip_eps, warming_up
                    )
                    sym = zero
                else:
                    log_probs, policy_obj, v_loss, ent, sym = self._autograd_grads(
                        mb, clip_eps, warming_up
                    )
                self._all_reduce_grads()
                if cfg.max_grad_norm is not None:
                    clip_grad_norm(self.optimizer.params, cfg.max_grad_norm)
                self.optimizer.step()
                # Statistics are reduced once per epoch: per minibatch they would cost as
                # much as a layer's gradient.
                losses.append(torch.stack([policy_obj, v_loss, ent, sym]))
                log_ratios.append(log_probs.detach() - mb.log_probs)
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
            if cfg.lr_schedule == "kl" and not warming_up:
                # During the critic warm-up the actor does not move, so KL = 0 would only
                # inflate the step size for the first real update.
                self._adapt_lr(mean_kl)
            if cfg.target_kl is not None and mean_kl > cfg.target_kl:
                break
        self.updates_done += 1
        loss_means = torch.stack(losses).mean(0).tolist()
        kl, clip_frac = torch.stack(epoch_stats).mean(0).tolist()
        extra = {"loss/symmetry": loss_means[3]} if cfg.symmetry_coef > 0 else {}
        return extra | {
            "loss/policy": -loss_means[0],
            "loss/value": loss_means[1],
            "entropy": loss_means[2],
            "approx_kl": kl,
            "clip_fraction": clip_frac,
            "epochs": float(len(epoch_stats)),
            "lr": self.lr,
            "clip_eps": clip_eps,
        }

    def _advantages(self, mb, values: Tensor) -> Tensor:
        if self.cfg.advantage == "mc":
            return mb.returns - values.detach()
        advantages = mb.advantages  # normalised over the rollout, if at all
        if self.cfg.normalize_advantages and self.cfg.advantage_norm == "minibatch":
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        return advantages

    def _autograd_grads(self, mb, clip_eps: float, warming_up: bool):
        """The loss -L^CLIP + c_v L^VF - c_e H (+ the mirror loss), differentiated by autograd."""
        cfg = self.cfg
        log_probs, entropy, values = self.model.evaluate(mb.obs, mb.actions)
        advantages = self._advantages(mb, values)
        ratio = importance_ratio(log_probs, mb.log_probs)
        policy_obj = clipped_surrogate(ratio, advantages, clip_eps)
        v_loss = value_loss(values, mb.returns, mb.values if cfg.clip_value else None, clip_eps)
        ent = entropy.mean()
        sym = torch.zeros((), device=values.device)
        if warming_up:
            loss = cfg.value_coef * v_loss  # the actor waits for a useful critic
        else:
            loss = -policy_obj + cfg.value_coef * v_loss - cfg.entropy_coef * ent
            if cfg.symmetry_coef > 0:
                sym = mirror_loss(self.model, mb.obs, self.mirror)
                loss = loss + cfg.symmetry_coef * sym
        loss.backward()
        return log_probs, policy_obj.detach(), v_loss.detach(), ent.detach(), sym.detach()

    @torch.no_grad()
    def _analytic_grads(self, mb, clip_eps: float, warming_up: bool):
        """The same loss's gradient in closed form: the chain rule from d loss/d log pi(a|s),
        d loss/dH and d loss/dV down through the networks. For these small networks autograd's
        bookkeeping costs more than the arithmetic: on CartPole's 64x64 actor-critic at
        minibatch 64 this takes about half autograd's time (``tests/rl/test_pieces.py``
        checks the two agree)."""
        cfg = self.cfg
        log_probs, entropy, values, cache = self.model.evaluate_cached(mb.obs, mb.actions)
        advantages = self._advantages(mb, values)
        ratio = importance_ratio(log_probs, mb.log_probs)
        old_values = mb.values if cfg.clip_value else None
        # d log r / d log pi = 1, so the objective's derivative in log r is the one in log pi
        policy_obj, g_log_ratio = clipped_surrogate_and_grad(ratio, advantages, clip_eps)
        v_loss, g_value = value_loss_and_grad(values, mb.returns, old_values, clip_eps)
        g_value = cfg.value_coef * g_value
        g_log_prob = g_entropy = None
        if not warming_up:
            g_log_prob = -g_log_ratio
            if cfg.entropy_coef > 0:
                g_entropy = torch.full_like(entropy, -cfg.entropy_coef / entropy.numel())
        self.model.backward(cache, g_log_prob, g_entropy, g_value)
        return log_probs, policy_obj, v_loss, entropy.mean()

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

        grads = self.optimizer.grads()
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()
