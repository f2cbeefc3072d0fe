"""The PPO runner: steps batched envs, hands transitions to PPO, logs, and checkpoints.

A run directory holds ``config.json``, ``metrics.jsonl``, ``tensorboard/``,
``checkpoints/<step>/`` with ``checkpoints/latest``, and ``summary.json`` at the end.
``resume`` continues from the latest checkpoint: model, optimizer, RNG streams, normalisers,
the env's own state where it can give it, and the observation the rollout had reached.
"""

from __future__ import annotations

import json
import math
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from physiflow import __version__
from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.rl.config import TrainConfig, to_dict
from physiflow.rl.models import ActorCritic, ModelSpec
from physiflow.rl.normalizer import RewardScaler
from physiflow.rl.ppo import PPO
from physiflow.rl.storage import RolloutStorage
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.logging import MetricsLogger, truncate_metrics
from physiflow.utils.seeding import seed_everything


def resolve_device(name: str, rank: int = 0) -> torch.device:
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
    return device


def build_model(cfg: TrainConfig, spec) -> ActorCritic:
    p = cfg.ppo
    actor_obs = p.actor_obs
    model_spec = ModelSpec(
        obs_shapes=dict(spec.obs_shapes),
        action_space=spec.action_space,
        actor_obs=actor_obs,
        critic_obs=actor_obs if p.layout == "shared" else p.critic_obs,
        layout=p.layout,
        hidden_sizes=p.hidden_sizes,
        activation=p.activation,
        init_log_std=p.init_log_std,
        normalize_obs=p.normalize_obs,
    )
    return ActorCritic(model_spec)


class PPORunner:
    def __init__(self, cfg: TrainConfig, out: Path, resume: bool = False):
        self.cfg, self.out = cfg, Path(out)
        p = cfg.ppo
        torch.set_num_threads(cfg.torch_threads)
        self.rank, self.world = init_distributed(cfg.device)
        self.device = resolve_device(cfg.device, self.rank)
        self.generator = seed_everything(cfg.seed)

        self.env = make(
            cfg.env, num_envs=p.num_envs, seed=cfg.seed + 1000 * self.rank, options=cfg.env_option
        )
        spec = self.env.spec
        missing = [g for g in (*p.critic_obs, *p.actor_obs) if g not in spec.obs_shapes]
        if missing:
            raise UserError(
                f"--critic-obs/--actor-obs name {missing}, but {cfg.env} has observation "
                f"groups {sorted(spec.obs_shapes)}"
            )
        self.model = build_model(cfg, spec).to(self.device)
        if cfg.init_actor is not None and not resume:
            init_actor(self.model, cfg.init_actor)
        # A behaviour-cloned actor keeps the observation statistics it was fitted with: if they
        # drifted with the states PPO's exploration visits, the cloned skill would decay
        # before the actor had been updated once.
        self.frozen_norms = _bc_groups(cfg)
        if self.world > 1:
            # Same weights everywhere; then each rank samples its own actions.
            _broadcast_parameters(self.model)
            torch.manual_seed(cfg.seed + 7919 * self.rank)
        groups = sorted(set(self.model.spec.actor_obs) | set(self.model.spec.critic_obs))
        self.groups = groups
        action_shape = () if spec.action_space.kind == "discrete" else spec.action_space.shape
        self.storage = RolloutStorage(
            p.num_steps,
            p.num_envs,
            {g: spec.obs_shapes[g] for g in groups},
            action_shape,
            spec.action_space.kind == "discrete",
            self.device,
        )
        self.steps_per_iter = p.batch_size * self.world
        self.num_iterations = max(1, math.ceil(cfg.total_steps / self.steps_per_iter))
        mirror = spec.mirror
        if p.symmetry_coef > 0:
            if mirror is None:
                raise UserError(
                    f"--symmetry-coef needs an env with a left-right mirror; {cfg.env} has none"
                )
            missing = [g for g in p.actor_obs if g not in mirror.obs]
            if missing:
                raise UserError(
                    f"--symmetry-coef: {cfg.env} has no mirror for actor groups {missing}; "
                    f"mirrored groups are {sorted(mirror.obs)}"
                )
        self.algo = PPO(
            self.model, p, self.storage, self.num_iterations, self.generator, mirror=mirror
        )
        self.algo.world = self.world
        for norm in self.model.obs_norm.values():
            norm.world = self.world
        self.reward_scaler = RewardScaler(p.num_envs, p.gamma) if p.scale_rewards else None

        self.global_step = 0
        self.iteration = 0
        self.wall_offset = 0.0
        self.episodes = 0
        self.ep_return = np.zeros(p.num_envs)
        self.ep_length = np.zeros(p.num_envs, dtype=np.int64)
        self.recent_returns: deque[float] = deque(maxlen=100)
        self.recent_lengths: deque[int] = deque(maxlen=100)
        self.interval_returns: list[float] = []  # episodes finished since the last log row
        self.term_sums: dict[str, float] = {}  # named reward terms, summed since the last log
        self.term_count = 0
        self.success_sum = self.success_count = 0
        self.obs = self._to_torch(self.env.reset())
        self.lock = ckpt.RunLock(self.out).acquire() if self.is_main else None
        if resume:
            self._load_latest()

    # -- helpers ------------------------------------------------------------------------------
    def _to_torch(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {g: torch.from_numpy(obs[g]).to(self.device) for g in self.groups}

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # -- sampling -----------------------------------------------------------------------------
    def _rollout(self) -> None:
        p = self.cfg.ppo
        if p.rollout == "episode":
            # The text's loop: a fresh episode for every update.
            self.obs = self._to_torch(self.env.reset())
            self.ep_return[:] = 0.0
            self.ep_length[:] = 0
        for _ in range(p.num_steps):
            obs_n = self.model.normalize(self.obs)
            action, log_prob, value = self.algo.act(obs_n)
            next_obs, reward, terminated, truncated, info = self.env.step(action.cpu().numpy())
            done = terminated | truncated
            for name, term in info.get("reward_terms", {}).items():
                self.term_sums[name] = self.term_sums.get(name, 0.0) + float(term.sum())
            self.term_count += len(reward)
            self.ep_return += reward
            self.ep_length += 1
            reward_t = torch.from_numpy(reward).to(self.device)
            done_t = torch.from_numpy(done).to(self.device)
            if self.reward_scaler is not None:
                reward_t = self.reward_scaler(reward_t, done_t.cpu()).to(self.device)
            truncated_t = torch.from_numpy(truncated).to(self.device)
            t = self.storage.add(
                obs_n,
                action,
                log_prob,
                value,
                reward_t,
                torch.from_numpy(terminated).to(self.device),
                truncated_t,
            )
            self.global_step += p.num_envs * self.world
            self.obs = self._to_torch(next_obs)
            self.model.observe(self.obs, skip=self.frozen_norms)
            if p.obs_norm_update == "step":
                self.model.commit_normalizers()
            if done.any():
                if truncated.any():
                    final = self.model.normalize(self._to_torch(info["final_obs"]))
                    self.algo.bootstrap_truncated(t, final, truncated_t)
                if "success" in info:
                    self.success_sum += int(np.asarray(info["success"])[done].sum())
                    self.success_count += int(done.sum())
                self._finish_episodes(done)
                if p.rollout == "episode":
                    break
        else:
            if p.rollout == "episode":
                # The text's loop caps an episode at num_steps; it still counts as one.
                self._finish_episodes(np.ones(p.num_envs, dtype=bool))
        self.algo.compute_returns(self.model.normalize(self.obs))

    def _finish_episodes(self, done: np.ndarray) -> None:
        for i in np.flatnonzero(done):
            self.recent_returns.append(float(self.ep_return[i]))
            self.recent_lengths.append(int(self.ep_length[i]))
            self.interval_returns.append(float(self.ep_return[i]))
            self.episodes += 1
        self.ep_return[done] = 0.0
        self.ep_length[done] = 0

    def _explained_variance(self) -> float:
        n = self.storage.size
        values = self.storage.values[:n].flatten()
        returns = self.storage.returns[:n].flatten()
        var = returns.var()
        return float("nan") if var == 0 else float(1.0 - (returns - values).var() / var)

    # -- main loop ----------------------------------------------------------------------------
    def train(self, callback: Callable[[PPORunner], bool] | None = None) -> dict:
        cfg = self.cfg
        logger = None
        if self.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            # A resume may override flags (a smaller lr, a new loss term): the file always
            # says what the run continues with, so a second resume keeps the overrides.
            config_path = self.out / "config.json"
            config = json.loads(json.dumps({**to_dict(cfg), "resume": None}))
            if not config_path.exists() or json.loads(config_path.read_text()) != config:
                ckpt.write_json_atomic(config_path, config)
            logger = MetricsLogger(self.out, tensorboard=cfg.tensorboard)
        bar = _progress(cfg, self.global_step, enabled=cfg.progress and self.is_main)
        start = time.perf_counter()
        last_log_time, last_log_step = start, self.global_step
        try:
            while self.global_step < cfg.total_steps:
                self._rollout()
                stats = self.algo.update()
                stats["explained_variance"] = self._explained_variance()
                self.model.commit_normalizers()
                self.storage.clear()
                self.iteration += 1

                if self.iteration % cfg.log_interval == 0 and self.is_main:
                    now = time.perf_counter()
                    sps = (self.global_step - last_log_step) / max(now - last_log_time, 1e-9)
                    last_log_time, last_log_step = now, self.global_step
                    row = {
                        "step": self.global_step,
                        "iteration": self.iteration,
                        "wall_s": round(self.wall_offset + now - start, 4),
                        "steps_per_s": round(sps, 1),
                        "episode_return": _mean(self.interval_returns),
                        "episode_return_100": _mean(self.recent_returns),
                        "episode_length_100": _mean(self.recent_lengths),
                        "episodes": self.episodes,
                        **stats,
                        **{
                            f"reward/{k}": v / max(self.term_count, 1)
                            for k, v in self.term_sums.items()
                        },
                    }
                    if self.success_count:
                        row["success_rate"] = self.success_sum / self.success_count
                    logger.log(row)
                    self.interval_returns = []
                    self.term_sums, self.term_count = {}, 0
                    self.success_sum = self.success_count = 0
                    ret = row["episode_return_100"]
                    bar.set_postfix(ret="-" if ret is None else f"{ret:.1f}", sps=f"{sps:,.0f}")
                bar.update(self.global_step - bar.n)
                done = self.global_step >= cfg.total_steps
                if self.is_main and (self.iteration % cfg.save_interval == 0 or done):
                    self.save(self.wall_offset + time.perf_counter() - start)
                if callback is not None and callback(self):
                    self.save(self.wall_offset + time.perf_counter() - start)
                    break
        finally:
            bar.close()
            if logger is not None:
                logger.close()
        wall = self.wall_offset + time.perf_counter() - start
        summary = {
            "final_step": self.global_step,
            "iterations": self.iteration,
            "wall_s": round(wall, 3),
            "episode_return": _mean(self.recent_returns),
            "episodes": self.episodes,
        }
        if self.world > 1:
            summary.update(
                rank=self.rank, world=self.world, param_checksum=parameter_checksum(self.model)
            )
        if self.is_main:
            (self.out / "summary.json").write_text(json.dumps(summary, indent=2))
        self.close()
        return summary

    def close(self) -> None:
        """Release the run directory (training is over, or this runner is discarded)."""
        if self.lock is not None:
            self.lock.release()

    # -- checkpoints --------------------------------------------------------------------------
    def save(self, wall_s: float) -> Path:
        trainer = {
            **self.algo.optimizer.state_tensors(),
            "torch_rng": torch.get_rng_state(),
            "shuffle_rng": self.generator.get_state(),
            "global_step": torch.tensor(self.global_step),
            "iteration": torch.tensor(self.iteration),
            "ep_return": torch.from_numpy(self.ep_return.copy()),
            "ep_length": torch.from_numpy(self.ep_length.copy()),
            **{f"obs.{g}": x for g, x in self.obs.items()},
        }
        if self.reward_scaler is not None:
            trainer.update(
                {f"reward_scaler.{k}": v for k, v in self.reward_scaler.state_dict().items()}
            )
        extra = {
            "lr": self.algo.lr,
            "clip_eps": self.algo.clip_eps,
            "updates_done": self.algo.updates_done,
            "adv_var": self.algo.adv_var,
            "adv_var_count": self.algo.adv_var_count,
            "wall_s": wall_s,
            "episodes": self.episodes,
            "recent_returns": list(self.recent_returns),
            "recent_lengths": list(self.recent_lengths),
            "interval_returns": self.interval_returns,
            "env_state": self.env.state_dict() if hasattr(self.env, "state_dict") else None,
        }
        meta = {
            "kind": "ppo",
            "step": self.global_step,
            "iteration": self.iteration,
            "env": self.cfg.env,
            "model_spec": self.model.spec.to_dict(),
            "physiflow_version": __version__,
            "torch_version": torch.__version__,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        return ckpt.save_checkpoint(
            self.out / "checkpoints",
            str(self.global_step),
            config=to_dict(self.cfg),
            model=self.model.state_dict(),
            trainer=trainer,
            trainer_extra=extra,
            meta=meta,
            keep=self.cfg.keep_checkpoints,
        )

    def _load_latest(self) -> None:
        path = ckpt.latest_checkpoint(self.out / "checkpoints")
        if path is None:
            truncate_metrics(self.out / "metrics.jsonl", 0)
            return
        c = ckpt.load_checkpoint(path)
        ckpt.load_into(self.model, c.model, path)
        t, extra = c.trainer, c.trainer_extra
        try:
            self.algo.optimizer.load_state_tensors(t)
            torch.set_rng_state(t["torch_rng"])
            self.generator.set_state(t["shuffle_rng"])
            self.global_step = int(t["global_step"])
            self.iteration = int(t["iteration"])
            if self.reward_scaler is not None:
                self.reward_scaler.load_state_dict(
                    {k.split(".", 1)[1]: v for k, v in t.items() if k.startswith("reward_scaler.")}
                )
            # The saved env state is rank 0's; other ranks keep their own fresh episodes.
            same_env = self.rank == 0 and hasattr(self.env, "load_state_dict")
            if extra.get("env_state") is not None and same_env:
                self.env.load_state_dict(extra["env_state"])
                self.obs = {g: t[f"obs.{g}"].to(self.device) for g in self.groups}
                self.ep_return = t["ep_return"].numpy().copy()
                self.ep_length = t["ep_length"].numpy().copy()
        except (KeyError, ValueError, RuntimeError) as e:
            raise UserError(f"checkpoint {path} does not match this run ({e})") from None
        # The KL schedule's step size is state and carries on, unless the resume names a new
        # --lr; the other schedules derive it from --lr, so an override takes effect.
        saved_lr = c.config.get("ppo", {}).get("lr")
        if self.cfg.ppo.lr_schedule == "kl" and saved_lr == self.cfg.ppo.lr:
            self.algo.lr = extra["lr"]
        self.algo.optimizer.lr = self.algo.lr  # (clip_eps is --clip-eps or its annealed value)
        self.algo.updates_done = extra["updates_done"]
        self.algo.adv_var = extra.get("adv_var", 0.0)
        self.algo.adv_var_count = extra.get("adv_var_count", 0)
        self.wall_offset = extra["wall_s"]
        self.episodes = extra["episodes"]
        self.recent_returns.extend(extra["recent_returns"])
        self.recent_lengths.extend(extra["recent_lengths"])
        self.interval_returns = list(extra["interval_returns"])
        truncate_metrics(self.out / "metrics.jsonl", self.global_step)


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def _progress(cfg: TrainConfig, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(
        total=cfg.total_steps,
        initial=initial,
        unit="step",
        unit_scale=True,
        disable=not enabled,
        dynamic_ncols=True,
        desc=f"ppo {cfg.env}",
    )


def _bc_groups(cfg: TrainConfig) -> tuple[str, ...]:
    """The actor's observation groups when it starts from a behaviour-cloning run."""
    if cfg.init_actor is None:
        return ()
    from physiflow.rl.evaluate import resolve_checkpoint

    meta = json.loads((resolve_checkpoint(cfg.init_actor) / "meta.json").read_text())
    return tuple(cfg.ppo.actor_obs) if meta.get("kind") == "bc" else ()


def init_actor(model: ActorCritic, path: Path) -> None:
    """``--init-actor``: start from a behaviour-cloning run or from a PPO run."""
    from physiflow.rl.evaluate import resolve_checkpoint

    c = ckpt.load_checkpoint(resolve_checkpoint(path))
    if c.meta.get("kind") == "bc":
        init_actor_from_bc(model, c)
    elif "model_spec" in c.meta:
        init_from_ppo(model, c)
    else:
        raise UserError(
            f"--init-actor {path}: expected a behaviour-cloning or PPO run, "
            f"got a {c.meta.get('kind', 'unknown')!r} checkpoint"
        )


def init_from_ppo(model: ActorCritic, c: ckpt.Checkpoint, adapt_count: float = 1e4) -> None:
    """Warm-start from a PPO checkpoint on a task whose observations extend the old ones:
    the old actor's groups come first in the new actor, and each old group is a prefix of
    the new group of that name (``g1-stand``'s ``policy`` is a prefix of ``g1-balance``'s,
    which appends the arm references; a ``policy`` actor may become ``policy`` +
    ``privileged``). First-layer weights of the new input columns start at zero, so actor
    and critic compute exactly the old outputs on the old inputs; the rest is copied. The
    normalisers keep their statistics but their count is capped at ``adapt_count`` so the
    statistics adapt to the new task's observation distribution within a few rollouts."""
    old = ModelSpec.from_dict(c.meta["model_spec"])
    m = model.spec

    def prefix(old_groups, new_groups) -> bool:
        return tuple(new_groups[: len(old_groups)]) == tuple(old_groups) and all(
            len(old.obs_shapes[g]) == len(m.obs_shapes[g]) == 1
            and old.obs_shapes[g][0] <= m.obs_shapes[g][0]
            for g in old_groups
        )

    body = (old.layout, old.hidden_sizes, old.activation, old.action_space.dim)
    if (
        m.layout != "separate"
        or body != (m.layout, m.hidden_sizes, m.activation, m.action_space.dim)
        or not prefix(old.actor_obs, m.actor_obs)
    ):
        raise UserError(
            f"--init-actor {c.path}: PPO actor (layout, hidden, activation, actions) = {body} "
            f"reading {old.actor_obs} {[old.obs_shapes[g] for g in old.actor_obs]} cannot "
            f"start {(m.layout, m.hidden_sizes, m.activation, m.action_space.dim)} reading "
            f"{m.actor_obs}: the body must match and the old groups must come first"
        )
    state, own = c.model, model.state_dict()

    def columns(groups, spec) -> dict[str, int]:
        out, at = {}, 0
        for g in groups:
            out[g], at = at, at + spec.obs_shapes[g][0]
        return out

    with torch.no_grad():
        for net, old_groups, new_groups in (
            ("actor", old.actor_obs, m.actor_obs),
            ("critic", old.critic_obs, m.critic_obs),
        ):
            if net == "critic" and not prefix(old_groups, new_groups):
                continue  # a critic reading other groups starts fresh
            for key in [k for k in state if k.startswith(f"{net}.")]:
                if key == f"{net}.0.weight":
                    w = torch.zeros_like(own[key])
                    src, dst = columns(old_groups, old), columns(new_groups, m)
                    for g in old_groups:
                        d = old.obs_shapes[g][0]
                        w[:, dst[g] : dst[g] + d] = state[key][:, src[g] : src[g] + d]
                    own[key].copy_(w)
                else:
                    own[key].copy_(state[key])
        if "log_std" in state and "log_std" in own:
            own["log_std"].copy_(state["log_std"])
        for g, norm in model.obs_norm.items():
            if f"obs_norm.{g}.mean" not in state:
                continue
            d = min(norm.mean.shape[0], state[f"obs_norm.{g}.mean"].shape[0])
            norm.mean[:d] = state[f"obs_norm.{g}.mean"][:d]
            norm.var[:d] = state[f"obs_norm.{g}.var"][:d]
            norm.count.fill_(min(float(state[f"obs_norm.{g}.count"]), adapt_count))


def init_actor_from_bc(model: ActorCritic, c: ckpt.Checkpoint) -> None:
    """Copy a behaviour-cloning policy (its loaded checkpoint) into the PPO actor exactly: the
    BC network's layers become the actor's, its action de-normalisation is folded into the
    last layer, and its observation statistics become the actor's observation normaliser."""
    from physiflow.il.train_bc import load_bc

    bc = load_bc(c)
    s, m = bc.spec, model.spec
    want = (m.in_dim(m.actor_obs), m.action_space.dim, m.hidden_sizes, m.activation)
    got = (s.obs_dim, s.action_dim, tuple(s.hidden_sizes), s.activation)
    if m.layout != "separate" or s.chunk != 1 or want != got:
        raise UserError(
            f"--init-actor {c.path}: BC policy (obs, action, hidden, activation) = {got}, "
            f"chunk {s.chunk}; the PPO actor needs {want}, chunk 1, separate layout"
        )
    with torch.no_grad():
        bc_linears = [l for l in bc.net if isinstance(l, torch.nn.Linear)]
        actor_linears = [l for l in model.actor if isinstance(l, torch.nn.Linear)]
        for src, dst in zip(bc_linears, actor_linears, strict=True):
            dst.weight.copy_(src.weight)
            dst.bias.copy_(src.bias)
        last = actor_linears[-1]
        last.weight.mul_(bc.action_std[:, None])
        last.bias.mul_(bc.action_std).add_(bc.action_mean)
        if len(m.actor_obs) != 1 or "policy" not in model.obs_norm:
            raise UserError("--init-actor needs --normalize-obs and an actor that reads 'policy'")
        norm = model.obs_norm["policy"]
        norm.mean.copy_(bc.obs_mean.double())
        norm.var.copy_((bc.obs_std.double() ** 2) - norm.eps)
        norm.count.fill_(1e6)


def init_distributed(device: str) -> tuple[int, int]:
    """(rank, world size). Under ``torchrun`` (WORLD_SIZE > 1) this joins the process group:
    NCCL when the ranks have GPUs, gloo on CPU."""
    import os

    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        use_cuda = torch.cuda.is_available() and device != "cpu"
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _broadcast_parameters(model: torch.nn.Module) -> None:
    import torch.distributed as dist

    for tensor in [*model.parameters(), *model.buffers()]:
        dist.broadcast(tensor.data, src=0)


def parameter_checksum(model: torch.nn.Module) -> float:
    """A number that differs when any weight differs (for checking that ranks agree)."""
    with torch.no_grad():
        return float(sum((p.double() * (i + 1)).sum() for i, p in enumerate(model.parameters())))
