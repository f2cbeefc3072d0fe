"""How well a g1-walk policy follows its velocity command, per direction.

Runs 64 envs for 10 s (500 control steps) with the deterministic policy and compares the
commanded forward velocity with the base's measured one (body frame), over the steps each
env is still up. A policy that stood still would show 0 m/s in every row.

    python benchmarks/g1_walk_tracking.py [training/g1-walk]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from physiflow.envs import make
from physiflow.envs.g1.math import rotate_inverse
from physiflow.rl.evaluate import policy_actor
from physiflow.utils.loaders import load_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("path", nargs="?", default="training/g1-walk")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=10_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = load_policy(args.path, expect=("ppo",))
    model, c = loaded.model, loaded.checkpoint
    act = policy_actor(model)
    env = make("g1-walk", num_envs=args.num_envs, seed=args.seed)
    obs = env.reset()
    up = np.ones(args.num_envs, dtype=bool)
    commanded, measured = [], []
    for _ in range(args.steps):
        obs, _, terminated, truncated, _ = env.step(act(obs))
        up &= ~(terminated | truncated)
        vel = rotate_inverse(env.sim.qpos[:, 3:7], env.sim.qvel[:, :3])[:, 0]
        commanded.append(np.where(up, env.command[:, 0], np.nan))
        measured.append(np.where(up, vel, np.nan))
    cmd, vel = np.array(commanded), np.array(measured)
    rows = {"forward (> 0.5 m/s)": cmd > 0.5, "still (|v| < 0.1)": np.abs(cmd) < 0.1}
    rows["backward (< -0.3 m/s)"] = cmd < -0.3
    result = {
        "checkpoint": str(c.path),
        "up_after_s": round(float(up.mean()), 3),
        "seconds": args.steps * env.spec.control_dt,
    }
    for name, mask in rows.items():
        result[name] = {
            "commanded_vx": round(float(np.nanmean(cmd[mask])), 3),
            "measured_vx": round(float(np.nanmean(vel[mask])), 3),
        }
    env.close()
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
