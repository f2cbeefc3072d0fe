import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run the physiflow CLI in a fresh interpreter, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "physiflow", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture
def tmp(tmp_path: Path) -> Path:
    return tmp_path


@pytest.fixture(scope="session")
def pendulum_expert(tmp_path_factory) -> Path:
    """A tiny PPO run on Pendulum-v1: an expert for recording tests (quality irrelevant)."""
    from physiflow.cli import main

    out = tmp_path_factory.mktemp("expert") / "run"
    assert (
        main(["train", "ppo", "--preset", "debug", "--env", "Pendulum-v1", "--out", str(out)]) == 0
    )
    return out


@pytest.fixture(scope="session")
def pendulum_demos(pendulum_expert, tmp_path_factory) -> Path:
    """Four recorded episodes of the Pendulum expert."""
    from physiflow.cli import main

    out = tmp_path_factory.mktemp("demos") / "demos"
    assert (
        main(
            [
                "record",
                "--policy",
                str(pendulum_expert),
                "--env",
                "Pendulum-v1",
                "--episodes",
                "4",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    return out
