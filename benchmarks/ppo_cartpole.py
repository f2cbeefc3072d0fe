"""Time-to-solve CartPole-v1: physiflow's default PPO against Stable-Baselines3's rl-zoo PPO.

Both learners run in this process, alternating seed by seed, on one torch thread each. Every
512 environment steps the current policy plays 20 deterministic episodes (the same batched
evaluation for both, on physiflow's NumPy CartPole, which matches Gymnasium's step for step);
the clock is paused while it does, and a run counts as solved at the first evaluation that
averages >= 475. Reported: the median seconds (learner construction included, evaluation
excluded) and environment steps to solve, and their ratio. A second measurement times the
whole command a user types, process start-up included: ``physiflow train ppo --env
CartPole-v1`` against a script that trains SB3 with the same zoo settings for its 1e5 steps.

    pip install -e '.[bench]' && python benchmarks/ppo_cartpole.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from physiflow.envs.cartpole import CartPole
from physiflow.rl.config import preset
from physiflow.rl.runner import PPORunner

THRESHOLD = 475.0
EVAL_EPISODES = 20
EVAL_EVERY = 512
RESULT = Path(__file__).parent / "results" / "ppo_cartpole.json"


def batched_eval(act, seed: int = 12345) -> float:
    """Mean return of 20 deterministic episodes run side by side; ``act`` maps obs -> actions."""
    env = CartPole(num_envs=EVAL_EPISODES, seed=seed)
    obs = env.reset()["policy"]
    ret = np.zeros(EVAL_EPISODES)
    live = np.ones(EVAL_EPISODES, dtype=bool)
    while live.any():
        o, r, term, trunc, _ = env.step(act(obs))
        ret[live] += r[live]
        live &= ~(term | trunc)
        obs = o["policy"]
    return float(ret.mean())


class Clock:
    """Wall clock with the evaluation time taken out."""

    def __init__(self):
        self.start, self.paused = time.perf_counter(), 0.0

    def pause(self):
        return _Pause(self)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start - self.paused


class _Pause:
    def __init__(self, clock):
        self.clock = clock

    def __enter__(self):
        self.t = time.perf_counter()

    def __exit__(self, *exc):
        self.clock.paused += time.perf_counter() - self.t


def quiet_runner(base, seed: int):
    """A runner for ``base`` without progress bar, TensorBoard or periodic checkpoints, in a
    temporary directory, and its policy as a NumPy obs -> actions function."""
    cfg = dataclasses.replace(
        base,
        seed=seed,
        progress=False,
        tensorboard=False,
        save_interval=10**9,
        out=Path(tempfile.mkdtemp()),
    )
    runner = PPORunner(cfg, cfg.out)

    def act(obs):
        with torch.no_grad():
            return runner.model.policy({"policy": torch.from_numpy(obs)}).numpy()

    return runner, act


def solve_physiflow(seed: int, base=None, max_steps: int | None = None) -> dict:
    """Train ``base`` (the default preset unless given) until solved, or until ``max_steps``."""
    clock = Clock()
    runner, act = quiet_runner(base or preset("default"), seed)
    result = {"solved_s": None, "solved_steps": None}
    next_eval = [EVAL_EVERY]

    def callback(r: PPORunner) -> bool:
        if r.global_step < next_eval[0]:
            return False
        next_eval[0] += EVAL_EVERY
        with clock.pause():
            score = batched_eval(act)
        if score >= THRESHOLD:
            result.update(solved_s=clock.elapsed(), solved_steps=r.global_step)
            return True
        return max_steps is not None and r.global_step >= max_steps

    runner.train(callback)
    return result


def solve_sb3(seed: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    clock = Clock()
    result = {"solved_s": None, "solved_steps": None}

    def linear(start):
        return lambda progress_remaining: progress_remaining * start

    env = make_vec_env("CartPole-v1", n_envs=8, seed=seed)
    model = PPO(
        "MlpPolicy",
        env,
        n_steps=32,
        batch_size=256,
        gae_lambda=0.8,
        gamma=0.98,
        n_epochs=20,
        ent_coef=0.0,
        learning_rate=linear(1e-3),
        clip_range=linear(0.2),
        seed=seed,
        verbose=0,
        device="cpu",
    )

    class Eval(BaseCallback):
        next_eval = EVAL_EVERY

        def _on_step(self) -> bool:
            if self.num_timesteps < self.next_eval:
                return True
            self.next_eval += EVAL_EVERY
            with clock.pause():
                score = batched_eval(lambda o: model.predict(o, deterministic=True)[0])
            if score >= THRESHOLD:
                result.update(solved_s=clock.elapsed(), solved_steps=self.num_timesteps)
                return False
            return True

    model.learn(100_000, callback=Eval())
    return result


SB3_SCRIPT = """
import torch
torch.set_num_threads(1)
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
env = make_vec_env("CartPole-v1", n_envs=8, seed=0)
lin = lambda s: (lambda p: p * s)
PPO("MlpPolicy", env, n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20,
    ent_coef=0.0, learning_rate=lin(1e-3), clip_range=lin(0.2), seed=0, device="cpu"
    ).learn(100_000)
"""


def whole_commands() -> dict:
    out = Path(tempfile.mkdtemp()) / "run"
    t = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "physiflow",
            "train",
            "ppo",
            "--env",
            "CartPole-v1",
            "--seed",
            "0",
            "--out",
            str(out),
            "--no-progress",
        ],
        check=True,
        capture_output=True,
    )
    ours = time.perf_counter() - t
    evaluated = subprocess.run(
        [sys.executable, "-m", "physiflow", "eval", str(out), "--episodes", "20"],
        check=True,
        capture_output=True,
        text=True,
    )
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", SB3_SCRIPT], check=True, capture_output=True)
    sb3 = time.perf_counter() - t
    return {
        "physiflow_train_command_s": round(ours, 2),
        "physiflow_eval_mean_return": json.loads(evaluated.stdout)["mean_return"],
        "sb3_script_s": round(sb3, 2),
        "ratio": round(ours / sb3, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--skip-commands", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)

    runs = {"physiflow": [], "sb3": []}
    for seed in range(args.seeds):
        for name, fn in (("physiflow", solve_physiflow), ("sb3", solve_sb3)):
            r = fn(seed)
            r["seed"] = seed
            runs[name].append(r)
            print(name, r, flush=True)

    def median(name, key):
        vals = [r[key] if r[key] is not None else float("inf") for r in runs[name]]
        return statistics.median(vals)

    summary = {
        "threshold": THRESHOLD,
        "eval_episodes": EVAL_EPISODES,
        "eval_every_steps": EVAL_EVERY,
        "torch_threads": 1,
        "runs": runs,
        "median_solve_s": {n: round(median(n, "solved_s"), 3) for n in runs},
        "median_solve_steps": {n: median(n, "solved_steps") for n in runs},
    }
    summary["time_ratio_physiflow_over_sb3"] = round(
        summary["median_solve_s"]["physiflow"] / summary["median_solve_s"]["sb3"], 4
    )
    if not args.skip_commands:
        summary["whole_command"] = whole_commands()
    summary["machine"] = {"torch": torch.__version__, "cpu_count": os.cpu_count()}
    RESULT.parent.mkdir(parents=True, exist_ok=True)
    RESULT.write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}, indent=2))


if __name__ == "__main__":
    main()
