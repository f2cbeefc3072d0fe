"""Env registry: physiflow's own envs by name, and every Gymnasium id through the adapter."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from physiflow.envs.base import ActionSpace, BatchedEnv
from physiflow.errors import UserError

_REGISTRY: dict[str, Callable[..., BatchedEnv]] = {}


def register(name: str, factory: Callable[..., BatchedEnv]) -> None:
    """Register ``factory(num_envs=, seed=, **kwargs) -> BatchedEnv`` under ``name``. A
    factory that sets ``factory.takes_options = True`` also receives ``options=`` (the
    ``--env-option`` strings; ``physiflow.envs.options.apply_options`` applies them)."""
    if name in _REGISTRY:
        raise ValueError(f"env {name!r} is already registered")
    _REGISTRY[name] = factory


def task_config(name: str) -> type | None:
    """The config dataclass of a physiflow task (the g1-* envs' ``StandConfig``, ...), or None
    for envs without one (CartPole, Gymnasium ids)."""
    return getattr(_REGISTRY.get(name), "config_class", lambda: None)()


def action_space(name: str) -> ActionSpace:
    """The action space of env ``name`` (one instance is made and dropped)."""
    if name not in _REGISTRY:
        import gymnasium as gym

        if name in gym.registry:
            from physiflow.envs.gym_adapter import _action_space

            probe = gym.make(name)
            try:
                return _action_space(probe.action_space)
            finally:
                probe.close()
    return make(name, num_envs=1).spec.action_space


def registered() -> list[str]:
    """physiflow's own env names (any Gymnasium id works as well)."""
    return sorted(_REGISTRY)


def make(
    name: str, num_envs: int = 1, seed: int = 0, options: Sequence[str] = (), **kwargs: Any
) -> BatchedEnv:
    """``options``: task options ``PATH=VALUE`` (see ``physiflow.envs.options``), for the
    physiflow envs that have a task config."""
    if num_envs < 1:
        raise UserError(f"num_envs must be >= 1, got {num_envs}")
    if options:
        if not getattr(_REGISTRY.get(name), "takes_options", False):
            raise UserError(f"env {name!r} has no task options; --env-option is for the g1-* envs")
        kwargs["options"] = tuple(options)
    if name in _REGISTRY:
        kwargs.pop("render_mode", None)  # physiflow envs always render on request
        return _REGISTRY[name](num_envs=num_envs, seed=seed, **kwargs)
    import gymnasium as gym

    if name in gym.registry:
        from physiflow.envs.gym_adapter import GymnasiumEnv

        render_mode = kwargs.pop("render_mode", None)
        extra = {"render_mode": render_mode} if render_mode else {}
        return GymnasiumEnv(name, num_envs=num_envs, seed=seed, **extra, **kwargs)
    raise UserError(
        f"unknown env id {name!r}; expected one of {', '.join(registered())} "
        "or a Gymnasium id such as Pendulum-v1"
    )


def _register_builtin() -> None:
    from physiflow.envs.cartpole import CartPole

    register("CartPole-v1", CartPole)

    for name, module, cls, config in (
        ("g1-stand", "stand", "G1Stand", "StandConfig"),
        ("g1-balance", "balance", "G1Balance", "BalanceConfig"),
        ("g1-walk", "walk", "G1Walk", "WalkConfig"),
        ("g1-wholebody", "wholebody", "G1WholeBody", "WholeBodyConfig"),
        ("g1-reach", "reach", "G1Reach", "ReachConfig"),
        ("g1-reach-standing", "reach_standing", "G1ReachStanding", "ReachStandingConfig"),
        ("g1-reach-wholebody", "reach_wholebody", "G1ReachWholeBody", "ReachWholeBodyConfig"),
    ):
        register(name, _g1_factory(module, cls, config))


def _g1_factory(module: str, cls: str, config_cls: str) -> Callable[..., BatchedEnv]:
    """Imports MuJoCo only when a G1 env is made; ``options`` edit the task's default config."""

    def task_module():
        import importlib

        return importlib.import_module(f"physiflow.envs.g1.{module}")

    def config_class():
        return getattr(task_module(), config_cls)

    def factory(num_envs: int = 1, seed: int = 0, options=(), config=None, **kwargs):
        from physiflow.envs.options import apply_options

        config = apply_options(config or config_class()(), options)
        return getattr(task_module(), cls)(num_envs=num_envs, seed=seed, config=config, **kwargs)

    factory.takes_options = True  # type: ignore[attr-defined]
    factory.config_class = config_class  # type: ignore[attr-defined]
    return factory


_register_builtin()
