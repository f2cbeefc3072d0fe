"""``physiflow bench render``: head-camera frames per second of a camera env (offscreen;
``MUJOCO_GL=egl`` on a machine without a display)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from physiflow.envs.registry import make
from physiflow.errors import UserError


@dataclass(frozen=True)
class Args:
    """Head-camera frames per second (offscreen; MUJOCO_GL=egl on a machine without display)."""

    env: str = "g1-reach"
    frames: int = 200

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise UserError(f"--frames must be >= 1, got {self.frames}")


def run(args: Args) -> dict:
    env = make(args.env, num_envs=1)
    if not hasattr(env, "camera_images"):
        env.close()
        raise UserError(f"env {args.env} has no camera; expected g1-reach")
    env.reset()
    env.camera_images()
    zero = np.zeros((1, *env.spec.action_space.shape))
    start = time.perf_counter()
    for _ in range(args.frames):
        env.step(zero)
        env.camera_images()
    total = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(args.frames):
        env.camera_images()
    render_only = time.perf_counter() - start
    env.close()
    return {
        "env": args.env,
        "image": list(env.spec.extras["image_shape"]),
        "frames": args.frames,
        "frames_per_s": round(args.frames / render_only, 1),
        "steps_with_frames_per_s": round(args.frames / total, 1),
    }
