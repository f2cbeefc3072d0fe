"""Teacher-student distillation with DAgger (Ross et al. 2011, https://arxiv.org/abs/1011.0686).

PhysiFlow's System 0 is a teacher-student motion tracker: a teacher trained with privileged
state (true velocities, contact forces, pushes, physics parameters) is distilled into a
student that sees only what a robot senses — the ``policy`` observation and a short history of
it. The student acts (after ``teacher_iterations`` of the teacher acting, as DAgger's beta
schedule), the teacher labels every visited state, the labels are aggregated, and the student
is refit with the text's L2 loss.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.il.bc import BCPolicy, BCSpec, bc_loss
from physiflow.utils.config import to_plain
from physiflow.utils.loaders import load_policy
from physiflow.utils.optim import adamw, optimizer_state
from physiflow.utils.run import Run
from physiflow.utils.seeding import seed_everything


@dataclass(frozen=True)
class DistillConfig:
    """DAgger: the student acts, the teacher labels, the student refits on everything seen."""

    teacher: Path | None = None
    env: str | None = None
    """Defaults to the teacher's env."""
    out: Path | None = None
    seed: int = 0
    num_envs: int = 32
    iterations: int = 20
    steps_per_iteration: int = 100
    """Control steps per env per iteration."""
    teacher_iterations: int = 2
    """Iterations in which the teacher acts (beta = 1) before the student takes over."""
    history: int = 3
    """Policy observations the student sees (this one and the ones before it)."""
    epochs_per_iteration: int = 3
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay on weight matrices (biases and norms never decay)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    max_buffer: int = 500_000
    progress: bool = True


class History:
    """The last ``k`` policy observations of each env, oldest first, flattened."""

    def __init__(self, num_envs: int, dim: int, k: int):
        self.k, self.buf = k, np.zeros((num_envs, k, dim), dtype=np.float32)

    def reset(self, obs: np.ndarray, mask: np.ndarray | None = None) -> None:
        rows = slice(None) if mask is None else mask
        self.buf[rows] = obs[rows][:, None, :]

    def push(self, obs: np.ndarray) -> np.ndarray:
        self.buf = np.roll(self.buf, -1, axis=1)
        self.buf[:, -1] = obs
        return self.buf.reshape(len(obs), -1)


def distill(cfg: DistillConfig) -> dict:
    if cfg.teacher is None:
        raise UserError("train distill needs --teacher DIR and --out DIR")
    torch.set_num_threads(1)
    gen = seed_everything(cfg.seed)
    loaded = load_policy(cfg.teacher, expect=("ppo",))
    teacher, tc = loaded.model, loaded.checkpoint
    env_name = cfg.env or loaded.env
    env = make(env_name, num_envs=cfg.num_envs, seed=cfg.seed)
    loaded.check_env(env.spec, env_name)
    run = Run(cfg.out, to_plain(cfg), tensorboard=False, keep=1, device="cpu")
    try:
        return _dagger(cfg, run, env, env_name, teacher, tc, gen)
    finally:
        run.close()
        env.close()


def _dagger(cfg: DistillConfig, run: Run, env, env_name: str, teacher, tc, gen) -> dict:
    obs_dim = env.spec.obs_shapes["policy"][0]
    action_dim = env.spec.action_space.dim
    spec = BCSpec(obs_dim * cfg.history, action_dim, hidden_sizes=cfg.hidden_sizes)
    student = BCPolicy(spec)
    opt = adamw([student], cfg.lr, cfg.weight_decay)
    run.begin()

    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    obs = env.reset()
    hist = History(cfg.num_envs, obs_dim, cfg.history)
    hist.reset(obs["policy"])
    x = hist.push(obs["policy"])
    start, step = time.perf_counter(), 0
    bar = run.progress(cfg.iterations, desc="distill", unit="it", enabled=cfg.progress)
    for it in range(cfg.iterations):
        falls = episodes = 0
        teacher_acts = it < cfg.teacher_iterations
        for _ in range(cfg.steps_per_iteration):
            with torch.no_grad():
                label = teacher.policy({g: torch.from_numpy(v) for g, v in obs.items()}).numpy()
                own = student(torch.from_numpy(x))[:, 0].numpy()
            xs.append(x.copy())
            ys.append(label)
            obs, _, terminated, truncated, _ = env.step(label if teacher_acts else own)
            done = terminated | truncated
            falls += int(terminated.sum())
            episodes += int(done.sum())
            if done.any():
                hist.reset(obs["policy"], done)
            x = hist.push(obs["policy"])
        X = np.concatenate(xs)[-cfg.max_buffer :]
        Y = np.concatenate(ys)[-cfg.max_buffer :]
        if it == 0:  # normalisation from the teacher's own state distribution
            student.set_normalization(X.mean(0), X.std(0), Y.mean(0), Y.std(0))
        Xt, Yt = torch.from_numpy(X), torch.from_numpy(Y)
        total, batches = 0.0, 0
        for _ in range(cfg.epochs_per_iteration):
            perm = torch.randperm(len(Xt), generator=gen)
            for idx in perm.split(cfg.batch_size):
                pred = student.normalized(Xt[idx])[:, 0]
                loss = bc_loss(pred, student.normalize_action(Yt[idx]))
                opt.zero_grad()
                loss.backward()
                opt.step()
                total += float(loss.detach())
                batches += 1
                step += 1
        run.log(
            {
                "step": step,
                "iteration": it + 1,
                "wall_s": round(time.perf_counter() - start, 3),
                "loss/distill": total / max(batches, 1),
                "buffer": len(X),
                "actor": "teacher" if teacher_acts else "student",
                "falls_per_episode": falls / max(episodes, 1) if episodes else None,
            }
        )
        bar.update(1)
    bar.close()
    meta = {
        "kind": "student",
        "env": env_name,
        "bc_spec": dataclasses.asdict(spec),
        "history": cfg.history,
        "teacher": str(tc.path),
    }
    summary = {
        "final_step": step,
        "iterations": cfg.iterations,
        "buffer": len(X),
        "wall_s": round(time.perf_counter() - start, 3),
    }
    run.save(step, model=student.state_dict(), trainer=optimizer_state(opt), meta=meta)
    return run.finish(summary)
