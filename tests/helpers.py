"""Helpers shared by test modules."""

import subprocess
import sys


def torchrun_two_ranks(*args: str, port: int, timeout: float = 300) -> list[dict]:
    """``torchrun --nproc_per_node 2 physiflow ARGS`` (gloo on the CPU); asserts it succeeded
    and that both ranks end with the same weights; returns the ranks' JSON summaries."""
    import json

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            str(port),
            "-m",
            "physiflow",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summaries = [json.loads(line) for line in proc.stdout.splitlines() if line.startswith("{")]
    assert sorted(s["rank"] for s in summaries) == [0, 1]
    assert summaries[0]["param_checksum"] == summaries[1]["param_checksum"]
    return summaries
