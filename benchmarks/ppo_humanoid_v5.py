"""Humanoid-v5 at 1M steps: physiflow's PPO against Stable-Baselines3's, same settings.

Both use CleanRL's continuous-control PPO settings (physiflow's ``Humanoid-v5`` preset:
2048 transitions per update from 8 envs, 10 epochs of 64-sample minibatches, lr 3e-4
annealed, observation normalisation and reward scaling, 64x64 tanh networks), one torch
thread each, run one after the other in this process for each seed. Reported per learner:
the mean return of 10 deterministic evaluation episodes at 1M steps and the wall-clock
training time. For reference, CleanRL's published PPO reaches 716 +- 49 on Humanoid-v4.

    pip install -e '.[bench]' && python benchmarks/ppo_humanoid_v5.py [--seeds 1] [--steps 1000000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from physiflow.rl.config import preset
from physiflow.rl.evaluate import evaluate_policy
from physiflow.rl.runner import PPORunner

RESULT = Path(__file__).parent / "results" / "ppo_humanoid_v5.json"


def run_physiflow(seed: int, steps: int) -> dict:
    cfg = dataclasses.replace(
        preset("Humanoid-v5"),
        seed=seed,
        total_steps=steps,
        progress=False,
        tensorboard=False,
        out=Path(tempfile.mkdtemp()),
    )
    start = time.perf_counter()
    runner = PPORunner(cfg, cfg.out)
    runner.train()
    wall = time.perf_counter() - start
    result = evaluate_policy(runner.model, "Humanoid-v5", episodes=10, seed=10_000 + seed)
    return {"seed": seed, "wall_s": round(wall, 1), "eval_return": result["mean_return"]}


def run_sb3(seed: int, steps: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate
    from stable_baselines3.common.vec_env import VecNormalize

    p = preset("Humanoid-v5").ppo
    start = time.perf_counter()
    env = VecNormalize(make_vec_env("Humanoid-v5", n_envs=p.num_envs, seed=seed), gamma=p.gamma)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=p.num_steps,
        batch_size=p.minibatch_size,
        n_epochs=p.epochs,
        gamma=p.gamma,
        gae_lambda=p.gae_lambda,
        learning_rate=lambda f: f * p.lr,
        clip_range=p.clip_eps,
        ent_coef=p.entropy_coef,
        max_grad_norm=p.max_grad_norm,
        policy_kwargs={"net_arch": list(p.hidden_sizes), "activation_fn": torch.nn.Tanh},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    model.learn(steps)
    wall = time.perf_counter() - start
    eval_env = VecNormalize(
        make_vec_env("Humanoid-v5", n_envs=1, seed=10_000 + seed), training=False, norm_reward=False
    )
    eval_env.obs_rms = env.obs_rms
    mean, _ = sb3_evaluate(model, eval_env, n_eval_episodes=10, deterministic=True)
    return {"seed": seed, "wall_s": round(wall, 1), "eval_return": float(mean)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--steps", type=int, default=1_000_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    runs = {"physiflow": [], "sb3": []}
    for seed in range(args.seeds):
        for name, fn in (("physiflow", run_physiflow), ("sb3", run_sb3)):
            r = fn(seed, args.steps)
            runs[name].append(r)
            print(name, r, flush=True)
    summary = {
        "steps": args.steps,
        "runs": runs,
        "median_eval_return": {
            n: statistics.median(r["eval_return"] for r in v) for n, v in runs.items()
        },
        "median_wall_s": {n: statistics.median(r["wall_s"] for r in v) for n, v in runs.items()},
        "numpy": np.__version__,
        "torch": torch.__version__,
    }
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
