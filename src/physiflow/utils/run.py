"""A training run: one run directory, created, resumed and written the same way by every
trainer (PPO, behaviour cloning, distillation, the VLA).

    run = Run(cfg.out, to_plain(cfg), resume=resume, device=cfg.device)
    c = run.latest()                      # the checkpoint to continue from, when resuming
    c = run.restore(model, optimizer)     # ... or the same, loaded into a model and optimizer
    run.begin()                           # set-up worked: config.json, metrics
    with run.progress(total, initial=step, desc="bc") as bar:
        ...
        run.log({"step": step, "wall_s": ..., "loss": ...})
        run.save(step, model=..., trainer=..., meta={"kind": "bc", ...})
    run.finish(summary)

The directory (DESIGN.md's contract): ``config.json`` (the resolved config, replaced
atomically), ``metrics.jsonl`` and ``tensorboard/``, ``checkpoints/<step>/`` with
``checkpoints/latest``, ``summary.json`` at the end, and ``.lock``, held while a process writes.
Under ``torchrun`` every rank opens the run (for rank, world size and device); only rank 0
touches the directory.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from physiflow import __version__
from physiflow.errors import UserError
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.distributed import World, close_world, init_world
from physiflow.utils.logging import MetricsLogger, truncate_metrics
from physiflow.utils.optim import load_optimizer_state


def saved_config(run: Path) -> dict[str, Any]:
    """``RUN/config.json`` of an existing run (for ``--resume``), with one-line errors."""
    path = Path(run) / "config.json"
    if not path.is_file():
        raise UserError(
            f"--resume {run} is not a run directory (expected {path} and {run}/checkpoints/ "
            "written by `physiflow train`)"
        )
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserError(f"--resume {run}: config.json cannot be read ({e})") from None


def resumed_flat(cfg, paths: tuple[str, ...], length: str):
    """``--resume RUN`` for a flat trainer config (behaviour cloning, distillation): the run's
    saved config (the fields named in ``paths`` as paths), with this invocation's ``length``
    field (``epochs``, ``iterations``) if given and its progress bar, in its own directory."""
    if cfg.resume is None:
        return cfg
    cls = type(cfg)
    saved = saved_config(cfg.resume)
    fields = {f.name for f in dataclasses.fields(cls)}
    d = {k: v for k, v in saved.items() if k in fields}
    for key in paths:
        d[key] = None if d.get(key) is None else Path(d[key])
    d["hidden_sizes"] = tuple(d["hidden_sizes"])
    if getattr(cfg, length) is not None:
        d[length] = getattr(cfg, length)
    d.update(resume=cfg.resume, out=cfg.resume, progress=cfg.progress)
    return cls(**d)


class Run:
    def __init__(
        self,
        out: Path | None,
        config: dict[str, Any],
        *,
        resume: bool = False,
        device: str = "auto",
        tensorboard: bool = True,
        keep: int | None = 3,
    ):
        if out is None:
            raise UserError("--out is required: the run directory to write")
        self.out, self.config, self.keep = Path(out), config, keep
        if self.out.exists() and not self.out.is_dir():
            raise UserError(f"--out {self.out} is a file; expected a directory for the run")
        if resume:
            saved_config(self.out)  # the same check and message for every trainer
        elif (self.out / "config.json").exists():
            raise UserError(
                f"{self.out} already holds a run; pass --resume {self.out} to continue it "
                "or choose another --out"
            )
        self.resume, self.tensorboard = resume, tensorboard
        self.world: World = init_world(device)
        self.lock: ckpt.RunLock | None = None
        self.logger: MetricsLogger | None = None
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            self.lock = ckpt.RunLock(self.out).acquire()

    def begin(self) -> None:
        """Write ``config.json`` and open the metrics, once the trainer's set-up has worked
        (a run whose set-up failed on a bad flag leaves no config, so the same ``--out`` can
        be used again with the flag fixed)."""
        if not self.is_main or self.logger is not None:
            return
        path = self.out / "config.json"
        # A resume may override flags (a smaller lr, a new loss term): the file always says
        # what the run continues with, so a second resume keeps the overrides.
        if not path.exists() or json.loads(path.read_text()) != self.config:
            ckpt.write_json_atomic(path, self.config)
        self.logger = MetricsLogger(self.out, tensorboard=self.tensorboard)

    # -- who and where ------------------------------------------------------------------------
    @property
    def is_main(self) -> bool:
        return self.world.is_main

    @property
    def rank(self) -> int:
        return self.world.rank

    @property
    def world_size(self) -> int:
        return self.world.size

    @property
    def device(self) -> torch.device:
        return self.world.device

    # -- checkpoints --------------------------------------------------------------------------
    def latest(self) -> ckpt.Checkpoint | None:
        """The checkpoint a resumed run continues from (None for a fresh run, or a resumed one
        killed before its first checkpoint). Metrics rows written after it, by a process killed
        before its next checkpoint, are dropped, so the curve never shows work done twice."""
        if not self.resume:
            return None
        path = ckpt.latest_checkpoint(self.out / "checkpoints")
        c = None if path is None else ckpt.load_checkpoint(path)
        if self.is_main:
            truncate_metrics(self.out / "metrics.jsonl", 0 if c is None else int(c.meta["step"]))
        return c

    def restore(self, model: torch.nn.Module, optimizer: torch.optim.Optimizer):
        """``latest()``, loaded into ``model`` and ``optimizer`` (a trainer with one of each);
        the checkpoint, for the rest of its state, or None."""
        c = self.latest()
        if c is not None:
            ckpt.load_into(model, c.model, c.path)
            load_optimizer_state(optimizer, c.trainer)
        return c

    def save(
        self,
        step: int,
        *,
        model: dict[str, torch.Tensor],
        meta: dict[str, Any],
        trainer: dict[str, torch.Tensor] | None = None,
        extra: dict[str, Any] | None = None,
        data: dict[str, torch.Tensor] | None = None,
    ) -> Path | None:
        """Write ``checkpoints/<step>`` atomically and point ``latest`` at it (rank 0 only).
        ``meta`` names the checkpoint's ``kind``, which picks its loader
        (``physiflow.utils.loaders``); step and versions are added here. ``data``: training
        data the run continues from (``checkpoint.load_data``)."""
        if not self.is_main:
            return None
        meta = {
            **meta,
            "step": step,
            "physiflow_version": __version__,
            "torch_version": torch.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        return ckpt.save_checkpoint(
            self.out / "checkpoints",
            str(step),
            config=self.config,
            model=model,
            trainer=trainer or {},
            trainer_extra=extra or {},
            meta=meta,
            keep=self.keep,
            data=data,
        )

    # -- progress and metrics -----------------------------------------------------------------
    def log(self, row: dict[str, Any]) -> None:
        """One row of ``metrics.jsonl`` (and TensorBoard); needs at least ``step``."""
        if self.is_main:
            if self.logger is None:
                raise RuntimeError("Run.log before Run.begin")
            self.logger.log(row)

    def progress(
        self,
        total: float,
        initial: float = 0,
        desc: str = "",
        unit: str = "step",
        enabled: bool = True,
    ):
        """A tqdm bar on stderr, shown by rank 0 only."""
        from tqdm import tqdm

        return tqdm(
            total=total,
            initial=initial,
            unit=unit,
            unit_scale=True,
            desc=desc,
            dynamic_ncols=True,
            disable=not (enabled and self.is_main),
        )

    def finish(self, summary: dict[str, Any]) -> dict[str, Any]:
        """Write ``summary.json`` (rank 0), release the directory and, under ``torchrun``, leave
        the process group with the other ranks."""
        if self.is_main:
            ckpt.write_json_atomic(self.out / "summary.json", summary)
        self.close()
        close_world()
        return summary

    def close(self) -> None:
        """Release the directory (training is over, failed, or this run is discarded)."""
        if self.logger is not None:
            self.logger.close()
            self.logger = None
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def __enter__(self) -> Run:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
