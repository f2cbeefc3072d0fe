"""Trained policies from checkpoints, by the ``kind`` their ``meta.json`` names.

    policy = load_policy("runs/g1-stand")          # a run directory or a checkpoint directory
    policy.check_env(env.spec, "g1-stand")          # a one-line error if it cannot drive it
    act = policy.actor(env)                         # obs dict (NumPy) -> actions (NumPy)

Every consumer — ``physiflow eval``, ``record``, ``export``, PPO's ``--init-actor``, the
hierarchy — goes through ``load_policy``; none of them branches on a kind. A new kind of
checkpoint registers a class with ``register_kind`` and is then usable everywhere.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from physiflow.errors import UserError
from physiflow.utils import checkpoint as ckpt


@dataclass(frozen=True)
class ActOptions:
    """How a loaded policy acts; each kind uses the options that apply to it."""

    deterministic: bool = True
    """Take the most likely action (PPO); sample when False."""
    replan: int = 10
    """Chunked policies (the VLA): control steps between chunk predictions."""


DEFAULT_OPTIONS = ActOptions()


class Policy(Protocol):
    """What every loaded checkpoint offers. Optional abilities (``export_onnx``,
    ``warm_start``) are methods a kind may define; ``export`` and ``warm_start`` below give a
    one-line error for kinds without them."""

    kind: ClassVar[str]
    eval_batch: ClassVar[int]
    """Episodes ``physiflow eval`` runs side by side by default."""
    checkpoint: ckpt.Checkpoint

    @property
    def env(self) -> str | None:
        """The env the policy was trained on."""
        ...

    def check_env(self, spec: Any, env_name: str) -> None:
        """A one-line ``UserError`` unless this policy can drive an env with ``spec``."""
        ...

    @property
    def reference(self) -> str:
        """The task option its actions need (``ActionSpace.reference``; "" for most)."""
        ...

    def actor(self, env: Any, options: ActOptions = DEFAULT_OPTIONS) -> Any:
        """``obs dict -> actions`` for a fresh batch of episodes of ``env``."""
        ...


# kind -> "module:Class", imported when a checkpoint of that kind is loaded
_KINDS: dict[str, str] = {
    "ppo": "physiflow.rl.policy:PPOPolicy",
    "bc": "physiflow.il.policy:BCLoaded",
    "student": "physiflow.il.policy:StudentLoaded",
    "vla": "physiflow.vla.policy:VLALoaded",
    "physiflow": "physiflow.motion.policy:PhysiFlowLoaded",
}


def register_kind(kind: str, target: str) -> None:
    """Make checkpoints whose ``meta.json`` says ``kind`` loadable: ``target`` is
    ``"module:Class"``, a class built as ``Class(checkpoint, device)``."""
    if kind in _KINDS:
        raise ValueError(f"checkpoint kind {kind!r} is already registered")
    _KINDS[kind] = target


def kinds() -> list[str]:
    return sorted(_KINDS)


def resolve_checkpoint(path: Path) -> Path:
    """A run directory means its latest checkpoint; a checkpoint directory means itself."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path} does not exist; expected a run directory or a checkpoint")
    if (path / "checkpoints").is_dir():
        latest = ckpt.latest_checkpoint(path / "checkpoints")
        if latest is None:
            raise UserError(f"run directory {path} has no complete checkpoint yet")
        return latest
    if path.is_dir() and any((path / f).exists() for f in ckpt.FILES):
        return path
    raise UserError(
        f"{path} is neither a run directory (with checkpoints/) nor a checkpoint directory "
        f"(with {', '.join(ckpt.FILES)})"
    )


def load_policy(path: Path, device: str = "cpu", expect: tuple[str, ...] = ()) -> Policy:
    """The policy in a run or checkpoint directory; ``expect`` limits the kinds accepted
    (e.g. ``("ppo",)`` where only an actor-critic will do)."""
    c = ckpt.load_checkpoint(resolve_checkpoint(path))
    kind = c.meta.get("kind", "ppo" if "model_spec" in c.meta else None)
    if kind not in _KINDS:
        raise UserError(
            f"checkpoint {c.path} is of kind {kind!r}; expected one of {', '.join(kinds())}"
        )
    if expect and kind not in expect:
        raise UserError(
            f"checkpoint {c.path} holds a {kind!r} policy; expected {' or '.join(expect)}"
        )
    module, _, name = _KINDS[kind].partition(":")
    return getattr(importlib.import_module(module), name)(c, device)


def check_env_name(policy: Policy, env_name: str, env_kwargs: dict | None = None) -> None:
    """``policy.check_env`` against a one-env probe of ``env_name`` (before anything runs)."""
    from physiflow.envs import make

    probe = make(env_name, num_envs=1, **(env_kwargs or {}))
    try:
        policy.check_env(probe.spec, env_name)
    finally:
        probe.close()


def export(policy: Policy, output: Path) -> None:
    """Write ``policy`` as a deployable file, for kinds that can be exported."""
    if not hasattr(policy, "export_onnx"):
        raise UserError(
            f"checkpoint {policy.checkpoint.path} holds a {policy.kind!r} policy, which has no "
            "ONNX export; expected a PPO checkpoint"
        )
    policy.export_onnx(output)


def warm_start(path: Path, model: Any) -> tuple[str, ...]:
    """PPO's ``--init-actor``: start ``model`` (an actor-critic) from the policy at ``path``.
    Returns the observation groups whose normaliser statistics must stay as loaded."""
    policy = load_policy(path)
    if not hasattr(policy, "warm_start"):
        raise UserError(
            f"--init-actor {path}: a {policy.kind!r} checkpoint cannot start a PPO actor; "
            "expected a behaviour-cloning or PPO run"
        )
    return policy.warm_start(model)


def check_obs(spec: Any, env_name: str, group: str, shape: tuple[int, ...], what: str) -> None:
    """A one-line error unless ``env_name`` gives observation ``group`` of ``shape``."""
    got = spec.obs_shapes.get(group)
    if got is None or tuple(got) != tuple(shape):
        raise UserError(
            f"{what} expects observation {group!r} of shape {tuple(shape)}, but {env_name} "
            f"gives {'no such group' if got is None else tuple(got)} "
            f"(observation groups: {', '.join(sorted(spec.obs_shapes))})"
        )


def check_actions(spec: Any, env_name: str, dim: int, what: str, reference: str = "") -> None:
    """A one-line error unless the policy's ``dim`` actions, offsets from ``reference``
    (``ActionSpace.reference`` of the env it was trained on), mean the same in this env."""
    if spec.action_space.dim != dim:
        raise UserError(f"{what} outputs {dim} actions, {env_name} expects {spec.action_space.dim}")
    here = getattr(spec.action_space, "reference", "")
    if here == reference:
        return
    if not here:
        why = f"pass it to run it on {env_name}"
    elif not reference:
        why = f"this {env_name} has --env-option {here}: leave it out"
    else:
        why = f"this {env_name} has --env-option {here}"
    trained = f"with --env-option {reference}" if reference else "without a task option"
    raise UserError(f"{what} was trained {trained} that sets what its actions mean; {why}")
