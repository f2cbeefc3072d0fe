"""The gradient-step loop of the dataset trainers (the VLA, PhysiFlow's System 2/1, SigLIP
pre-training): batches drawn per step, a step and/or time budget, the learning-rate
schedule, gradient clipping, metrics every ``log_every`` steps, checkpoints every
``save_every`` and at the end, resume from the run's latest checkpoint, one process or many
under ``torchrun``. A trainer brings its modules, its objective and how a step's inputs are
made (``Fit``); the rest is here, once.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from physiflow.errors import UserError
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.distributed import broadcast_float, parameter_checksum, wrap_ddp
from physiflow.utils.optim import (
    adamw,
    check_step_size,
    load_optimizer_state,
    optimizer_state,
    set_lr,
)
from physiflow.utils.run import Run


def check_steps_schedule(schedule: tuple[int, ...]) -> None:
    """A task curriculum's schedule: the training step at which episodes of 1, 2, 3, ...
    instruction steps enter the mix. It starts at 0 and does not decrease."""
    if not schedule or schedule[0] != 0 or list(schedule) != sorted(schedule):
        raise UserError(f"--steps-schedule must start at 0 and not decrease, got {tuple(schedule)}")


def admitted_steps(schedule: tuple[int, ...], step: int) -> int | None:
    """The most instruction steps an episode may have at this training step, or None once the
    schedule's last stage has begun (then every episode, however many steps it has)."""
    most = sum(1 for s in schedule if step >= s)
    return None if most >= len(schedule) else most


UNLIMITED = 10**12
"""--steps of a run that --minutes alone ends."""


@dataclass(frozen=True)
class FitConfig:
    """What every dataset trainer takes (the VLA's, SigLIP's, PhysiFlow's)."""

    dataset: Path | None = None
    out: Path | None = None
    resume: Path | None = None
    """Continue the run in this directory (its saved config; new --steps / --minutes apply)."""
    seed: int = 0
    steps: int | None = None
    """Gradient steps: 4000 by default, no limit when --minutes is given (the run ends at
    whichever limit comes first)."""
    minutes: float | None = None
    """Also stop once this much training time has passed (summed over resumed sessions)."""
    batch_size: int = 32
    """Samples per gradient step, summed over ranks under torchrun."""
    lr: float = 3e-4
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    """Cosine decay to 10 % of ``lr`` over the run (its steps, or its --minutes when that
    ends it first), after a 200-step linear warm-up."""
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay on weight matrices (biases, norms and embeddings never
    decay)."""
    failed_demos: Literal["drop", "keep"] = "drop"
    """Episodes of a ``physiflow hierarchy record`` dataset whose instruction was not carried
    out, told by their last frame (not on the last step with its goal holding): time ran out,
    or in datasets recorded under the first hold rule the hand left the goal. ``drop`` trains
    on the others only; impossible instructions, refused, are kept."""
    save_every: int = 500
    log_every: int = 50
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        # A resumed run keeps its own --steps and --minutes unless new ones are given
        # (``resumed``); a new run's default is 4000 steps, or none with --minutes.
        if self.steps is None and (self.resume is None or self.minutes is not None):
            object.__setattr__(self, "steps", 4000 if self.minutes is None else UNLIMITED)
        check_step_size(self.lr, self.weight_decay)
        for name in ("steps", "batch_size", "save_every", "log_every"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise UserError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.failed_demos not in ("drop", "keep"):
            raise UserError(f"--failed-demos must be drop or keep, got {self.failed_demos!r}")
        if self.minutes is not None and not self.minutes > 0:
            raise UserError(f"--minutes must be > 0, got {self.minutes}")


def resumed(cfg, saved):
    """A run's ``saved`` config continued under ``cfg``: its --steps and --minutes where it
    gives either (else the run's own, so that the schedule keeps its length), its progress
    bar, in its own directory."""
    given = cfg.steps is not None or cfg.minutes is not None
    return dataclasses.replace(
        saved,
        steps=cfg.steps if given else saved.steps,
        minutes=cfg.minutes if given else saved.minutes,
        progress=cfg.progress,
        resume=cfg.resume,
        out=cfg.resume,
    )


@dataclass
class Fit:
    """What a trainer hands ``fit``."""

    modules: dict[str, nn.Module]
    """What is trained and saved: parameter ``p`` of module ``name`` as ``name.p``."""
    objective: nn.Module
    """Called as ``objective(*inputs(step, idx, generator))``; returns a dict of scalar
    losses with the one to minimise under ``"loss"``. ``fit`` moves it to the run's device
    and, under torchrun, wraps it in DDP (after the move, as DDP requires)."""
    inputs: Callable[[int, np.ndarray, torch.Generator], tuple]
    meta: Callable[[], dict[str, Any]]
    """The checkpoint's meta (kind, env, normalisation, ...), at each save."""
    num_samples: int
    desc: str
    find_unused: bool = False
    """DDP: some parameters may get no gradient in a step."""


def learning_rate(cfg, step: int, time_fraction: float) -> float:
    """The step size at ``step``; ``time_fraction`` is the share of the time budget used:
    ``cfg.lr`` after a 200-step linear warm-up, constant or cosine-decayed to 10 % over the
    run's steps or its minutes, whichever ends it first."""
    warm = min(1.0, (step + 1) / 200)
    if cfg.lr_schedule == "constant":
        return cfg.lr * warm
    progress = min(1.0, max(step / max(cfg.steps, 1), time_fraction))
    return cfg.lr * warm * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def step_generator(seed: int, rank: int, step: int) -> torch.Generator:
    """The randomness of one training step (flow noise and tau) on one rank: seeded by
    (seed, rank, step), so a resumed run draws exactly what the uninterrupted one would
    have, on any number of ranks, without saving generator states."""
    return torch.Generator().manual_seed((seed * 1_000_003 + rank) * 1_000_033 + step)


class Batches:
    """Each rank's share of every epoch's permutation (DistributedSampler, seeded by seed and
    epoch), ``per_rank`` samples a step; ``at(step)`` is a pure function of the step."""

    def __init__(self, n: int, per_rank: int, world: int, rank: int, seed: int):
        from torch.utils.data.distributed import DistributedSampler

        self.sampler = DistributedSampler(
            range(n), num_replicas=world, rank=rank, shuffle=True, seed=seed, drop_last=True
        )
        self.per_rank = min(per_rank, len(self.sampler))
        self.per_epoch = len(self.sampler) // self.per_rank
        self._epoch, self._order = -1, np.zeros(0, dtype=np.int64)

    def at(self, step: int) -> np.ndarray:
        epoch, k = divmod(step, self.per_epoch)
        if epoch != self._epoch:
            self.sampler.set_epoch(epoch)
            self._epoch, self._order = epoch, np.fromiter(iter(self.sampler), dtype=np.int64)
        return self._order[k * self.per_rank : (k + 1) * self.per_rank]


def fit(cfg, run: Run, spec: Fit) -> dict:
    """Train ``spec`` under ``cfg`` (``steps``, ``minutes``, ``batch_size``, ``seed``, ``lr``,
    ``lr_schedule``, ``weight_decay``, ``save_every``, ``log_every``, ``progress``) into
    ``run``; returns the run's summary."""
    modules = spec.modules
    for m in modules.values():
        m.to(run.device)
    objective = wrap_ddp(spec.objective.to(run.device), run.world, find_unused=spec.find_unused)
    opt = adamw(list(modules.values()), cfg.lr, cfg.weight_decay)
    params = [p for m in modules.values() for p in m.parameters()]
    step, wall_before = 0, 0.0
    c = run.latest()
    if c is not None:
        for name, m in modules.items():
            n = len(name) + 1
            ckpt.load_into(m, {k[n:]: v for k, v in c.model.items() if k[:n] == f"{name}."}, c.path)
        load_optimizer_state(opt, c.trainer)
        step, wall_before = int(c.meta["step"]), float(c.trainer_extra["wall_s"])
        if step >= cfg.steps:
            logging.getLogger("physiflow").warning(
                f"the run is already at step {step} and --steps is {cfg.steps}: nothing to "
                "train (pass a larger --steps to go on)"
            )
    run.begin()
    batches = Batches(
        spec.num_samples,
        max(1, cfg.batch_size // run.world_size),
        run.world_size,
        run.rank,
        cfg.seed,
    )
    start = time.perf_counter()

    def wall() -> float:  # training seconds, over every session of this run
        return wall_before + time.perf_counter() - start

    saved = {"step": step}

    def save() -> None:
        saved["step"] = step
        state = {f"{name}.{k}": v for name, m in modules.items() for k, v in m.state_dict().items()}
        run.save(
            step,
            model=state,
            trainer=optimizer_state(opt),
            extra={"wall_s": wall()},
            meta=spec.meta(),
        )

    limit = float("inf") if cfg.minutes is None else cfg.minutes * 60.0
    sums: dict[str, torch.Tensor] = {}
    # With a time budget the bar counts training seconds (the step limit may be far away).
    timed = cfg.minutes is not None
    bar = run.progress(
        round(limit) if timed else cfg.steps,
        round(wall()) if timed else step,
        desc=spec.desc,
        unit="s" if timed else "it",
        enabled=cfg.progress,
    )

    def time_used() -> float:  # share of the time budget; rank 0's clock on every rank, so
        # that all ranks stop at the same step and use the same step size
        return broadcast_float(wall() / limit)

    # One read of the clock per step (under torchrun, one broadcast): it decides both whether
    # the budget is spent and the step size.
    while step < cfg.steps and (used := time_used()) < 1.0:
        gen = step_generator(cfg.seed, run.rank, step)
        out = objective(*spec.inputs(step, batches.at(step), gen))
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        set_lr(opt, learning_rate(cfg, step, used))
        opt.step()
        step += 1
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + v.detach()
        if step % cfg.log_every == 0 or step == cfg.steps:
            n = cfg.log_every if step % cfg.log_every == 0 else step % cfg.log_every
            means = {k: float(v) / n for k, v in sums.items()}
            run.log(
                {
                    "step": step,
                    "wall_s": round(wall(), 3),
                    "lr": opt.param_groups[0]["lr"],
                    **{f"loss/{k}": v for k, v in means.items()},
                }
            )
            bar.set_postfix(step=step, loss=f"{means['loss']:.3f}")
            sums = {}
        if step % cfg.save_every == 0 or step == cfg.steps:
            save()
        bar.update(min(round(wall()), bar.total) - bar.n if timed else 1)
    if saved["step"] != step:
        save()  # stopped by the time limit between saves
    bar.close()
    summary = {"final_step": step, "wall_s": round(wall(), 1), "world_size": run.world_size}
    if run.world_size > 1:  # every rank reports its weights' checksum: they must agree
        summary.update(
            rank=run.rank, param_checksum=parameter_checksum(next(iter(modules.values())))
        )
    return run.finish(summary)
