"""``physiflow train bc``: behaviour cloning from a dataset, in the run directory every trainer
writes (``physiflow.utils.run``); one process or several under ``torchrun`` (DDP: each rank
fits a shard of every epoch and gradients are averaged, so the effective batch is
``--batch-size`` whatever the number of ranks)."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.il.bc import BCPolicy, BCSpec, bc_loss
from physiflow.il.dataset import Dataset
from physiflow.utils.config import to_plain
from physiflow.utils.distributed import parameter_checksum, wrap_ddp
from physiflow.utils.optim import adamw, check_step_size, optimizer_state
from physiflow.utils.run import Run, resumed_flat
from physiflow.utils.seeding import seed_everything


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning: minimise L_BC = E ||pi(s) - a_expert||^2 over a dataset."""

    dataset: Path | None = None
    env: str | None = None
    """Env the policy acts in (its ``policy`` observation must match observation.state)."""
    out: Path | None = None
    resume: Path | None = None
    """Continue the run in this directory from its latest checkpoint (an epoch boundary)."""
    seed: int = 0
    epochs: int | None = None
    """Passes over the dataset: 30 for a new run; on --resume, the run's own unless given."""
    batch_size: int = 256
    """Samples per gradient step, summed over ranks under torchrun."""
    lr: float = 1e-3
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay on weight matrices (biases and norms never decay)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    """To initialise PPO from this policy later, use the PPO preset's sizes and activation."""
    chunk: int = 1
    """H: actions predicted per step, executed with temporal ensembling."""
    ensemble_m: float = 0.01
    max_episodes: int | None = None
    """Train on the first N episodes only (for learning curves over dataset size)."""
    device: str = "cpu"
    progress: bool = True

    def __post_init__(self) -> None:
        check_step_size(self.lr, self.weight_decay)
        if self.epochs is None and self.resume is None:
            object.__setattr__(self, "epochs", 30)
        if (self.epochs is not None and self.epochs < 1) or self.batch_size < 1 or self.chunk < 1:
            raise UserError("--epochs, --batch-size and --chunk must be >= 1")


class _Objective(nn.Module):
    """L_BC as a module, so DDP (which synchronises gradients of its ``forward``) wraps it."""

    def __init__(self, policy: BCPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, obs: Tensor, target: Tensor, keep: Tensor) -> Tensor:
        return bc_loss(self.policy.normalized(obs) * keep, target * keep)


def train_bc(cfg: BCConfig) -> dict:
    cfg = resumed_flat(cfg, ("dataset", "out", "resume"), "epochs")
    if cfg.dataset is None or cfg.env is None:
        raise UserError("train bc needs --dataset, --env and --out (or --resume RUN)")
    data = Dataset(cfg.dataset)  # before the run directory: a bad dataset leaves nothing
    env = make(cfg.env, num_envs=1)
    if env.spec.action_space.kind != "continuous":
        raise UserError(
            f"behaviour cloning here regresses continuous actions; {cfg.env} is discrete"
        )
    obs_dim, action_dim = env.spec.obs_shapes["policy"][0], env.spec.action_space.dim
    env.close()
    data.check_env(obs_dim, action_dim, cfg.env)

    torch.set_num_threads(1)
    seed_everything(cfg.seed)
    config = to_plain(dataclasses.replace(cfg, resume=None))
    run = Run(
        cfg.out, config, resume=cfg.resume is not None, device=cfg.device, tensorboard=False, keep=1
    )
    try:
        return _fit(cfg, run, data, obs_dim, action_dim)
    finally:
        run.close()


def _fit(cfg: BCConfig, run: Run, data: Dataset, obs_dim: int, action_dim: int) -> dict:
    from torch.utils.data.distributed import DistributedSampler

    n_eps = (
        data.num_episodes if cfg.max_episodes is None else min(cfg.max_episodes, data.num_episodes)
    )
    end = data.episodes[n_eps - 1]["dataset_to_index"]
    spec = BCSpec(
        obs_dim,
        action_dim,
        chunk=cfg.chunk,
        hidden_sizes=cfg.hidden_sizes,
        activation=cfg.activation,
    )
    model = BCPolicy(spec)
    model.set_normalization(*data.normalization("observation.state"), *data.normalization("action"))
    model.to(run.device)
    objective = wrap_ddp(_Objective(model), run.world)
    opt = adamw([model], cfg.lr, cfg.weight_decay)
    epoch = step = 0
    wall_before = 0.0
    c = run.restore(model, opt)
    if c is not None:
        epoch, step = int(c.trainer_extra["epoch"]), int(c.meta["step"])
        wall_before = float(c.trainer_extra["wall_s"])
    run.begin()

    # Every rank sees a disjoint shard of each epoch's permutation (seeded by seed and epoch,
    # so a resumed run draws the permutations the uninterrupted one would have).
    sampler = DistributedSampler(
        range(int(end)), num_replicas=run.world_size, rank=run.rank, shuffle=True, seed=cfg.seed
    )
    per_rank = max(1, cfg.batch_size // run.world_size)
    meta = {
        "kind": "bc",
        "env": cfg.env,
        "bc_spec": dataclasses.asdict(spec),
        "episodes": n_eps,
        "frames": int(end),
    }
    start = time.perf_counter()
    total = batches = 0
    with run.progress(cfg.epochs, epoch, desc="bc", unit="epoch", enabled=cfg.progress) as bar:
        while epoch < cfg.epochs:
            sampler.set_epoch(epoch)
            order = np.fromiter(iter(sampler), dtype=np.int64)
            losses = []
            for b in range(0, len(order), per_rank):
                w = data.windows(order[b : b + per_rank], horizon=cfg.chunk)
                obs = torch.from_numpy(w["observation.state"][:, -1]).to(run.device)
                target = model.normalize_action(torch.from_numpy(w["action"]).to(run.device))
                keep = torch.from_numpy(~w["action_is_pad"]).float()[..., None].to(run.device)
                loss = objective(obs, target, keep)
                opt.zero_grad()
                loss.backward()
                opt.step()
                losses.append(loss.detach())
                step += 1
            epoch += 1
            total, batches = float(torch.stack(losses).sum()), len(losses)
            wall = wall_before + time.perf_counter() - start
            run.log(
                {"step": step, "epoch": epoch, "wall_s": round(wall, 3), "loss/bc": total / batches}
            )
            run.save(
                step,
                model=model.state_dict(),
                trainer=optimizer_state(opt),
                extra={"epoch": epoch, "wall_s": wall},
                meta=meta,
            )
            bar.update(1)
    summary = {
        "final_step": step,
        "epochs": cfg.epochs,
        "episodes": n_eps,
        "frames": int(end),
        "final_loss": total / max(batches, 1),
        "wall_s": round(wall_before + time.perf_counter() - start, 3),
        "world_size": run.world_size,
    }
    if run.world_size > 1:  # every rank reports its weights' checksum: they must agree
        summary.update(rank=run.rank, param_checksum=parameter_checksum(model))
    return run.finish(summary)
