"""Env registry: physiflow's own envs by name, and every Gymnasium id through the adapter."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from physiflow.envs.base import BatchedEnv
from physiflow.errors import UserError

_REGISTRY: dict[str, Callable[..., BatchedEnv]] = {}


def register(name: str, factory: Callable[..., BatchedEnv]) -> None:
    """Register ``factory(num_envs=, seed=, **kwargs) -> BatchedEnv`` under ``name``."""
    if name in _REGISTRY:
        raise ValueError(f"env {name!r} is already registered")
    _REGISTRY[name] = factory


def registered() -> list[str]:
    """physiflow's own env names (any Gymnasium id works as well)."""
    return sorted(_REGISTRY)


def make(name: str, num_envs: int = 1, seed: int = 0, **kwargs: Any) -> BatchedEnv:
    if num_envs < 1:
        raise UserError(f"num_envs must be >= 1, got {num_envs}")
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

    def g1_stand(num_envs: int = 1, seed: int = 0, **kwargs):
        from physiflow.envs.g1.stand import G1Stand

        return G1Stand(num_envs=num_envs, seed=seed, **kwargs)

    def g1_balance(num_envs: int = 1, seed: int = 0, **kwargs):
        from physiflow.envs.g1.balance import G1Balance

        return G1Balance(num_envs=num_envs, seed=seed, **kwargs)

    def g1_walk(num_envs: int = 1, seed: int = 0, **kwargs):
        from physiflow.envs.g1.walk import G1Walk

        return G1Walk(num_envs=num_envs, seed=seed, **kwargs)

    register("g1-stand", g1_stand)
    register("g1-balance", g1_balance)

    def g1_reach(num_envs: int = 1, seed: int = 0, **kwargs):
        from physiflow.envs.g1.reach import G1Reach

        return G1Reach(num_envs=num_envs, seed=seed, **kwargs)

    register("g1-walk", g1_walk)
    register("g1-reach", g1_reach)


_register_builtin()
