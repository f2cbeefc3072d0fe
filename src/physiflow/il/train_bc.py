"""``physiflow train bc``: behaviour cloning from a dataset, with the run-directory and
checkpoint contracts of ``train ppo``."""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from physiflow import __version__
from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.il.bc import BCPolicy, BCSpec, TemporalEnsembler, bc_loss
from physiflow.il.dataset import Dataset
from physiflow.rl.optim import Adam
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.logging import MetricsLogger
from physiflow.utils.seeding import seed_everything


@dataclass(frozen=True)
class BCConfig:
    """Behaviour cloning: minimise L_BC = E ||pi(s) - a_expert||^2 over a dataset."""

    dataset: Path | None = None
    env: str | None = None
    """Env the policy acts in (its ``policy`` observation must match observation.state)."""
    out: Path | None = None
    seed: int = 0
    epochs: int = 30
    batch_size: int = 256
    lr: float = 1e-3
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "relu"
    """To initialise PPO from this policy later, use the PPO preset's sizes and activation."""
    chunk: int = 1
    """H: actions predicted per step, executed with temporal ensembling."""
    ensemble_m: float = 0.01
    max_episodes: int | None = None
    """Train on the first N episodes only (for learning curves over dataset size)."""
    progress: bool = True

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise UserError(f"--lr must be > 0, got {self.lr}")
        if self.epochs < 1 or self.batch_size < 1 or self.chunk < 1:
            raise UserError("--epochs, --batch-size and --chunk must be >= 1")


def train_bc(cfg: BCConfig) -> dict:
    if cfg.dataset is None or cfg.env is None or cfg.out is None:
        raise UserError("train bc needs --dataset, --env and --out")
    if (cfg.out / "config.json").exists():
        raise UserError(f"{cfg.out} already holds a run; choose another --out")
    torch.set_num_threads(1)
    gen = seed_everything(cfg.seed)
    data = Dataset(cfg.dataset)
    env = make(cfg.env, num_envs=1)
    if env.spec.action_space.kind != "continuous":
        raise UserError(
            f"behaviour cloning here regresses continuous actions; {cfg.env} is discrete"
        )
    obs_dim, action_dim = env.spec.obs_shapes["policy"][0], env.spec.action_space.dim
    env.close()
    data.check_env(obs_dim, action_dim, cfg.env)

    n_eps = (
        data.num_episodes if cfg.max_episodes is None else min(cfg.max_episodes, data.num_episodes)
    )
    end = data.episodes[n_eps - 1]["dataset_to_index"]
    indices = np.arange(end)
    spec = BCSpec(
        obs_dim,
        action_dim,
        chunk=cfg.chunk,
        hidden_sizes=cfg.hidden_sizes,
        activation=cfg.activation,
    )
    model = BCPolicy(spec)
    model.set_normalization(*data.normalization("observation.state"), *data.normalization("action"))
    opt = Adam(model.parameters(), lr=cfg.lr)

    cfg.out.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    (cfg.out / "config.json").write_text(json.dumps(config, indent=2))
    logger = MetricsLogger(cfg.out, tensorboard=False)
    from tqdm import tqdm

    start = time.perf_counter()
    step = 0
    for epoch in tqdm(range(cfg.epochs), desc="bc", disable=not cfg.progress):
        perm = torch.randperm(len(indices), generator=gen).numpy()
        total, batches = 0.0, 0
        for b in range(0, len(perm), cfg.batch_size):
            w = data.windows(indices[perm[b : b + cfg.batch_size]], horizon=cfg.chunk)
            obs = torch.from_numpy(w["observation.state"][:, -1])
            target = model.normalize_action(torch.from_numpy(w["action"]))
            keep = torch.from_numpy(~w["action_is_pad"]).float()[..., None]
            pred = model.normalized(obs)
            loss = bc_loss(pred * keep, target * keep)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach())
            batches += 1
            step += 1
        logger.log(
            {
                "step": step,
                "epoch": epoch + 1,
                "wall_s": round(time.perf_counter() - start, 3),
                "loss/bc": total / max(batches, 1),
            }
        )
    logger.close()
    meta = {
        "kind": "bc",
        "step": step,
        "env": cfg.env,
        "bc_spec": dataclasses.asdict(spec),
        "episodes": n_eps,
        "frames": int(end),
        "physiflow_version": __version__,
    }
    summary = {
        "final_step": step,
        "epochs": cfg.epochs,
        "episodes": n_eps,
        "frames": int(end),
        "final_loss": total / max(batches, 1),
        "wall_s": round(time.perf_counter() - start, 3),
    }
    return finish_run(cfg.out, step, config, model, opt, meta, summary)


def finish_run(out: Path, step: int, config: dict, model, opt, meta: dict, summary: dict) -> dict:
    """The final checkpoint and summary.json of a supervised run (BC, distillation)."""
    ckpt.save_checkpoint(
        out / "checkpoints",
        str(step),
        config=config,
        model=model.state_dict(),
        trainer=opt.state_tensors(),
        trainer_extra={},
        meta=meta,
        keep=1,
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def load_bc(c: ckpt.Checkpoint) -> BCPolicy:
    d = dict(c.meta["bc_spec"])
    d["hidden_sizes"] = tuple(d["hidden_sizes"])
    model = BCPolicy(BCSpec(**d))
    ckpt.load_into(model, c.model, c.path)
    return model.eval()


def bc_actor(model: BCPolicy, num_envs: int, m: float = 0.01):
    """obs dict -> action for ``evaluate``; chunked policies run through a TemporalEnsembler."""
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
