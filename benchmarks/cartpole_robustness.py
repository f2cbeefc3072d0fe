"""Steps to solve CartPole-v1 and the quality of the *final* policy, per seed, for PPO settings.

For each seed: train the default preset (with the given overrides) for its whole budget; every
512 steps until the first success, play the 20 deterministic evaluation episodes of
``ppo_cartpole.py`` (solved = mean >= 475); after the last step, evaluate the final policy the
same way. A setting that solves fast but whose final policies collapse is not a good default.
Steps are seeded, so this comparison is free of the machine's timing noise.

    python benchmarks/cartpole_robustness.py --seeds 24 --set normalize_obs=true
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics

import torch
from ppo_cartpole import EVAL_EVERY, THRESHOLD, batched_eval, quiet_runner

from physiflow.rl.config import preset
from physiflow.rl.runner import PPORunner


def parse_value(text: str):
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def run_seed(cfg, seed: int) -> dict:
    runner, act = quiet_runner(cfg, seed)
    state = {"next": EVAL_EVERY, "solved_steps": None}

    def callback(r: PPORunner) -> bool:
        if state["solved_steps"] is None and r.global_step >= state["next"]:
            state["next"] += EVAL_EVERY
            if batched_eval(act) >= THRESHOLD:
                state["solved_steps"] = r.global_step
        return False

    runner.train(callback)
    return {"seed": seed, "solved_steps": state["solved_steps"], "final_return": batched_eval(act)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=24)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], help="PPO fields, e.g. normalize_obs=true")
    parser.add_argument("--total-steps", type=int, default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    overrides = {k: parse_value(v) for k, v in (item.split("=", 1) for item in args.set)}
    base = preset("default")
    cfg = dataclasses.replace(base, ppo=dataclasses.replace(base.ppo, **overrides))
    if args.total_steps is not None:
        cfg = dataclasses.replace(cfg, total_steps=args.total_steps)
    runs = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        runs.append(run_seed(cfg, seed))
        print(json.dumps(runs[-1]), flush=True)
    steps = [r["solved_steps"] or float("inf") for r in runs]
    print(
        json.dumps(
            {
                "set": overrides,
                "total_steps": cfg.total_steps,
                "seeds": args.seeds,
                "median_solved_steps": statistics.median(steps),
                "final_below_threshold": sum(r["final_return"] < THRESHOLD for r in runs),
            }
        )
    )


if __name__ == "__main__":
    main()
