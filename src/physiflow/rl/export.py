"""Export a trained actor, observation normaliser included, to ONNX for deployment."""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
from torch import Tensor, nn

from physiflow.errors import UserError
from physiflow.rl.models import ActorCritic


class DeployedPolicy(nn.Module):
    """Raw ``policy`` observation in, deterministic action out: the exact function that
    ``physiflow eval`` runs (``ActorCritic.policy``), with nothing of the critic."""

    def __init__(self, model: ActorCritic):
        super().__init__()
        if model.spec.actor_obs != ("policy",):
            raise UserError(
                f"export supports actors that read only 'policy', not {model.spec.actor_obs}"
            )
        self.model = model

    def forward(self, obs: Tensor) -> Tensor:
        return self.model.policy({"policy": obs})


def export_onnx(model: ActorCritic, path: Path, opset: int = 17) -> Path:
    import importlib.util

    if importlib.util.find_spec("onnx") is None:
        raise UserError(
            "ONNX export needs the onnx package, which is not installed; "
            "pip install 'physiflow[export]'"
        )
    policy = DeployedPolicy(model.cpu().eval())
    dim = model.spec.in_dim(("policy",))
    example = torch.zeros(1, dim)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of one that needs onnxscript; for a
        # plain MLP the two give the same graph.
        warnings.simplefilter("ignore", DeprecationWarning)
        _export(policy, example, path, opset)
    return path


def _export(policy: nn.Module, example: Tensor, path: Path, opset: int) -> None:
    torch.onnx.export(
        policy,
        (example,),
        str(path),
        input_names=["obs"],
        output_names=["action"],
        dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
        opset_version=opset,
        dynamo=False,
    )
