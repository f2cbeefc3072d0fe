"""``physiflow bench vla``: time to produce one action chunk at the default model size."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from physiflow.vla.export import OnnxExpert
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
    observation (image, lang, lang_mask, state); two warm-up calls first. The flow head is
    timed twice, interleaved: in eager PyTorch (``chunk_latency_ms_*``) and with the expert's
    Euler steps as one onnxruntime graph (``onnx_chunk_latency_ms_*``, what System 1 runs)."""
    samplers = {"chunk_latency": model.sample_flow if head != "tokens" else model.sample_tokens}
    if head != "tokens":
        expert = OnnxExpert(model)

        @torch.no_grad()
        def onnx_chunk(image, lang, lang_mask, state):
            kvs, keep = model.encode_prefix(image, lang, lang_mask, state)
            return expert(kvs, keep, state)

        samplers["onnx_chunk_latency"] = onnx_chunk
    times: dict[str, list[float]] = {name: [] for name in samplers}
    for sample in samplers.values():
        for _ in range(2):
            sample(**batch)
    for _ in range(repeats):
        for name, sample in samplers.items():
            start = time.perf_counter()
            sample(**batch)
            times[name].append((time.perf_counter() - start) * 1e3)
    out = {}
    for name, t in times.items():
        out[f"{name}_ms_median"] = round(float(np.median(t)), 2)
        out[f"{name}_ms_p95"] = round(float(np.percentile(t, 95)), 2)
    return {**out, "repeats": repeats, "torch_threads": torch.get_num_threads()}


def split_latency(repeats: int = 30) -> dict:
    """Psi0's split (``state_in="expert"``, multi-step heads): System 2's cost (the prefix from
    image and instruction, and its heads) and System 1's own (the flow expert alone, on a
    cached prefix, with the current state: eager, and the onnxruntime graph System 1 runs),
    batch of one, medians of interleaved calls."""
    cfg = VLAConfig(
        state_dim=DEFAULT["state_dim"],
        action_dim=DEFAULT["action_dim"],
        chunk=DEFAULT["chunk"],
        image_size=DEFAULT["image_size"],
        state_in="expert",
        max_steps=3,
    )
    model = VLA(cfg).eval()
    image = torch.rand(1, 3, cfg.image_size, cfg.image_size)
    lang = torch.randn(1, DEFAULT["lang_tokens"], cfg.lang_dim)
    mask = torch.ones(1, DEFAULT["lang_tokens"], dtype=torch.bool)
    state, step = torch.randn(1, cfg.state_dim), torch.tensor([0])
    with torch.inference_mode():
        kvs, keep, _ = model.encode(image, lang, mask, None, step)

    def system2():
        with torch.inference_mode():
            _, k, h = model.encode(image, lang, mask, None, step)
            model.heads(h, k, state, step, lang, mask)

    expert = OnnxExpert(model)

    def system1():
        model.sample_expert(kvs, keep, state, None, step)

    def system1_onnx():
        expert(kvs, keep, state, None, step)

    calls = (("system2", system2), ("system1", system1), ("system1_onnx", system1_onnx))
    times: dict[str, list[float]] = {name: [] for name, _ in calls}
    for _ in range(2):
        for _, f in calls:
            f()
    for _ in range(repeats):
        for name, f in calls:
            start = time.perf_counter()
            f()
            times[name].append((time.perf_counter() - start) * 1e3)
    return {
        f"{name}_ms_{stat}": round(float(fn(v)), 2)
        for name, v in times.items()
        for stat, fn in (("median", np.median), ("p95", lambda x: np.percentile(x, 95)))
    }


def bench_vla(head: str, repeats: int = 30, threads: int | None = None) -> dict:
    if threads is not None:
        torch.set_num_threads(threads)
    torch.set_flush_denormal(True)  # as a loaded checkpoint runs (vla/policy.py)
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
    split = split_latency(repeats) if head == "flow" else {}
    return {
        "head": head,
        "chunk": cfg.chunk,
        "action_dim": cfg.action_dim,
        "parameters": sum(p.numel() for p in model.parameters()),
        **chunk_latency(model, batch, head, repeats),
        **split,
    }
