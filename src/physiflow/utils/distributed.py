"""Processes under ``torchrun``: rank, world size, device, and the few collectives trainers use.

One process (no ``WORLD_SIZE``, or ``WORLD_SIZE=1``) is a world of one, and every helper here
is then a no-op, so trainers call them unconditionally.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from physiflow.errors import UserError


@dataclass(frozen=True)
class World:
    rank: int
    size: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes the run directory."""
        return self.rank == 0


def resolve_device(name: str, rank: int = 0) -> torch.device:
    """``auto`` (one CUDA device per rank when there are any, else the CPU), ``cpu``,
    ``cuda`` or ``cuda:i``; a one-line error when it cannot be used."""
    if name == "auto":
        if not torch.cuda.is_available():
            return torch.device("cpu")
        return torch.device("cuda", rank % torch.cuda.device_count())
    try:
        device = torch.device(name)
    except RuntimeError:
        raise UserError(f"unknown device {name!r}; expected auto, cpu or cuda[:i]") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"device {name!r} requested but CUDA is not available; use --device cpu")
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", rank % torch.cuda.device_count())
    return device


def init_world(device: str = "auto") -> World:
    """Join the process group when started by ``torchrun`` (WORLD_SIZE > 1): NCCL when the
    ranks have GPUs, gloo on the CPU."""
    import torch.distributed as dist

    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size > 1 and not dist.is_initialized():
        use_cuda = torch.cuda.is_available() and device != "cpu"
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if dist.is_available() and dist.is_initialized():
        rank, size = dist.get_rank(), dist.get_world_size()
    else:
        rank, size = 0, 1
    resolved = resolve_device(device, rank)
    if resolved.type == "cuda":
        torch.cuda.set_device(resolved)
    return World(rank, size, resolved)


def close_world() -> None:
    """Leave the process group once every rank has got here (the end of a run that succeeded
    on all of them). Without it a rank that exits first closes gloo's sockets under the
    other's feet, which can abort it (SIGABRT) after its work is done."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()


def broadcast_parameters(module: torch.nn.Module) -> None:
    """Rank 0's parameters and buffers everywhere (the same start on every rank)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return
    for tensor in [*module.parameters(), *module.buffers()]:
        dist.broadcast(tensor.data, src=0)


def broadcast_float(value: float) -> float:
    """Rank 0's ``value`` on every rank (``value`` itself in a world of one)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.broadcast(t, src=0)
    return float(t)


def wrap_ddp(module: torch.nn.Module, world: World, find_unused: bool = False) -> torch.nn.Module:
    """``module`` under DistributedDataParallel when there are several ranks (its gradients
    are averaged over ranks in ``backward``), else ``module`` itself. Trainers put their loss
    in the wrapped module's ``forward``: DDP synchronises only what runs through it."""
    if world.size == 1:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [world.device.index] if world.device.type == "cuda" else None
    return DistributedDataParallel(module, device_ids=ids, find_unused_parameters=find_unused)


def parameter_checksum(module: torch.nn.Module) -> float:
    """A number that differs when any weight differs (for checking that ranks agree)."""
    with torch.no_grad():
        return float(sum((p.double() * (i + 1)).sum() for i, p in enumerate(module.parameters())))
