"""Actor-critic networks (text §3.1.2): the actor outputs pi_theta(a|s), the critic V(s; w).

Two layouts: ``shared`` is the text's network (one Linear-128 + ReLU trunk feeding a softmax
actor head and a linear critic head); ``separate`` gives actor and critic their own MLPs, which
is what works best in practice for continuous control (Andrychowicz et al. 2021,
https://arxiv.org/abs/2006.05990). The critic may read more observation groups than the actor
(an asymmetric actor-critic: ``privileged`` state for the critic only).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from physiflow.envs.base import ActionSpace
from physiflow.rl.distributions import Categorical, ClippedGaussian, DiagGaussian
from physiflow.rl.normalizer import RunningNorm

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


@dataclass(frozen=True)
class ModelSpec:
    """Everything needed to rebuild an ActorCritic; stored in every checkpoint."""

    obs_shapes: dict[str, tuple[int, ...]]
    action_space: ActionSpace
    actor_obs: tuple[str, ...] = ("policy",)
    critic_obs: tuple[str, ...] = ("policy",)
    layout: str = "separate"
    hidden_sizes: tuple[int, ...] = (64, 64)
    critic_hidden_sizes: tuple[int, ...] | None = None
    """The critic's hidden layers, where they differ from the actor's (``separate`` only)."""
    activation: str = "tanh"
    init_log_std: float | tuple[float, ...] = 0.0
    """Initial log-std of the Gaussian: one value for every action dimension, or one each."""
    normalize_obs: bool = False
    action_bounds: str = "env"
    """How a Gaussian sample u becomes the action the env executes, and which log pi(a|s)
    PPO uses. ``env``: u itself, which an env with a bounded box clips; PPO scores u (SB3,
    CleanRL). ``clip``: the policy clips u to the box and PPO scores the clipped action
    (``ClippedGaussian``). ``tanh``: low + (tanh(u) + 1) (high - low) / 2, scored as u, whose
    log-density differs from the executed action's by a Jacobian that cancels in PPO's ratio."""

    def __post_init__(self) -> None:
        if self.layout not in ("separate", "shared"):
            raise ValueError(f"layout must be 'separate' or 'shared', got {self.layout!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        if self.layout == "shared" and self.critic_hidden_sizes is not None:
            raise ValueError("a shared trunk has one set of hidden sizes for both heads")
        if self.layout == "shared" and self.actor_obs != self.critic_obs:
            raise ValueError("a shared trunk needs the same observation groups for both heads")
        for group in (*self.actor_obs, *self.critic_obs):
            if group not in self.obs_shapes:
                raise ValueError(f"observation group {group!r} not in {sorted(self.obs_shapes)}")
        if self.action_bounds not in ("env", "clip", "tanh"):
            raise ValueError(
                f"action_bounds must be 'env', 'clip' or 'tanh', got {self.action_bounds!r}"
            )
        if self.action_bounds != "env" and not self.action_space.bounded:
            raise ValueError(
                f"action_bounds {self.action_bounds!r} needs a continuous action box "
                "with finite bounds"
            )
        if isinstance(self.init_log_std, tuple) and len(self.init_log_std) != self.action_space.dim:
            raise ValueError(
                f"init_log_std has {len(self.init_log_std)} values for "
                f"{self.action_space.dim} action dimensions"
            )

    def in_dim(self, groups: tuple[str, ...]) -> int:
        return sum(math.prod(self.obs_shapes[g]) for g in groups)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> ModelSpec:
        d = dict(d)
        a = dict(d.pop("action_space"))
        for k in ("shape", "low", "high"):
            a[k] = tuple(a[k])
        if isinstance(d.get("init_log_std"), list):
            d["init_log_std"] = tuple(d["init_log_std"])
        return ModelSpec(
            obs_shapes={g: tuple(s) for g, s in d.pop("obs_shapes").items()},
            action_space=ActionSpace(**a),
            actor_obs=tuple(d.pop("actor_obs")),
            critic_obs=tuple(d.pop("critic_obs")),
            hidden_sizes=tuple(d.pop("hidden_sizes")),
            critic_hidden_sizes=None
            if (c := d.pop("critic_hidden_sizes", None)) is None
            else tuple(c),
            **d,
        )


class MLP(nn.Sequential):
    """Linear layers with an activation between them, orthogonally initialised: sqrt(2) on
    hidden layers, ``out_gain`` on the output layer (0.01 for the policy so that it starts near
    uniform, 1 for the value)."""

    def __init__(
        self,
        in_dim: int,
        hidden: tuple[int, ...],
        out_dim: int,
        act: str,
        out_gain: float,
        final_activation: bool = False,
    ):
        layers: list[nn.Module] = []
        dims = (in_dim, *hidden)
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            layers += [_orthogonal(nn.Linear(d_in, d_out), math.sqrt(2)), ACTIVATIONS[act]()]
        layers.append(_orthogonal(nn.Linear(dims[-1], out_dim), out_gain))
        if final_activation:
            layers.append(ACTIVATIONS[act]())
        super().__init__(*layers)


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class ActorCritic(nn.Module):
    """pi_theta(a|s) and V(s). Inputs are dicts of observation groups, already normalised by
    ``normalize`` (the runner stores normalised observations so the update sees exactly what
    the rollout saw)."""

    def __init__(self, spec: ModelSpec):
        super().__init__()
        self.spec = spec
        self.discrete = spec.action_space.kind == "discrete"
        act_dim = spec.action_space.dim
        groups = sorted(set(spec.actor_obs) | set(spec.critic_obs))
        self.obs_norm = nn.ModuleDict(
            {g: RunningNorm(spec.obs_shapes[g]) for g in groups} if spec.normalize_obs else {}
        )
        actor_in, critic_in = spec.in_dim(spec.actor_obs), spec.in_dim(spec.critic_obs)
        if spec.layout == "shared":
            width = spec.hidden_sizes[-1]
            self.trunk = MLP(
                actor_in,
                spec.hidden_sizes[:-1],
                width,
                spec.activation,
                math.sqrt(2),
                final_activation=True,
            )
            self.actor = _orthogonal(nn.Linear(width, act_dim), 0.01)
            self.critic = _orthogonal(nn.Linear(width, 1), 1.0)
        else:
            self.trunk = None
            self.actor = MLP(actor_in, spec.hidden_sizes, act_dim, spec.activation, 0.01)
            critic_hidden = spec.critic_hidden_sizes or spec.hidden_sizes
            self.critic = MLP(critic_in, critic_hidden, 1, spec.activation, 1.0)
        if not self.discrete:
            self.log_std = nn.Parameter(
                torch.full((act_dim,), spec.init_log_std)
                if isinstance(spec.init_log_std, float | int)
                else torch.tensor(spec.init_log_std, dtype=torch.float32)
            )
        self.bounds = spec.action_bounds
        self.squash = self.bounds == "tanh"
        self.clip = self.bounds == "clip"
        if spec.action_space.bounded:  # the box (not saved: the spec has it)
            low = torch.tensor(spec.action_space.low, dtype=torch.float32)
            high = torch.tensor(spec.action_space.high, dtype=torch.float32)
            self.register_buffer("act_low", low, persistent=False)
            self.register_buffer("act_high", high, persistent=False)
            self.register_buffer("act_center", (high + low) / 2, persistent=False)
            self.register_buffer("act_half", (high - low) / 2, persistent=False)

    # -- observation handling -------------------------------------------------------------
    def normalize(self, obs: dict[str, Tensor]) -> dict[str, Tensor]:
        if not self.obs_norm:
            return obs
        return {g: self.obs_norm[g](x) if g in self.obs_norm else x for g, x in obs.items()}

    def observe(self, obs: dict[str, Tensor], skip: tuple[str, ...] = ()) -> None:
        """Accumulate statistics of every group but those in ``skip`` (frozen ones)."""
        for g, norm in self.obs_norm.items():
            if g not in skip:
                norm.observe(obs[g])

    def commit_normalizers(self) -> None:
        for norm in self.obs_norm.values():
            norm.commit()

    @staticmethod
    def _cat(obs: dict[str, Tensor], groups: tuple[str, ...]) -> Tensor:
        if len(groups) == 1:
            return obs[groups[0]].flatten(1)
        return torch.cat([obs[g].flatten(1) for g in groups], dim=-1)

    # -- heads ------------------------------------------------------------------------------
    def heads(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(actor output, value) in one pass; the actor output is logits or the Gaussian mean."""
        if self.trunk is not None:
            h = self.trunk(self._cat(obs, self.spec.actor_obs))
            return self.actor(h), self.critic(h).squeeze(-1)
        out = self.actor(self._cat(obs, self.spec.actor_obs))
        return out, self.critic(self._cat(obs, self.spec.critic_obs)).squeeze(-1)

    def value(self, obs: dict[str, Tensor]) -> Tensor:
        if self.trunk is not None:
            return self.critic(self.trunk(self._cat(obs, self.spec.actor_obs))).squeeze(-1)
        return self.critic(self._cat(obs, self.spec.critic_obs)).squeeze(-1)

    def act(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Sample a ~ pi(.|s); return (action, log pi(a|s), V(s))."""
        out, value = self.heads(obs)
        if self.discrete:
            action = Categorical.sample(out)
            return action, Categorical.log_prob(out, action), value
        if self.clip:
            action = ClippedGaussian.sample(out, self.log_std, self.act_low, self.act_high)
        else:
            action = DiagGaussian.sample(out, self.log_std)
        return action, self.log_prob_entropy(out, action)[0], value

    def log_prob_entropy(self, out: Tensor, actions: Tensor) -> tuple[Tensor, Tensor]:
        """(log pi(a|s), entropy of pi(.|s)) from the actor output (logits or the mean)."""
        if self.discrete:
            return Categorical.log_prob(out, actions), Categorical.entropy(out)
        # (clipped, the entropy is the unclipped Gaussian's: a mixed distribution has none)
        if self.clip:
            log_p = ClippedGaussian.log_prob(
                out, self.log_std, actions, self.act_low, self.act_high
            )
        else:
            log_p = DiagGaussian.log_prob(out, self.log_std, actions)
        return log_p, DiagGaussian.entropy(out, self.log_std)

    def evaluate(self, obs: dict[str, Tensor], actions: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(log pi(a|s), entropy of pi(.|s), V(s)) for stored actions, with gradients."""
        out, value = self.heads(obs)
        return *self.log_prob_entropy(out, actions), value

    def actor_output(self, obs: dict[str, Tensor]) -> Tensor:
        """The actor head alone (logits or the Gaussian mean) for normalised observations."""
        if self.trunk is not None:
            return self.actor(self.trunk(self._cat(obs, self.spec.actor_obs)))
        return self.actor(self._cat(obs, self.spec.actor_obs))

    def act_inference(self, obs: dict[str, Tensor]) -> Tensor:
        """The deterministic action (argmax, or the mean clipped or squashed into the box as
        ``action_bounds`` says) for normalised observations."""
        out = self.actor_output(obs)
        if self.discrete:
            return Categorical.mode(out)
        if self.clip:
            return ClippedGaussian.mode(out, self.act_low, self.act_high)
        return self.env_action(DiagGaussian.mode(out))

    def env_action(self, u: Tensor) -> Tensor:
        """The action the env executes for what ``act`` returned and PPO stores: that
        itself, or (``tanh``) its squash into the action box."""
        if not self.squash:
            return u
        return self.act_center + self.act_half * torch.tanh(u)

    def executed_log_prob(self, out: Tensor, u: Tensor) -> Tensor:
        """log pi(a|s) of the action a = env_action(u) that the env executes, for what
        ``act`` returned (``u``). ``clip``: what PPO uses. ``tanh``: a density over the box,
        the Gaussian's log-density of u minus log |da/du| (the change of variables); PPO's
        ratio of two such values equals the ratio of the Gaussian's, since u and so the
        Jacobian are the same in both. ``env``: the unclipped sample's, which is what the env
        executes only inside the box."""
        log_p = self.log_prob_entropy(out, u)[0]
        if not self.squash:
            return log_p
        # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), exact and stable for large |u|
        log_dtanh = 2.0 * (math.log(2.0) - u - torch.nn.functional.softplus(-2.0 * u))
        return log_p - (torch.log(self.act_half) + log_dtanh).sum(-1)

    def mirror_obs(self, obs: dict[str, Tensor], mirror) -> dict[str, Tensor]:
        """The actor's normalised observations of the mirrored state: each group is
        de-normalised, reflected and normalised again (the running statistics are not
        themselves symmetric)."""
        out = {}
        for g in self.spec.actor_obs:
            norm = self.obs_norm[g] if g in self.obs_norm else None  # noqa: SIM401 (ModuleDict)
            raw = norm.inverse(obs[g]) if norm is not None else obs[g]
            reflected = mirror.obs[g](raw)
            out[g] = norm(reflected) if norm is not None else reflected
        return out

    def policy(self, obs: dict[str, Tensor]) -> Tensor:
        """Raw observations in, deterministic action out: what deployment and export call."""
        return self.act_inference(self.normalize(obs))
