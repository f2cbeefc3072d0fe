"""Helpers shared by test modules."""

import socket
import subprocess
import sys


def free_port() -> int:
    """A TCP port nothing listens on now (the OS picks it), so that test runs side by side
    never share a rendezvous port."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_two_ranks(*args: str, timeout: float = 300) -> list[dict]:
    """``torchrun --nproc_per_node 2 physiflow ARGS`` (gloo on the CPU, on a free port);
    asserts it succeeded and that both ranks end with the same weights; returns the ranks'
    JSON summaries."""
    import json

    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            str(free_port()),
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
