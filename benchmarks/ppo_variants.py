"""Variants of the continuous default on chosen MuJoCo tasks and seeds, beside the default.

A variant replaces fields of the default's PPO config (``--set field=value``, JSON values);
each run trains 1M steps exactly as ``benchmarks/mujoco_suite.py`` trains physiflow (one
process pinned to one core, one torch thread, 10 deterministic evaluation episodes every 100k
steps and at the end) and is kept as ``results/ppo_variants/NAME/TASK.seedS.json``, so an
interrupted comparison continues. Choose a change on seeds the suite does not report (its
seeds are 0-2):

    python benchmarks/ppo_variants.py --name default --tasks Hopper-v5 Walker2d-v5 --seeds 10 11 12
    python benchmarks/ppo_variants.py --name critic256 --set 'critic_hidden_sizes=[256,256]' ...
    python benchmarks/ppo_variants.py --report
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
from pathlib import Path

import torch
from mujoco_suite import TASKS, _write_atomic, run_physiflow

from physiflow.rl.config import PPOConfig

OUT = Path(__file__).parent / "results" / "ppo_variants"


def report() -> None:
    rows: dict[str, dict[str, dict[int, float]]] = {}
    for path in sorted(OUT.glob("*/*.json")):
        d = json.loads(path.read_text())
        rows.setdefault(d["task"], {}).setdefault(d["name"], {})[d["run"]["seed"]] = d["run"][
            "eval_return"
        ]
    for task, by_name in rows.items():
        print(task)
        for name, by_seed in sorted(by_name.items()):
            seeds = " ".join(f"s{s}:{r:.0f}" for s, r in sorted(by_seed.items()))
            print(f"  {name:24s} median {statistics.median(by_seed.values()):7.0f}   {seeds}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--name", help="the variant's name (its results folder)")
    parser.add_argument("--set", nargs="*", default=[], help="PPO field=JSON value")
    parser.add_argument("--tasks", nargs="+", default=["Hopper-v5", "Walker2d-v5"], choices=TASKS)
    parser.add_argument("--seeds", nargs="+", type=int, default=[10, 11, 12])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--core", type=int, default=0)
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.report:
        return report()
    if not args.name:
        parser.error("--name is required unless --report")
    ppo = {}
    for item in args.set:
        field, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set {item!r}: expected field=value")
        if field not in {f.name for f in dataclasses.fields(PPOConfig)}:
            parser.error(f"--set {item!r}: {field!r} is not a PPOConfig field")
        ppo[field] = json.loads(value)
        if isinstance(ppo[field], list):
            ppo[field] = tuple(ppo[field])
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.core})
    torch.set_num_threads(1)
    folder = OUT / args.name
    folder.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        for task in args.tasks:
            path = folder / f"{task}.seed{seed}.json"
            if path.exists():
                continue
            run = run_physiflow(task, seed, args.steps, ppo)
            record = {"name": args.name, "task": task, "steps": args.steps, "ppo": ppo, "run": run}
            _write_atomic(path, json.dumps(record, default=list))
            print(task, seed, args.name, run["eval_return"], run["wall_s"], flush=True)


if __name__ == "__main__":
    main()
