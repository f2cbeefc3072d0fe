"""PPO checkpoints as loaded policies (kind ``ppo``): act, check an env, export, warm-start."""

from __future__ import annotations

from pathlib import Path

import torch

from physiflow.errors import UserError
from physiflow.rl.evaluate import check_spec, policy_actor
from physiflow.rl.models import ActorCritic, ModelSpec
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.loaders import DEFAULT_OPTIONS, ActOptions


class PPOPolicy:
    kind = "ppo"
    eval_batch = 128

    def __init__(self, c: ckpt.Checkpoint, device: str = "cpu"):
        try:
            spec = ModelSpec.from_dict(c.meta["model_spec"])
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(
                f"checkpoint {c.path}: meta.json has no valid model_spec ({e})"
            ) from None
        self.checkpoint = c
        self.model = ActorCritic(spec)
        ckpt.load_into(self.model, c.model, c.path)
        self.model.to(device).eval()

    @property
    def env(self) -> str | None:
        return self.checkpoint.meta.get("env") or self.checkpoint.config.get("env")

    @property
    def reference(self) -> str:
        """``ActionSpace.reference`` of the env it learned in: the task option its actions
        need ("" for most)."""
        return self.model.spec.action_space.reference

    def check_env(self, spec, env_name: str) -> None:
        check_spec(self.model.spec, spec, env_name)

    def actor(self, env, options: ActOptions = DEFAULT_OPTIONS):
        return policy_actor(self.model, options.deterministic)

    def export_onnx(self, output: Path) -> None:
        from physiflow.rl.export import export_onnx

        export_onnx(self.model, output)

    def warm_start(self, model: ActorCritic) -> tuple[str, ...]:
        """``--init-actor`` from a PPO run; returns the observation groups whose statistics
        must stay frozen (none: PPO's own statistics adapt)."""
        init_from_ppo(model, self.checkpoint)
        return ()


def init_from_ppo(model: ActorCritic, c: ckpt.Checkpoint, adapt_count: float = 1e4) -> None:
    """Warm-start from a PPO checkpoint on a task whose observations extend the old ones:
    the old actor's groups come first in the new actor, and each old group is a prefix of
    the new group of that name (``g1-stand``'s ``policy`` is a prefix of ``g1-balance``'s,
    which appends the arm references; a ``policy`` actor may become ``policy`` +
    ``privileged``). First-layer weights of the new input columns start at zero, so actor
    and critic compute exactly the old outputs on the old inputs; the rest is copied. The
    normalisers keep their statistics but their count is capped at ``adapt_count`` so the
    statistics adapt to the new task's observation distribution within a few rollouts."""
    old = ModelSpec.from_dict(c.meta["model_spec"])
    m = model.spec

    def prefix(old_groups, new_groups) -> bool:
        return tuple(new_groups[: len(old_groups)]) == tuple(old_groups) and all(
            len(old.obs_shapes[g]) == len(m.obs_shapes[g]) == 1
            and old.obs_shapes[g][0] <= m.obs_shapes[g][0]
            for g in old_groups
        )

    body = (old.layout, old.hidden_sizes, old.activation, old.action_space.dim)
    if (
        m.layout != "separate"
        or body != (m.layout, m.hidden_sizes, m.activation, m.action_space.dim)
        or not prefix(old.actor_obs, m.actor_obs)
    ):
        raise UserError(
            f"--init-actor {c.path}: PPO actor (layout, hidden, activation, actions) = {body} "
            f"reading {old.actor_obs} {[old.obs_shapes[g] for g in old.actor_obs]} cannot "
            f"start {(m.layout, m.hidden_sizes, m.activation, m.action_space.dim)} reading "
            f"{m.actor_obs}: the body must match and the old groups must come first"
        )
    state, own = c.model, model.state_dict()

    def columns(groups, spec) -> dict[str, int]:
        out, at = {}, 0
        for g in groups:
            out[g], at = at, at + spec.obs_shapes[g][0]
        return out

    with torch.no_grad():
        for net, old_groups, new_groups in (
            ("actor", old.actor_obs, m.actor_obs),
            ("critic", old.critic_obs, m.critic_obs),
        ):
            if net == "critic" and not prefix(old_groups, new_groups):
                continue  # a critic reading other groups starts fresh
            for key in [k for k in state if k.startswith(f"{net}.")]:
                if key == f"{net}.0.weight":
                    w = torch.zeros_like(own[key])
                    src, dst = columns(old_groups, old), columns(new_groups, m)
                    for g in old_groups:
                        d = old.obs_shapes[g][0]
                        w[:, dst[g] : dst[g] + d] = state[key][:, src[g] : src[g] + d]
                    own[key].copy_(w)
                else:
                    own[key].copy_(state[key])
        if "log_std" in state and "log_std" in own:
            own["log_std"].copy_(state["log_std"])
        for g, norm in model.obs_norm.items():
            if f"obs_norm.{g}.mean" not in state:
                continue
            d = min(norm.mean.shape[0], state[f"obs_norm.{g}.mean"].shape[0])
            norm.mean[:d] = state[f"obs_norm.{g}.mean"][:d]
            norm.var[:d] = state[f"obs_norm.{g}.var"][:d]
            norm.count.fill_(min(float(state[f"obs_norm.{g}.count"]), adapt_count))
