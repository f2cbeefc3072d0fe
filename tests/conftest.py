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
