"""``physiflow bench vla``: time to produce one action chunk at the default model size."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from physiflow.vla.model import VLA, VLAConfig


@dataclass(frozen=True)
class Args:
    """Latency of one action chunk (50 steps) at the default VLA size, batch 1."""

    head: Literal["flow", "tokens"] = "flow"
    repeats: int = 30
    threads: int | None = None


def run(args: Args) -> dict:
    return bench_vla(args.head, args.repeats, args.threads)


# The default g1-reach sizes: 14 arm joints' worth of actions per step, a 64x64 camera.
DEFAULT = dict(state_dim=34, action_dim=14, chunk=50, image_size=64, lang_tokens=12)


def chunk_latency(model: VLA, batch: dict, head: str, repeats: int = 30) -> dict:
    """Median and p95 milliseconds to produce one chunk with ``head`` for a batch of one
    observation (image, lang, lang_mask, state); two warm-up calls first."""
    sample = model.sample_flow if head != "tokens" else model.sample_tokens
    for _ in range(2):
        sample(**batch)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        sample(**batch)
        times.append((time.perf_counter() - start) * 1e3)
    return {
        "chunk_latency_ms_median": round(float(np.median(times)), 2),
        "chunk_latency_ms_p95": round(float(np.percentile(times, 95)), 2),
        "repeats": repeats,
        "torch_threads": torch.get_num_threads(),
    }


def bench_vla(head: str, repeats: int = 30, threads: int | None = None) -> dict:
    if threads is not None:
        torch.set_num_threads(threads)
    cfg = VLAConfig(
        state_dim=DEFAULT["state_dim"],
        action_dim=DEFAULT["action_dim"],
        chunk=DEFAULT["chunk"],
        image_size=DEFAULT["image_size"],
        head=head,
    )
    model = VLA(cfg).eval()
    batch = {
        "image": torch.rand(1, 3, cfg.image_size, cfg.image_size),
        "lang": torch.randn(1, DEFAULT["lang_tokens"], cfg.lang_dim),
        "lang_mask": torch.ones(1, DEFAULT["lang_tokens"], dtype=torch.bool),
        "state": torch.randn(1, cfg.state_dim),
    }
    repeats = repeats if head == "flow" else max(3, repeats // 10)
    return {
        "head": head,
        "chunk": cfg.chunk,
        "action_dim": cfg.action_dim,
        "parameters": sum(p.numel() for p in model.parameters()),
        **chunk_latency(model, batch, head, repeats),
    }
