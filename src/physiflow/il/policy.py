"""Behaviour-cloning and student checkpoints as loaded policies (kinds ``bc`` and ``student``)."""

from __future__ import annotations

import numpy as np
import torch

from physiflow.errors import UserError
from physiflow.il.bc import BCPolicy, BCSpec, TemporalEnsembler
from physiflow.rl.models import ActorCritic
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.loaders import DEFAULT_OPTIONS, ActOptions, check_actions, check_obs


def load_bc(c: ckpt.Checkpoint) -> BCPolicy:
    d = dict(c.meta["bc_spec"])
    d["hidden_sizes"] = tuple(d["hidden_sizes"])
    model = BCPolicy(BCSpec(**d))
    ckpt.load_into(model, c.model, c.path)
    return model.eval()


def bc_actor(model: BCPolicy, m: float = 0.01):
    """obs dict -> action; chunked policies run through a TemporalEnsembler (one per batch of
    envs, created on the first call)."""
    ensembler = None

    @torch.no_grad()
    def act(obs: dict[str, np.ndarray]) -> np.ndarray:
        nonlocal ensembler
        chunk = model(torch.from_numpy(obs["policy"]))
        if model.spec.chunk == 1:
            return chunk[:, 0].numpy()
        if ensembler is None or ensembler.buffer.shape[1] != chunk.shape[0]:
            ensembler = TemporalEnsembler(
                chunk.shape[0], model.spec.chunk, model.spec.action_dim, m
            )
        return ensembler(chunk).numpy()

    return act


def student_input(obs: dict[str, np.ndarray], groups: tuple[str, ...]) -> np.ndarray:
    """One step of what a student reads: the observation ``groups`` side by side."""
    if len(groups) == 1:
        return obs[groups[0]]
    return np.concatenate([obs[g] for g in groups], axis=1)


class StudentActor:
    """obs dict -> action: the student with its observation history (of the ``groups`` it
    reads, side by side). ``reset()`` starts the history again (a new episode in the same env:
    no observations of the last one in it)."""

    def __init__(self, model: BCPolicy, history: int, groups: tuple[str, ...] = ("policy",)):
        self.model, self.history, self.groups = model, history, groups
        self.hist = None

    def reset(self) -> None:
        self.hist = None

    @torch.no_grad()
    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        p = student_input(obs, self.groups)
        if self.hist is None or self.hist.buf.shape[0] != len(p):
            from physiflow.il.distill import History

            self.hist = History(len(p), p.shape[1], self.history)
            self.hist.reset(p)
        x = self.hist.push(p)
        return self.model(torch.from_numpy(x))[:, 0].numpy()


class BCLoaded:
    kind = "bc"
    eval_batch = 128

    def __init__(self, c: ckpt.Checkpoint, device: str = "cpu"):
        self.checkpoint = c
        self.model = load_bc(c)

    @property
    def env(self) -> str | None:
        return self.checkpoint.meta.get("env")

    @property
    def obs_dim(self) -> int:
        return self.model.spec.obs_dim

    @property
    def reference(self) -> str:
        """``ActionSpace.reference`` of the env it learned in ("" for most)."""
        return self.checkpoint.meta.get("action_reference", "")

    def check_env(self, spec, env_name: str) -> None:
        check_obs(spec, env_name, "policy", (self.obs_dim,), f"{self.kind} policy")
        check_actions(
            spec, env_name, self.model.spec.action_dim, f"{self.kind} policy", self.reference
        )

    def actor(self, env, options: ActOptions = DEFAULT_OPTIONS):
        return bc_actor(self.model)

    def warm_start(self, model: ActorCritic) -> tuple[str, ...]:
        """``--init-actor`` from a behaviour-cloning run. Returns the actor's groups: a cloned
        actor keeps the observation statistics it was fitted with — if they drifted with the
        states PPO's exploration visits, the cloned skill would decay before the actor had been
        updated once."""
        init_actor_from_bc(model, self.model, self.checkpoint.path)
        return tuple(model.spec.actor_obs)


class StudentLoaded(BCLoaded):
    kind = "student"

    @property
    def history(self) -> int:
        return int(self.checkpoint.meta["history"])

    @property
    def groups(self) -> tuple[str, ...]:
        """The observation groups it reads (students from before the choice read ``policy``)."""
        return tuple(self.checkpoint.meta.get("obs_groups", ("policy",)))

    @property
    def obs_dim(self) -> int:
        return self.model.spec.obs_dim // self.history

    def check_env(self, spec, env_name: str) -> None:
        if self.groups == ("policy",):
            return super().check_env(spec, env_name)
        missing = [g for g in self.groups if g not in spec.obs_shapes]
        got = sum(spec.obs_shapes[g][0] for g in self.groups if g not in missing)
        if missing or got != self.obs_dim:
            raise UserError(
                f"student policy reads observation groups {', '.join(self.groups)} of "
                f"{self.obs_dim} values together, but {env_name} gives "
                f"{'no ' + ', '.join(missing) if missing else got} "
                f"(observation groups: {', '.join(sorted(spec.obs_shapes))})"
            )
        check_actions(
            spec, env_name, self.model.spec.action_dim, f"{self.kind} policy", self.reference
        )

    def actor(self, env, options: ActOptions = DEFAULT_OPTIONS):
        return StudentActor(self.model, self.history, self.groups)

    def warm_start(self, model: ActorCritic) -> tuple[str, ...]:
        raise UserError(
            f"--init-actor {self.checkpoint.path}: a student reads an observation history, "
            "a PPO actor one observation; expected a behaviour-cloning or PPO run"
        )


def init_actor_from_bc(model: ActorCritic, bc: BCPolicy, source) -> None:
    """Copy a behaviour-cloning policy into the PPO actor exactly: the BC network's layers
    become the actor's, its action de-normalisation is folded into the last layer, and its
    observation statistics become the actor's observation normaliser."""
    s, m = bc.spec, model.spec
    want = (m.in_dim(m.actor_obs), m.action_space.dim, m.hidden_sizes, m.activation)
    got = (s.obs_dim, s.action_dim, tuple(s.hidden_sizes), s.activation)
    if m.layout != "separate" or s.chunk != 1 or want != got:
        raise UserError(
            f"--init-actor {source}: BC policy (obs, action, hidden, activation) = {got}, "
            f"chunk {s.chunk}; the PPO actor needs {want}, chunk 1, separate layout"
        )
    if len(m.actor_obs) != 1 or "policy" not in model.obs_norm:
        raise UserError("--init-actor needs --normalize-obs and an actor that reads 'policy'")
    with torch.no_grad():
        bc_linears = [l for l in bc.net if isinstance(l, torch.nn.Linear)]
        actor_linears = [l for l in model.actor if isinstance(l, torch.nn.Linear)]
        for src, dst in zip(bc_linears, actor_linears, strict=True):
            dst.weight.copy_(src.weight)
            dst.bias.copy_(src.bias)
        last = actor_linears[-1]
        last.weight.mul_(bc.action_std[:, None])
        last.bias.mul_(bc.action_std).add_(bc.action_mean)
        norm = model.obs_norm["policy"]
        norm.mean.copy_(bc.obs_mean.double())
        norm.var.copy_((bc.obs_std.double() ** 2) - norm.eps)
        norm.count.fill_(1e6)
