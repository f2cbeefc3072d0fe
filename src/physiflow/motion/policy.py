"""A PhysiFlow checkpoint (kind ``physiflow``): System 2 and System 1 of PhysiFlow's assembly,
loaded for the hierarchy (``hierarchy/physiflow.py``)."""

from __future__ import annotations

from physiflow.errors import UserError
from physiflow.motion.model import PhysiFlowConfig, PhysiFlowModel
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.loaders import DEFAULT_OPTIONS, ActOptions
from physiflow.vla.language import MiniLM


class PhysiFlowLoaded:
    kind = "physiflow"
    eval_batch = 1

    def __init__(self, c: ckpt.Checkpoint, device: str = "cpu"):
        self.checkpoint = c
        meta = c.meta
        cfg = dict(meta["physiflow_config"])
        cfg.setdefault("goal", 0.0)  # checkpoints from before the goal readout have none
        self.model = PhysiFlowModel(PhysiFlowConfig(**cfg)).eval()
        prefix = "model."
        state = {k[len(prefix) :]: v for k, v in c.model.items() if k.startswith(prefix)}
        ckpt.load_into(self.model, state, c.path)
        self._language = None

    @property
    def language(self) -> MiniLM:
        if self._language is None:  # a few seconds: after the checks
            self._language = MiniLM()
        return self._language

    @property
    def env(self) -> str | None:
        return self.checkpoint.meta.get("env")

    def check_env(self, spec, env_name: str) -> None:
        raise UserError(
            f"{self.checkpoint.path} holds PhysiFlow's System 2 and System 1: it runs inside "
            "the hierarchy (physiflow hierarchy eval --assembly physiflow), not on an env alone"
        )

    def actor(self, env, options: ActOptions = DEFAULT_OPTIONS):
        self.check_env(env.spec, "this env")
