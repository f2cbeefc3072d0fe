"""Does a dataset written by physiflow load in LeRobot's own ``LeRobotDataset``?

LeRobot pins torch below the version physiflow installs, so it usually lives in another
environment. This script has two halves:

    python benchmarks/lerobot_compat.py write DIR        # in physiflow's environment
    /path/to/lerobot-venv/bin/python benchmarks/lerobot_compat.py check DIR
    python benchmarks/lerobot_compat.py DIR --lerobot-python /path/to/lerobot-venv/bin/python

``check`` loads the dataset offline (HF_HUB_OFFLINE=1), compares every frame's state, action,
image and task string with what was written, and samples a window with ``delta_timestamps``.
The result is written to benchmarks/results/lerobot_compat.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

RESULT = Path(__file__).parent / "results" / "lerobot_compat.json"


def write(root: Path) -> None:
    from physiflow.il.dataset import DatasetWriter, Feature

    rng = np.random.default_rng(0)
    writer = DatasetWriter(
        root,
        fps=50,
        robot_type="unitree_g1",
        features={
            "observation.state": Feature("float32", (6,)),
            "action": Feature("float32", (3,)),
            "observation.images.head": Feature("image", (16, 16, 3)),
        },
    )
    expected = []
    for e in range(3):
        t = 10 + 5 * e
        ep = {
            "observation.state": rng.normal(size=(t, 6)).astype(np.float32),
            "action": rng.normal(size=(t, 3)).astype(np.float32),
            "observation.images.head": rng.integers(0, 256, (t, 16, 16, 3), dtype=np.uint8),
        }
        task = ["touch the red ball", "raise your right arm"][e % 2]
        writer.add_episode(ep, task=task)
        expected.append({k: v.tolist() for k, v in ep.items()} | {"task": task})
    writer.close()
    (root / "expected.json").write_text(json.dumps(expected))


def check(root: Path) -> dict:
    os.environ["HF_HUB_OFFLINE"] = "1"
    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    expected = json.loads((root / "expected.json").read_text())
    ds = LeRobotDataset("physiflow/compat", root=root)
    i, mismatches = 0, 0
    for ep in expected:
        for f in range(len(ep["action"])):
            item = ds[i]
            img = (item["observation.images.head"].permute(1, 2, 0).numpy() * 255).round()
            ok = (
                np.allclose(item["observation.state"].numpy(), ep["observation.state"][f])
                and np.allclose(item["action"].numpy(), ep["action"][f])
                and np.array_equal(
                    img.astype(np.uint8), np.array(ep["observation.images.head"][f], np.uint8)
                )
                and item["task"] == ep["task"]
            )
            mismatches += not ok
            i += 1
    windowed = LeRobotDataset(
        "physiflow/compat", root=root, delta_timestamps={"action": [0.0, 0.02, 0.04]}
    )
    return {
        "lerobot_version": getattr(lerobot, "__version__", "unknown"),
        "frames": len(ds),
        "episodes": ds.num_episodes,
        "mismatched_frames": mismatches,
        "window_action_shape": list(windowed[0]["action"].shape),
        "loads": True,
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("args", nargs="+")
    parser.add_argument("--lerobot-python", default=None)
    ns = parser.parse_args()
    if ns.args[0] == "write":
        write(Path(ns.args[1]))
    elif ns.args[0] == "check":
        print(json.dumps(check(Path(ns.args[1]))))
    else:
        root = Path(ns.args[0])
        write(root)
        py = ns.lerobot_python or sys.executable
        out = subprocess.run([py, __file__, "check", str(root)], capture_output=True, text=True)
        if out.returncode != 0:
            result = {"loads": False, "error": out.stderr.strip().splitlines()[-1:]}
        else:
            result = json.loads(out.stdout.strip().splitlines()[-1])
        RESULT.parent.mkdir(parents=True, exist_ok=True)
        RESULT.write_text(json.dumps(result, indent=2))
        print(json.dumps(result))


if __name__ == "__main__":
    main()
