"""``--env-option physics=...``: bad values and a missing MuJoCo Warp are one-line errors."""

import sys

import pytest

from physiflow.envs import make
from physiflow.errors import UserError


def test_an_unknown_physics_backend_is_refused():
    with pytest.raises(UserError, match="physics"):
        make("g1-stand", num_envs=1, options=("physics=gpu",))


def test_warp_physics_without_mujoco_warp_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)  # as if it were not installed
    with pytest.raises(UserError, match="pip install mujoco-warp"):
        make("g1-stand", num_envs=1, options=("physics=warp",))


def test_solver_iterations_must_be_positive():
    with pytest.raises(UserError, match="solver_iterations must be >= 1"):
        make("g1-stand", num_envs=1, options=("solver_iterations=0",))
