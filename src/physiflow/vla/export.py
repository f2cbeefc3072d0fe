"""System 1's inference graph: the flow expert's K Euler steps on a cached prefix, exported
once to ONNX and run by onnxruntime.

In eager PyTorch a 50-step chunk of the default expert is some 500 small operators (10 Euler
steps x 3 layers of attention, norms and a feed-forward network over 51 tokens), and their
dispatch costs as much as their arithmetic on a laptop CPU. Unrolled into one graph, with
onnxruntime's fusions (attention, layer norm, matmul + bias), the same chunk takes about half
the time (``physiflow bench vla`` reports both). The graph computes exactly what
``VLA.sample_expert`` does for one observation with no padded prefix keys (checked to 1e-5
in the tests); batches, padded prefixes and real-time chunking's guided sampling (which needs
autograd) stay in PyTorch.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import Tensor, nn

from physiflow.vla.flow import euler
from physiflow.vla.model import VLA


def onnx_session(
    graph: nn.Module,
    example: tuple[Tensor, ...],
    input_names: list[str],
    dynamic_axes: dict | None = None,
    threads: int | None = None,
):
    """``graph`` traced on ``example`` into ONNX and loaded into an onnxruntime session with
    every graph optimisation (``threads`` intra-op threads; default torch's)."""
    import onnxruntime as ort

    buffer = io.BytesIO()
    with warnings.catch_warnings(), torch.no_grad():
        # The TorchScript exporter (the newer one needs onnxscript); a traced graph of fixed
        # control flow is what both give.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            graph.eval(),
            example,
            buffer,
            input_names=input_names,
            output_names=["out"],
            dynamic_axes=dynamic_axes or {},
            opset_version=17,
            dynamo=False,
        )
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or torch.get_num_threads()
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # errors only: stderr stays ours
    return ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])


class ExpertGraph(nn.Module):
    """(noise [1, H, D], the prefix's per-layer keys and values [1, heads, P, W/heads] each,
    and, for a model with ``state_in="expert"``, the expert's own token [1, 1, W]) -> the
    action chunk [1, H, D]."""

    def __init__(self, model: VLA):
        super().__init__()
        self.model = model

    def forward(self, noise: Tensor, *inputs: Tensor) -> Tensor:
        m = self.model
        n = 2 * m.cfg.depth
        kv, cond = inputs[:n], (inputs[n] if len(inputs) > n else None)
        kvs = list(zip(kv[0::2], kv[1::2], strict=True))
        return euler(lambda x, t: m.velocity(kvs, None, x, t, cond=cond), noise, m.cfg.flow_steps)


class OnnxExpert:
    """``VLA.sample_expert`` for one observation through onnxruntime (``threads`` intra-op
    threads); anything the graph does not cover falls back to the model itself."""

    def __init__(self, model: VLA, threads: int | None = None):
        cfg = model.cfg
        self.model = model
        heads, dh, p = cfg.heads, cfg.width // cfg.heads, 8
        own = cfg.state_in == "expert"  # the expert's own state (and step) token
        example = (
            torch.zeros(1, cfg.chunk, cfg.action_dim),
            *[torch.zeros(1, heads, p, dh) for _ in range(2 * cfg.depth)],
            *([torch.zeros(1, 1, cfg.width)] if own else []),
        )
        kv = [f"{a}{i}" for i in range(cfg.depth) for a in "kv"]
        self.names = ["noise", *kv, *(["cond"] if own else [])]
        self.session = onnx_session(
            ExpertGraph(model),
            example,
            self.names,
            dynamic_axes={n: {2: "prefix"} for n in kv},
            threads=threads,
        )

    @torch.no_grad()
    def __call__(self, kvs, keep: Tensor, state: Tensor, generator=None, step=None, noise=None):
        m = self.model
        if state.shape[0] != 1 or not bool(keep.all()):
            return m.sample_expert(kvs, keep, state, generator, step, noise)
        noise, cond, _ = m._expert_inputs(keep, state, step, generator, noise)
        feed = {"noise": noise.numpy()}
        if cond is not None:
            feed["cond"] = cond.numpy()
        for i, (k, v) in enumerate(kvs):
            feed[f"k{i}"] = np.ascontiguousarray(k.numpy())
            feed[f"v{i}"] = np.ascontiguousarray(v.numpy())
        return torch.from_numpy(self.session.run(None, feed)[0])
