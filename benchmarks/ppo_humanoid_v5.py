"""Humanoid-v5 at 1M steps: physiflow's PPO against Stable-Baselines3's, same settings.

Both use physiflow's ``Humanoid-v5`` preset — CleanRL's continuous-control PPO settings
(2048 transitions per update from 8 envs, 10 epochs of 64-sample minibatches, lr 3e-4
annealed, advantages normalised per minibatch, clipped value loss, observation
normalisation and reward scaling, 64x64 tanh networks) with an initial action std of 0.37
(log-std -1; SB3 gets it as ``log_std_init``) — one torch thread each, run one after the
other in this process for each seed. Reported per learner: the mean return of 10
deterministic evaluation episodes at 1M steps and the wall-clock training time. For
reference, CleanRL's published PPO reaches 716 +- 49 on Humanoid-v4.

    pip install -e '.[bench]' && python benchmarks/ppo_humanoid_v5.py [--seeds 1] [--steps 1000000]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from physiflow.rl.config import preset, to_dict
from physiflow.rl.evaluate import evaluate_policy
from physiflow.rl.runner import PPORunner
from physiflow.utils.logging import read_metrics

RESULT = Path(__file__).parent / "results" / "ppo_humanoid_v5.json"
PARTIAL = RESULT.with_suffix(".partial.json")
PLOT = Path(__file__).resolve().parents[1] / "docs" / "ppo_humanoid_v5.png"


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
    curve = [
        (r["step"], round(r["episode_return_100"], 1))
        for r in read_metrics(cfg.out / "metrics.jsonl")
        if r.get("episode_return_100") is not None
    ]
    return {
        "seed": seed,
        "wall_s": round(wall, 1),
        "eval_return": result["mean_return"],
        "curve": curve,
    }


def run_sb3(seed: int, steps: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate
    from stable_baselines3.common.vec_env import VecNormalize

    p = preset("Humanoid-v5").ppo
    if p.advantage_norm != "minibatch":
        raise SystemExit("SB3 normalises advantages per minibatch; the preset must too")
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
        clip_range_vf=p.clip_eps if p.clip_value else None,
        ent_coef=p.entropy_coef,
        vf_coef=p.value_coef,
        max_grad_norm=p.max_grad_norm,
        policy_kwargs={
            "net_arch": list(p.hidden_sizes),
            "activation_fn": torch.nn.Tanh,
            "log_std_init": p.init_log_std,
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
    from stable_baselines3.common.callbacks import BaseCallback

    curve: list[tuple[int, float]] = []

    class Curve(BaseCallback):  # the mean of the last 100 training episodes, per rollout
        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            if len(self.model.ep_info_buffer):
                mean = float(np.mean([e["r"] for e in self.model.ep_info_buffer]))
                curve.append((int(self.num_timesteps), round(mean, 1)))

    model.learn(steps, callback=Curve())
    wall = time.perf_counter() - start
    eval_env = VecNormalize(
        make_vec_env("Humanoid-v5", n_envs=1, seed=10_000 + seed), training=False, norm_reward=False
    )
    eval_env.obs_rms = env.obs_rms
    mean, _ = sb3_evaluate(model, eval_env, n_eval_episodes=10, deterministic=True)
    return {"seed": seed, "wall_s": round(wall, 1), "eval_return": float(mean), "curve": curve}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--only", choices=("physiflow", "sb3"), help="run one learner (pilots)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    learners = [(n, f) for n, f in (("physiflow", run_physiflow), ("sb3", run_sb3))]
    learners = [(n, f) for n, f in learners if args.only in (None, n)]
    runs: dict[str, list] = {n: [] for n, _ in learners}
    # Finished runs are kept in PARTIAL as they end, so an interrupted benchmark goes on
    # where it stopped instead of starting the hour-long comparison over. Pilots (--only)
    # neither read nor write it; runs of another step count or preset are not reused.
    key = json.loads(json.dumps({"steps": args.steps, "preset": to_dict(preset("Humanoid-v5"))}))
    if args.only is None:
        done = _read_partial(key)
        runs = {n: [r for r in done.get(n, []) if r["seed"] < args.seeds] for n in runs}
    for seed in range(args.seeds):
        for name, fn in learners:
            if any(r["seed"] == seed for r in runs[name]):
                continue
            r = fn(seed, args.steps)
            runs[name].append(r)
            print(name, {k: v for k, v in r.items() if k != "curve"}, flush=True)
            if args.only is None:
                _write_atomic(PARTIAL, json.dumps({**key, "runs": runs}))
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
    if args.only is not None:
        print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))
        return  # a pilot: the result file holds full comparisons only
    _write_atomic(RESULT, json.dumps(summary, indent=2))
    PARTIAL.unlink(missing_ok=True)
    plot(runs, PLOT)
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))


def _read_partial(key: dict) -> dict[str, list]:
    try:
        done = json.loads(PARTIAL.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, json.JSONDecodeError) as e:
        print(f"ignoring {PARTIAL} ({e})", flush=True)
        return {}
    if {k: done.get(k) for k in key} != key:
        print(f"ignoring {PARTIAL}: another step count or preset", flush=True)
        return {}
    print(f"continuing from {PARTIAL}", flush=True)
    return done.get("runs", {})


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def plot(runs: dict[str, list], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    for (name, rs), color in zip(runs.items(), ("tab:blue", "tab:orange"), strict=False):
        for i, r in enumerate(rs):
            steps, ret = zip(*r["curve"], strict=True) if r["curve"] else ((), ())
            evals = [x["eval_return"] for x in rs]
            label = f"{name} (eval at 1M: median {np.median(evals):.0f}, {len(rs)} seeds)"
            ax.plot(steps, ret, color=color, lw=1.2, label=label if i == 0 else None)
    ax.axhline(716, color="k", ls="--", lw=1, label="CleanRL PPO, Humanoid-v4 (716)")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("training return (last 100 episodes)")
    ax.set_title("Humanoid-v5, PPO, same settings (CleanRL's, initial std 0.37)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
