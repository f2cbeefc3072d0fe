"""Random search over PPO settings for wall-clock time to solve CartPole-v1 (the measurement
of ``benchmarks/ppo_cartpole.py``: deterministic 20-episode evaluation every 512 steps,
clock paused while it runs). Each trial trains ``--seeds`` seeds; its score is the median
seconds to solve (unsolved within ``--max-steps`` counts as infinite). The best settings are
then re-run on fresh seeds, so that the reported time is not the luck of the search seeds.

    python benchmarks/cartpole_search.py --trials 60 --seeds 5
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).parent))
from ppo_cartpole import solve_physiflow  # noqa: E402

from physiflow.rl.config import PPOConfig, preset  # noqa: E402


def solve(ppo: dict, total_steps: int, seed: int, max_steps: int) -> tuple[float, int | None]:
    """Seconds and environment steps to solve (inf and None when not within max_steps)."""
    base = preset("default")
    cfg = dataclasses.replace(
        base, total_steps=total_steps, ppo=dataclasses.replace(base.ppo, **ppo)
    )
    r = solve_physiflow(seed, cfg, max_steps)
    return (r["solved_s"] or float("inf")), r["solved_steps"]


def sample(rng: np.random.Generator) -> tuple[dict, int]:
    num_envs = int(rng.choice([4, 8, 16]))
    num_steps = int(rng.choice([8, 16, 32, 64]))
    batch = num_envs * num_steps
    mbs = [m for m in (32, 64, 128, 256, 512) if m <= batch and batch % m == 0]
    ppo = {
        "num_envs": num_envs,
        "num_steps": num_steps,
        "minibatch_size": int(rng.choice(mbs)),
        "lr": float(np.exp(rng.uniform(np.log(1e-3), np.log(2e-2)))),
        "epochs": int(rng.integers(1, 11)),
        "gamma": float(rng.choice([0.95, 0.98, 0.99])),
        "gae_lambda": float(rng.choice([0.8, 0.9, 0.95])),
        "clip_eps": float(rng.choice([0.1, 0.2, 0.3])),
        "hidden_sizes": [(16,), (32,), (64,), (32, 32), (64, 64)][int(rng.integers(5))],
        "activation": str(rng.choice(["tanh", "relu"])),
        "anneal_clip": bool(rng.random() < 0.5),
        "lr_schedule": str(rng.choice(["linear", "constant"])),
        "entropy_coef": float(rng.choice([0.0, 0.0, 0.01])),
        "max_grad_norm": float(rng.choice([0.5, 1.0, 10.0])),
        "advantage_norm": str(rng.choice(["rollout", "minibatch"])),
    }
    total = int(rng.choice([20_000, 40_000, 70_000]))
    PPOConfig(**ppo)  # raises on an invalid combination
    return ppo, total


LOCAL = {  # one change at a time from the default preset
    "epochs": [2, 6, 8],
    "lr": [2e-3, 5e-3, 8e-3],
    "num_envs": [4, 16],
    "num_steps": [16, 64],
    "minibatch_size": [32, 128, 256],
    "hidden_sizes": [(32,), (64,), (32, 32)],
    "activation": ["relu"],
    "gae_lambda": [0.9, 0.95],
    "gamma": [0.99],
    "advantage_norm": ["minibatch"],
    "max_grad_norm": [1.0, 5.0],
    "anneal_clip": [False],
}


def local_trials() -> list[tuple[dict, int]]:
    total = preset("default").total_steps
    out = [({}, total), ({}, 30_000), ({}, 15_000)]
    for key, values in LOCAL.items():
        for v in values:
            try:
                PPOConfig(**{**dataclasses.asdict(preset("default").ppo), key: v})
            except Exception:  # noqa: BLE001 - an invalid combination is skipped
                continue
            out.append(({key: v}, total))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--mode", choices=("random", "local"), default="random")
    ap.add_argument("--trials", type=int, default=60)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--max-steps", type=int, default=30_000)
    ap.add_argument("--out", type=Path, default=Path("runs/bench/cartpole_search.jsonl"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if args.mode == "local":
        trials = local_trials()
    else:
        trials = [({}, preset("default").total_steps)]  # the current default first
        trials += [sample(rng) for _ in range(args.trials)]
    with args.out.open("a") as f:
        for ppo, total in trials:
            runs = [solve(ppo, total, s, args.max_steps) for s in range(args.seeds)]
            times = [t for t, _ in runs]
            row = {
                "ppo": ppo,
                "total_steps": total,
                "times": [round(t, 3) for t in times],
                "steps": [n for _, n in runs],
                "median_s": round(statistics.median(times), 3),
            }
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
