"""Batched environments: the contract, the registry, and the envs physiflow ships."""

from physiflow.envs.base import ActionSpace, BatchedEnv, EnvSpec, Obs
from physiflow.envs.registry import make, register, registered

__all__ = ["ActionSpace", "BatchedEnv", "EnvSpec", "Obs", "make", "register", "registered"]
