"""The PPO runner: steps batched envs, hands transitions to PPO, logs, and checkpoints.

The run directory is ``physiflow.utils.run.Run``'s. ``resume`` continues from the latest
checkpoint: model, optimizer, RNG streams, normalisers, the env's own state where it can give
it, and the observation the rollout had reached.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from physiflow.envs import make
from physiflow.errors import UserError
from physiflow.rl.config import TrainConfig, to_dict
from physiflow.rl.models import ActorCritic, ModelSpec
from physiflow.rl.normalizer import RewardScaler
from physiflow.rl.ppo import PPO
from physiflow.rl.storage import RolloutStorage
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.distributed import broadcast_parameters, parameter_checksum
from physiflow.utils.loaders import warm_start
from physiflow.utils.run import Run
from physiflow.utils.seeding import seed_everything

log = logging.getLogger(__name__)


def build_model(cfg: TrainConfig, spec) -> ActorCritic:
    p = cfg.ppo
    actor_obs = p.actor_obs
    if p.action_bounds != "env" and not spec.action_space.bounded:
        raise UserError(
            f"--action-bounds {p.action_bounds} needs a continuous action box with finite "
            "bounds; "
            f"{cfg.env} has {spec.action_space.kind} actions"
            + (f" in [{min(a.low)}, {max(a.high)}]" if (a := spec.action_space).low else "")
        )
    model_spec = ModelSpec(
        obs_shapes=dict(spec.obs_shapes),
        action_space=spec.action_space,
        actor_obs=actor_obs,
        critic_obs=actor_obs if p.layout == "shared" else p.critic_obs,
        layout=p.layout,
        hidden_sizes=p.hidden_sizes,
        critic_hidden_sizes=p.critic_hidden_sizes,
        activation=p.activation,
        init_log_std=initial_log_std(p, spec.action_space),
        normalize_obs=p.normalize_obs,
        action_bounds=p.action_bounds,
    )
    return ActorCritic(model_spec)


def initial_log_std(p, space) -> float | tuple[float, ...]:
    """--init-log-std, or with --init-std the log of that fraction of each action dimension's
    half-range (high - low) / 2; under a tanh squash the Gaussian lives where the box is
    (-1, 1), so the fraction is the std itself."""
    if p.init_std is None or space.kind == "discrete":
        return p.init_log_std
    if p.action_bounds == "tanh":
        return math.log(p.init_std)
    half = (np.asarray(space.high) - np.asarray(space.low)) / 2
    if not np.isfinite(half).all():
        log.warning(
            "--init-std %s is relative to the action range, but the action box has infinite "
            "bounds: starting from --init-log-std %s instead",
            p.init_std,
            p.init_log_std,
        )
        return p.init_log_std
    return tuple(float(v) for v in np.log(p.init_std * half))


class PPORunner:
    def __init__(self, cfg: TrainConfig, out: Path, resume: bool = False):
        self.cfg, self.out = cfg, Path(out)
        torch.set_num_threads(cfg.torch_threads)
        self.run = Run(
            out,
            {**to_dict(cfg), "resume": None},
            resume=resume,
            device=cfg.device,
            tensorboard=cfg.tensorboard,
            keep=cfg.keep_checkpoints,
        )
        try:
            self._build(resume)
        except BaseException:
            self.run.close()
            raise

    def _build(self, resume: bool) -> None:
        cfg, p = self.cfg, self.cfg.ppo
        self.rank, self.world, self.device = self.run.rank, self.run.world_size, self.run.device
        self._on_cpu = self.device.type == "cpu"
        self.generator = seed_everything(cfg.seed)

        self.env = make(
            cfg.env,
            num_envs=p.num_envs,
            seed=cfg.seed + 1000 * self.rank,
            options=cfg.env_option,
            **({"config": cfg.task} if cfg.task is not None else {}),
        )
        spec = self.env.spec
        missing = [g for g in (*p.critic_obs, *p.actor_obs) if g not in spec.obs_shapes]
        if missing:
            raise UserError(
                f"--critic-obs/--actor-obs name {missing}, but {cfg.env} has observation "
                f"groups {sorted(spec.obs_shapes)}"
            )
        self.model = build_model(cfg, spec).to(self.device)
        # Observation groups whose statistics stay as the warm start loaded them (saved with
        # checkpoints, so a resumed run keeps them frozen too).
        self.frozen_norms: tuple[str, ...] = ()
        if cfg.init_actor is not None and not resume:
            self.frozen_norms = warm_start(cfg.init_actor, self.model)
            if cfg.init_actor_norm == "freeze":
                self.frozen_norms = tuple(dict.fromkeys((*self.frozen_norms, *p.actor_obs)))
        if self.world > 1:
            # Same weights everywhere; then each rank samples its own actions.
            broadcast_parameters(self.model)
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
        # The linear schedule's length in updates: the run's, or --lr-anneal-steps' if longer.
        anneal = max(cfg.total_steps, p.lr_anneal_steps or 0)
        num_updates = max(1, math.ceil(anneal / self.steps_per_iter))
        self.algo = PPO(self.model, p, self.storage, num_updates, self.generator, mirror=mirror)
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
        # named reward terms and task metrics, summed since the last log
        self.term_sums: dict[str, float] = {}
        self.term_count = 0
        self.success_sum = self.success_count = 0
        self.obs = self._to_torch(self.env.reset())
        self._load_latest()
        self.run.begin()

    # -- helpers ------------------------------------------------------------------------------
    def _to_torch(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {g: self._tensor(obs[g]) for g in self.groups}

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """A NumPy array as a tensor on the run's device (shared memory on the CPU)."""
        t = torch.from_numpy(array)
        return t if self._on_cpu else t.to(self.device)

    @property
    def is_main(self) -> bool:
        return self.run.is_main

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
            next_obs, reward, terminated, truncated, info = self.env.step(
                self.model.env_action(action).cpu().numpy()
            )
            done = terminated | truncated
            for group in ("reward_terms", "metrics"):  # logged as reward/NAME, metrics/NAME
                prefix = "reward/" if group == "reward_terms" else "metrics/"
                for name, term in info.get(group, {}).items():
                    key = prefix + name
                    self.term_sums[key] = self.term_sums.get(key, 0.0) + float(np.sum(term))
            self.term_count += len(reward)
            self.ep_return += reward
            self.ep_length += 1
            reward_t = self._tensor(reward)
            done_t = self._tensor(done)
            if self.reward_scaler is not None:
                reward_t = self.reward_scaler(reward_t, done_t.cpu()).to(self.device)
            truncated_t = self._tensor(truncated)
            t = self.storage.add(
                obs_n,
                action,
                log_prob,
                value,
                reward_t,
                self._tensor(terminated),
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
        if self.is_main:  # once per run (and per resumed session)
            log.info("PPO gradients: %s", self.algo.gradient_path)
        bar = self.run.progress(
            cfg.total_steps, self.global_step, desc=f"ppo {cfg.env}", enabled=cfg.progress
        )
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
                        **{k: v / max(self.term_count, 1) for k, v in self.term_sums.items()},
                    }
                    if self.success_count:
                        row["success_rate"] = self.success_sum / self.success_count
                    self.run.log(row)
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
        return self.run.finish(summary)

    def close(self) -> None:
        """Release the run directory (training is over, or this runner is discarded)."""
        self.run.close()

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
            "frozen_norms": list(self.frozen_norms),
        }
        meta = {
            "kind": "ppo",
            "iteration": self.iteration,
            "env": self.cfg.env,
            "model_spec": self.model.spec.to_dict(),
        }
        return self.run.save(
            self.global_step, model=self.model.state_dict(), trainer=trainer, extra=extra, meta=meta
        )

    def _load_latest(self) -> None:
        c = self.run.latest()
        if c is None:
            return
        path = c.path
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
                # Only an env that continues its episodes (CartPole) goes on from the saved
                # observation and episode tallies; one whose state is a curriculum's level
                # (g1-wholebody) starts fresh episodes, which must be counted from 0.
                if getattr(self.env, "continues_episodes", False):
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
        self.frozen_norms = tuple(extra.get("frozen_norms", ()))


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None
