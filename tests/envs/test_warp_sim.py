"""The MuJoCo Warp backend against the CPU one on a short g1-stand rollout: the same resets,
actions, pushes and randomised physics give the same trajectory to float32 rounding, once
the constraint solver converges (the scene's own 3 iterations stop short of it, and two
engines stopped short differ by up to 0.04 rad after one control step).

Runs where a CUDA GPU and mujoco-warp exist; elsewhere it is skipped, unless
PHYSIFLOW_WARP_CPU=1 asks for Warp's CPU device (slow: its kernels compile for minutes)."""

import os

import numpy as np
import pytest

from physiflow.envs import make

wp = pytest.importorskip("warp")
pytest.importorskip("mujoco_warp")
if wp.get_cuda_device_count() == 0 and os.environ.get("PHYSIFLOW_WARP_CPU") != "1":
    pytest.skip("no CUDA GPU (set PHYSIFLOW_WARP_CPU=1 to check on Warp's CPU device)",
                allow_module_level=True)  # fmt: skip


OPTIONS = ("solver_iterations=50", "push.interval_s=0.1,0.3")  # converged; pushes from 0.1 s


def _rollout(physics: str, steps: int = 20):
    env = make("g1-stand", num_envs=4, seed=3, options=(f"physics={physics}", *OPTIONS))
    obs = env.reset()
    rng = np.random.default_rng(0)
    qpos, rewards = [], []
    for _ in range(steps):
        obs, r, *_ = env.step(0.3 * rng.standard_normal((4, env.spec.action_space.dim)))
        qpos.append(env.sim.qpos.copy())
        rewards.append(r)
    env.close()
    return np.array(qpos), obs["policy"], np.array(rewards)


def test_the_warp_backend_steps_what_the_cpu_one_does():
    q_cpu, obs_cpu, r_cpu = _rollout("cpu")
    q_warp, obs_warp, r_warp = _rollout("warp")
    np.testing.assert_allclose(q_warp, q_cpu, atol=1e-4)
    np.testing.assert_allclose(obs_warp, obs_cpu, atol=1e-4)
    np.testing.assert_allclose(r_warp, r_cpu, atol=1e-4)
