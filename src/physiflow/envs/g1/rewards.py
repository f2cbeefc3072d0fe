"""Reward terms shared by the G1 tasks: small named functions over a batch, unscaled.

Each task computes the terms it uses and multiplies them by the scales in its config
(``scaled``); every term is logged as ``reward/<name>``.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def squared_norm(x: np.ndarray) -> np.ndarray:
    return np.sum(x * x, axis=1)


def upright(gravity_body: np.ndarray, sigma: float = 0.05) -> np.ndarray:
    """1 when the body's z-axis is vertical, falling off with the horizontal part of gravity."""
    return np.exp(-squared_norm(gravity_body[:, :2]) / sigma)


def height(z: np.ndarray, nominal: float, sigma: float = 0.005) -> np.ndarray:
    return np.exp(-((z - nominal) ** 2) / sigma)


def tracking(error_sq: np.ndarray, sigma: float = 0.25) -> np.ndarray:
    """exp(-error^2 / sigma): 1 at perfect tracking."""
    return np.exp(-error_sq / sigma)


def fallen(z: np.ndarray, gravity_body: np.ndarray, min_height: float, min_cos_tilt: float):
    """Pelvis below ``min_height`` or tilted past the angle whose cosine is ``min_cos_tilt``."""
    return (z < min_height) | (-gravity_body[:, 2] < min_cos_tilt)


def scaled(scales, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Multiply each term by the config field of the same name; a term without a scale, or a
    scale without a term, is a bug worth failing on."""
    names = [f.name for f in dataclasses.fields(scales)]
    missing = set(names) ^ set(values)
    if missing:
        raise KeyError(f"reward terms and scales disagree on {sorted(missing)}")
    return {name: getattr(scales, name) * values[name] for name in names}
