"""Teacher-student distillation with DAgger (Ross et al. 2011, https://arxiv.org/abs/1011.0686).

PhysiFlow's System 0 is a teacher-student motion tracker: a teacher trained with privileged
state (true velocities, contact forces, pushes, physics parameters) is distilled into a
student that sees only what a robot senses — the ``policy`` observation (and, with
``--student-obs policy velocity``, a state estimator's noisy base velocity, as ``g1-balance``'s
actor reads it) and a short history of it. The student acts (after ``teacher_iterations`` of
the teacher acting, as DAgger's beta schedule), the teacher labels every visited state, the
labels are aggregated, and the student is refit with the text's L2 loss. Runs checkpoint every
``save_interval`` iterations with the aggregate and continue with ``--resume``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.il.bc import BCPolicy, BCSpec, bc_loss
from physiflow.il.policy import student_input
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.config import to_plain
from physiflow.utils.loaders import load_policy
from physiflow.utils.optim import adamw, optimizer_state
from physiflow.utils.run import Run, resumed_flat
from physiflow.utils.seeding import seed_everything

log = logging.getLogger("physiflow")


@dataclass(frozen=True)
class DistillConfig:
    """DAgger: the student acts, the teacher labels, the student refits on everything seen."""

    teacher: Path | None = None
    env: str | None = None
    """Defaults to the teacher's env."""
    env_option: tuple[str, ...] = ()
    """Task options (``PATH=VALUE``) of the env the student learns in; those that set what an
    action means (``posture_prior=true``) must be the teacher's."""
    out: Path | None = None
    resume: Path | None = None
    """Continue the run in this directory from its latest checkpoint (an iteration boundary):
    the student, its optimizer and the labelled states aggregated so far. The envs start new
    episodes there, as a resumed PPO run's G1 envs do."""
    seed: int = 0
    num_envs: int = 32
    iterations: int | None = None
    """DAgger iterations: 20 for a new run; on --resume, the run's own unless given."""
    steps_per_iteration: int = 100
    """Control steps per env per iteration."""
    teacher_iterations: int = 2
    """Iterations in which the teacher acts (beta = 1) before the student takes over."""
    history: int = 3
    """Policy observations the student sees (this one and the ones before it)."""
    student_obs: tuple[str, ...] = ("policy",)
    """Observation groups the student reads, concatenated in this order, each step of its
    history. ``velocity`` is the noisy base velocity a state estimator gives a real robot (the
    actor of ``g1-stand`` / ``g1-balance`` reads it); ``privileged`` is the teacher's alone."""
    epochs_per_iteration: int = 3
    batch_size: int = 512
    lr: float = 1e-3
    weight_decay: float = 0.0
    """AdamW's decoupled weight decay on weight matrices (biases and norms never decay)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    max_buffer: int = 500_000
    save_interval: int = 10
    """Iterations between checkpoints (and after the last). Each holds the aggregate, one
    policy observation and one label per env step (about 0.25 GB at the default buffer on
    g1-wholebody), which a committed checkpoint leaves out."""
    progress: bool = True

    def __post_init__(self) -> None:
        if self.iterations is None and self.resume is None:
            object.__setattr__(self, "iterations", 20)
        counts = (self.num_envs, self.steps_per_iteration, self.history, self.save_interval)
        if min(counts) < 1 or (self.iterations is not None and self.iterations < 1):
            raise UserError(
                "--num-envs, --iterations, --steps-per-iteration, --history and "
                "--save-interval must be >= 1"
            )
        if not self.student_obs or "privileged" in self.student_obs:
            raise UserError(
                f"--student-obs {' '.join(self.student_obs) or '(none)'}: a student reads what a "
                "robot senses, e.g. policy or policy velocity; privileged is the teacher's"
            )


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


def stack_history(obs: np.ndarray, first: np.ndarray, k: int) -> np.ndarray:
    """What ``History`` hands the student at every step of a recorded stream: ``obs`` [T, N,
    D] the policy observations, ``first`` [T, N] True where an episode starts (its first
    observation fills the slots before it). Returns [T, N, k * D], oldest first. Steps before
    the stream's start count as its first step."""
    steps, envs, dim = obs.shape
    t = np.arange(steps)[:, None]
    start = np.maximum.accumulate(np.where(first, t, 0), axis=0)  # the episode's first step
    out = np.empty((steps, envs, k, dim), dtype=obs.dtype)
    for j in range(k):  # slot j holds step t - (k - 1 - j), not before the episode's first
        out[:, :, j] = obs[np.maximum(t - (k - 1 - j), start), np.arange(envs)]
    return out.reshape(steps, envs, k * dim)


class Aggregate:
    """DAgger's data: every visited state and the teacher's label for it, the newest
    ``max_rows`` kept. Stored as the policy observations of each step (with where episodes
    start) rather than the students' stacked inputs, ``history`` times smaller, so that it fits
    in a checkpoint; ``arrays`` stacks them."""

    def __init__(self, history: int, num_envs: int, max_rows: int):
        self.history, self.max_rows = history, max_rows
        # the steps whose rows can be kept, and the ones before them that their history reads
        self.keep = -(-max_rows // num_envs) + history - 1
        self.obs: list[np.ndarray] = []
        self.first: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []
        self.rows = 0
        """Rows kept (at most ``max_rows``)."""

    def append(self, obs: np.ndarray, first: np.ndarray, label: np.ndarray) -> None:
        self.obs.append(obs.astype(np.float32, copy=True))
        self.first.append(first.copy())
        self.labels.append(label.astype(np.float32, copy=True))
        self.rows = min(self.rows + len(obs), self.max_rows)
        if len(self.obs) > self.keep:
            del self.obs[0], self.first[0], self.labels[0]

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """Inputs [rows, history * D] and labels [rows, A], oldest first."""
        x = stack_history(np.stack(self.obs), np.stack(self.first), self.history)
        y = np.stack(self.labels)
        return (
            x.reshape(-1, x.shape[-1])[-self.rows :],
            y.reshape(-1, y.shape[-1])[-self.rows :],
        )

    def state_dict(self) -> dict[str, torch.Tensor]:
        return {
            "obs": torch.from_numpy(np.stack(self.obs)),
            "first": torch.from_numpy(np.stack(self.first)),
            "labels": torch.from_numpy(np.stack(self.labels)),
            "rows": torch.tensor(self.rows),
        }

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        self.obs = list(state["obs"].numpy())
        self.first = list(state["first"].numpy())
        self.labels = list(state["labels"].numpy())
        self.rows = int(state["rows"])


def distill(cfg: DistillConfig) -> dict:
    cfg = resumed_flat(cfg, ("teacher", "out"), "iterations")
    if cfg.teacher is None:
        raise UserError("train distill needs --teacher DIR and --out DIR (or --resume RUN)")
    torch.set_num_threads(1)
    gen = seed_everything(cfg.seed)
    loaded = load_policy(cfg.teacher, expect=("ppo",))
    teacher, tc = loaded.model, loaded.checkpoint
    env_name = cfg.env or loaded.env
    env = make(env_name, num_envs=cfg.num_envs, seed=cfg.seed, options=cfg.env_option)
    try:
        loaded.check_env(env.spec, env_name)
    except UserError:
        env.close()
        raise
    for g in cfg.student_obs:
        if g not in env.spec.obs_shapes:
            env.close()
            raise UserError(
                f"--student-obs {g}: {env_name} has no such observation group "
                f"(it has {', '.join(sorted(env.spec.obs_shapes))})"
            )
    config = to_plain(dataclasses.replace(cfg, resume=None))
    run = Run(
        cfg.out, config, resume=cfg.resume is not None, tensorboard=False, keep=1, device="cpu"
    )
    try:
        return _dagger(cfg, run, env, env_name, teacher, tc, gen)
    finally:
        run.close()
        env.close()


def _dagger(cfg: DistillConfig, run: Run, env, env_name: str, teacher, tc, gen) -> dict:
    n, groups = cfg.num_envs, tuple(cfg.student_obs)
    obs_dim = sum(env.spec.obs_shapes[g][0] for g in groups)
    action_dim = env.spec.action_space.dim
    spec = BCSpec(obs_dim * cfg.history, action_dim, hidden_sizes=cfg.hidden_sizes)
    student = BCPolicy(spec)
    opt = adamw([student], cfg.lr, cfg.weight_decay)
    data = Aggregate(cfg.history, n, cfg.max_buffer)
    first_it = step = 0
    wall_before = 0.0
    c = run.restore(student, opt)
    if c is not None:
        if "shuffle_rng" in c.trainer:  # (runs from before --resume saved at their end only)
            gen.set_state(c.trainer["shuffle_rng"])
            torch.set_rng_state(c.trainer["torch_rng"])
        first_it = int(c.trainer_extra.get("iteration", c.config["iterations"]))
        step, wall_before = int(c.meta["step"]), float(c.trainer_extra.get("wall_s", 0.0))
        saved = ckpt.load_data(c.path)
        if saved is None:
            log.warning(
                "%s has no %s (a committed checkpoint leaves it out): DAgger's aggregate "
                "starts again from the student's own states",
                c.path,
                ckpt.DATA,
            )
        else:
            data.load_state_dict(saved)
    run.begin()
    meta = {
        "kind": "student",
        "env": env_name,
        "bc_spec": dataclasses.asdict(spec),
        "history": cfg.history,
        "obs_groups": list(groups),
        "teacher": str(tc.path),
    }
    if env.spec.action_space.reference:  # the task option its actions need
        meta["action_reference"] = env.spec.action_space.reference

    def save(iteration: int, wall: float) -> None:
        trainer = {
            **optimizer_state(opt),
            "shuffle_rng": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        extra = {"iteration": iteration, "wall_s": wall}
        run.save(
            step,
            model=student.state_dict(),
            trainer=trainer,
            extra=extra,
            meta=meta,
            data=data.state_dict(),
        )

    # A resumed run's envs start new episodes, on a seed of their own.
    obs = env.reset(seed=cfg.seed + 7919 * first_it if first_it else None)
    seen = student_input(obs, groups)
    hist = History(n, obs_dim, cfg.history)
    hist.reset(seen)
    x = hist.push(seen)
    first = np.ones(n, dtype=bool)
    start = time.perf_counter()
    wall = wall_before
    bar = run.progress(
        cfg.iterations, initial=first_it, desc="distill", unit="it", enabled=cfg.progress
    )
    for it in range(first_it, cfg.iterations):
        falls = episodes = 0
        teacher_acts = it < cfg.teacher_iterations
        for _ in range(cfg.steps_per_iteration):
            with torch.no_grad():
                label = teacher.policy({g: torch.from_numpy(v) for g, v in obs.items()}).numpy()
                own = student(torch.from_numpy(x))[:, 0].numpy()
            data.append(seen, first, label)
            obs, _, terminated, truncated, _ = env.step(label if teacher_acts else own)
            first = terminated | truncated
            falls += int(terminated.sum())
            episodes += int(first.sum())
            seen = student_input(obs, groups)
            if first.any():
                hist.reset(seen, first)
            x = hist.push(seen)
        X, Y = data.arrays()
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
        wall = wall_before + time.perf_counter() - start
        run.log(
            {
                "step": step,
                "iteration": it + 1,
                "wall_s": round(wall, 3),
                "loss/distill": total / max(batches, 1),
                "buffer": len(X),
                "actor": "teacher" if teacher_acts else "student",
                "falls_per_episode": falls / max(episodes, 1) if episodes else None,
            }
        )
        if (it + 1) % cfg.save_interval == 0 or it + 1 == cfg.iterations:
            save(it + 1, wall)
        bar.update(1)
    bar.close()
    summary = {
        "final_step": step,
        "iterations": cfg.iterations,
        "buffer": data.rows,
        "wall_s": round(wall, 3),
    }
    return run.finish(summary)
