"""Batched quaternion helpers (w, x, y, z), NumPy, ``[N, 4]`` and ``[N, 3]``."""

from __future__ import annotations

import numpy as np


def rotate_inverse(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Express world vectors ``v`` in the body frame of orientation ``quat`` (R^T v)."""
    w = quat[:, :1]
    u = -quat[:, 1:]  # the conjugate rotates world -> body
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def gravity_in_body(quat: np.ndarray) -> np.ndarray:
    """The unit gravity direction seen from the body: (0, 0, -1) when upright."""
    down = np.zeros((quat.shape[0], 3))
    down[:, 2] = -1.0
    return rotate_inverse(quat, down)
