"""PPO-Clip (Schulman et al. 2017, https://arxiv.org/abs/1707.06347), text §3.2.3.

The algorithm owns the model, optimizer and storage: ``act`` during sampling,
``process_env_step`` after each env step, ``compute_returns`` (GAE, step 2 of the text's flow)
and ``update`` (steps 3 and 4: maximise L^CLIP, minimise L^VF) once per rollout.
"""

from __future__ import annotations

import torch
from torch import Tensor

from physiflow.core import clipped_surrogate, importance_ratio, value_loss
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
        self.world = 1  # ranks whose gradients are averaged (torchrun)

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
            if self.cfg.normalize_advantages and self.cfg.advantage_norm == "rollout":
                self.storage.normalize_advantages()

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
        # policy objective, value loss, entropy, approx KL, clip fraction, minibatches, mirror
        stats = torch.zeros(7, device=device)
        zero, one = torch.zeros((), device=device), torch.ones((), device=device)
        epochs_run = 0
        warming_up = self.updates_done < cfg.critic_warmup_iterations  # the critic alone
        for _ in range(cfg.epochs):
            epoch_kl = torch.zeros((), device=device)
            epoch_n = 0
            for mb in self.storage.minibatches(cfg.minibatch_size, self.generator):
                log_probs, entropy, values = self.model.evaluate(mb.obs, mb.actions)
                if cfg.advantage == "mc":
                    advantages = mb.returns - values.detach()
                else:
                    advantages = mb.advantages  # normalised over the rollout, if at all
                    if cfg.normalize_advantages and cfg.advantage_norm == "minibatch":
                        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)

                ratio = importance_ratio(log_probs, mb.log_probs)
                policy_obj = clipped_surrogate(ratio, advantages, clip_eps)
                v_loss = value_loss(
                    values, mb.returns, mb.values if cfg.clip_value else None, clip_eps
                )
                ent = entropy.mean()
                sym = zero
                if warming_up:
                    loss = cfg.value_coef * v_loss  # the actor waits for a useful critic
                else:
                    loss = -policy_obj + cfg.value_coef * v_loss - cfg.entropy_coef * ent
                    if cfg.symmetry_coef > 0:
                        sym = mirror_loss(self.model, mb.obs, self.mirror)
                        loss = loss + cfg.symmetry_coef * sym

                self.optimizer.zero_grad()
                loss.backward()
                self._all_reduce_grads()
                if cfg.max_grad_norm is not None:
                    clip_grad_norm(self.optimizer.params, cfg.max_grad_norm)
                self.optimizer.step()

                with torch.no_grad():
                    log_ratio = log_probs - mb.log_probs
                    kl = ((log_ratio.exp() - 1.0) - log_ratio).mean()
                    clip_frac = ((ratio - 1.0).abs() > clip_eps).float().mean()
                    stats += torch.stack([policy_obj, v_loss, ent, kl, clip_frac, one, sym])
                    epoch_kl = epoch_kl + kl
                    epoch_n += 1
            epochs_run += 1
            # One sync per epoch, not per minibatch; all ranks take the same decision.
            epoch_kl = epoch_kl / max(epoch_n, 1)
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
        n = max(float(stats[5]), 1.0)
        extra = {"loss/symmetry": float(stats[6]) / n} if cfg.symmetry_coef > 0 else {}
        return extra | {
            "loss/policy": -float(stats[0]) / n,
            "loss/value": float(stats[1]) / n,
            "entropy": float(stats[2]) / n,
            "approx_kl": float(stats[3]) / n,
            "clip_fraction": float(stats[4]) / n,
            "epochs": float(epochs_run),
            "lr": self.lr,
            "clip_eps": clip_eps,
        }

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
