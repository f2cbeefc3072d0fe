"""Training PhysiFlow's upper systems on recorded multi-step episodes (a
``physiflow hierarchy record`` dataset: head-camera frames, instructions, arm states, the
motion that followed, the step labels):

    physiflow train siglip --dataset D --out runs/siglip          # the ViT, SigLIP's loss
    physiflow train physiflow --dataset D --vit runs/siglip --out runs/physiflow

Both run on ``utils/fit.py``'s loop (budget, schedule, checkpoints, resume, torchrun).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from physiflow.errors import UserError
from physiflow.motion.cvae import CurriculumConfig, reparameterize
from physiflow.motion.model import PhysiFlowConfig, PhysiFlowModel
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.config import from_plain, to_plain
from physiflow.utils.fit import Fit, FitConfig, fit, resumed
from physiflow.utils.loaders import resolve_checkpoint
from physiflow.utils.run import Run, saved_config
from physiflow.utils.seeding import seed_everything
from physiflow.vla.language import MiniLM
from physiflow.vla.train import VLAData, warm_start


@dataclass(frozen=True)
class SigLIPTrainConfig(FitConfig):
    """Pre-train System 2's ViT with SigLIP's pairwise sigmoid loss on the recorded frames
    and their instructions (frames of the same instruction are positives of each other)."""

    batch_size: int = 64
    model: PhysiFlowConfig = field(default_factory=PhysiFlowConfig)
    """The architecture (the ViT's and the embedding's fields are what this run trains)."""


@dataclass(frozen=True)
class PhysiFlowTrainConfig(FitConfig):
    """Train PhysiFlow's System 2 (CVAE over semantic-motion latents, step heads) and System 1
    (latent flow) together."""

    vit: Path | None = None
    """A ``physiflow train siglip`` run whose towers start System 2's; None: the ViT trains
    from scratch, end to end (the ablation)."""
    init: Path | None = None
    """Start from this PhysiFlow run's (or checkpoint's) weights with a fresh optimiser and
    schedule, the same architecture flags; tensors a newer option adds keep their initial
    values. Its ViT comes with it, so it does not combine with --vit."""
    init_reshaped: bool = False
    """With ``--init``: a tensor whose shape differs from the checkpoint's (each is named)
    keeps the checkpoint's values where the shapes overlap and its initial values elsewhere:
    the motion layers of a model of arm targets continued on ``g1-reach-wholebody``
    demonstrations, whose motion also carries the walk, keep their arm columns."""
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)
    model: PhysiFlowConfig = field(default_factory=PhysiFlowConfig)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.init is not None and self.vit is not None:
            raise UserError("--init and --vit do not combine: the --init run holds its own ViT")


def _resolve(cfg, cls):
    """``cfg``, or for ``--resume`` the run's saved one with the new --steps / --minutes."""
    if cfg.resume is None:
        return cfg
    saved = saved_config(cfg.resume)
    saved.setdefault("failed_demos", "keep")  # runs from before failures were dropped
    if cls is PhysiFlowTrainConfig:  # runs from before the goal readout
        saved.setdefault("model", {}).setdefault("goal", 0.0)
    return resumed(cfg, from_plain(cls, saved))


ARM_TARGETS, WALK = 14, slice(14, 17)
"""A motion's columns: the arm targets, then (on walking data) the base velocity."""


def _data(cfg) -> VLAData:
    if cfg.dataset is None:
        raise UserError("this trainer needs --dataset and --out (or --resume RUN)")
    data = VLAData(cfg.dataset, cfg.model.chunk, cfg.failed_demos)
    if not data.multistep:
        raise UserError(
            f"dataset {cfg.dataset} has no step labels; PhysiFlow's System 2 learns steps, "
            "done and refusal from a `physiflow hierarchy record` dataset"
        )
    if cfg.model.goal_travel:
        width = data.ds.features["action"]["shape"][0]
        if width < WALK.stop:
            raise UserError(
                f"--goal-travel needs walking demonstrations ({ARM_TARGETS} arm targets, then "
                f"the base velocity); {cfg.dataset}'s actions have {width} columns"
            )
        data.goal_travel(WALK)
    return data


def _model_config(cfg, data: VLAData) -> PhysiFlowConfig:
    ds = data.ds
    return dataclasses.replace(
        cfg.model,
        state_dim=ds.features["observation.state"]["shape"][0],
        motion_dim=ds.features["action"]["shape"][0],
        image_size=data.images.shape[1],
        max_steps=int(data.count.max()),
    )


def _meta(kind: str, model: PhysiFlowModel, data: VLAData, **extra) -> dict:
    return {
        "kind": kind,
        "env": "g1-reach-standing",
        "physiflow_config": dataclasses.asdict(model.cfg),
        "language": "minilm",
        "state_mean": data.state_mean.tolist(),
        "state_std": data.state_std.tolist(),
        "q01": data.q01.tolist(),
        "q99": data.q99.tolist(),
        "env_options": list(data.ds.env_options),
        **extra,
    }


class _SigLIPObjective(nn.Module):
    def __init__(self, model: PhysiFlowModel):
        super().__init__()
        self.siglip = model.siglip

    def forward(self, image, feats, mask, labels) -> dict:
        loss = self.siglip.loss(image, feats, mask, labels)
        return {"loss": loss, "temperature": self.siglip.log_t.exp().detach()}


def train_siglip(cfg: SigLIPTrainConfig) -> dict:
    cfg = _resolve(cfg, SigLIPTrainConfig)
    seed_everything(cfg.seed)
    data = _data(cfg)  # before the run directory: bad data, no run
    model = PhysiFlowModel(_model_config(cfg, data))
    resume = cfg.resume is not None
    run = Run(cfg.out, to_plain(dataclasses.replace(cfg, resume=None)), resume=resume,
              device=cfg.device, tensorboard=False, keep=2)  # fmt: skip
    try:
        language = MiniLM()
        objective = _SigLIPObjective(model)

        def inputs(step: int, idx: np.ndarray, generator: torch.Generator) -> tuple:
            rows = data.frames[idx]
            image = torch.from_numpy(data.images[rows]).permute(0, 3, 1, 2).float() / 255.0
            texts = [data.tasks[i] for i in rows]
            feats, mask = language(texts)
            same = np.array([[a == b for b in texts] for a in texts], dtype=np.float32)
            labels = torch.from_numpy(2.0 * same - 1.0)
            return tuple(t.to(run.device) for t in (image, feats, mask, labels))

        spec = Fit(
            {"siglip": model.siglip},
            objective,
            inputs,
            lambda: _meta("siglip", model, data),
            len(data.frames),
            "siglip",
        )
        return fit(cfg, run, spec)
    finally:
        run.close()


class _PhysiFlowObjective(nn.Module):
    def __init__(self, model: PhysiFlowModel):
        super().__init__()
        self.model = model

    def forward(self, batch: dict, beta: float, generator: torch.Generator) -> dict:
        out = self.model.loss(batch, beta, generator)
        out["beta"] = torch.tensor(beta)
        return out


def train_physiflow(cfg: PhysiFlowTrainConfig) -> dict:
    cfg = _resolve(cfg, PhysiFlowTrainConfig)
    seed_everything(cfg.seed)
    data = _data(cfg)
    data.check_schedule(cfg.curriculum.steps_schedule)
    model = PhysiFlowModel(_model_config(cfg, data))
    resume = cfg.resume is not None
    if cfg.vit is not None and not resume:
        c = ckpt.load_checkpoint(resolve_checkpoint(cfg.vit))
        if c.meta.get("kind") != "siglip":
            raise UserError(f"--vit {cfg.vit} is a {c.meta.get('kind')!r} run; expected siglip")
        ckpt.load_into(
            model.siglip, {k[7:]: v for k, v in c.model.items() if k[:7] == "siglip."}, c.path
        )
    own = resume and ckpt.latest_checkpoint(Path(cfg.out) / "checkpoints") is not None
    if cfg.init is not None and not own:  # before the run directory: a bad --init, no run
        warm_start({"model": model}, cfg.init, "physiflow", reshaped=cfg.init_reshaped)
    run = Run(cfg.out, to_plain(dataclasses.replace(cfg, resume=None)), resume=resume,
              device=cfg.device, tensorboard=False, keep=2)  # fmt: skip
    try:
        language = MiniLM()
        objective = _PhysiFlowObjective(model)

        def inputs(step: int, idx: np.ndarray, generator: torch.Generator) -> tuple:
            rng = np.random.default_rng([cfg.seed, run.rank, step])
            # The task curriculum: single steps first, then longer instructions.
            idx = data.admit(idx, cfg.curriculum.admitted_steps(step), rng)
            b = data.batch(idx, rng)
            b["lang"], b["lang_mask"] = language(b["texts"])
            b = {k: v.to(run.device) if torch.is_tensor(v) else v for k, v in b.items()}
            return b, cfg.curriculum.kl_weight(step), generator

        spec = Fit(
            {"model": model},
            objective,
            inputs,
            lambda: _meta("physiflow", model, data, vit=None if cfg.vit is None else str(cfg.vit)),
            len(data.frames),
            "physiflow",
            find_unused=True,  # the posterior sits out the deterministic ablation
        )
        return fit(cfg, run, spec)
    finally:
        run.close()


@torch.no_grad()
def latent_gap(checkpoint: Path, dataset: Path, frames: int = 512, seed: int = 0) -> dict:
    """What System 1 loses by reading the prior's z at run time instead of the posterior's
    in training: its flow loss on ``frames`` training frames (feasible instructions) with z
    = a posterior draw (what the CVAE term trains on), the posterior's mean, the prior's mean
    (what System 2 sends), a prior draw, and zeros (no intent at all). The same flow noise
    and times for each."""
    from physiflow.utils.loaders import load_policy

    loaded = load_policy(checkpoint)
    if getattr(loaded, "kind", None) != "physiflow":
        raise UserError(
            f"{checkpoint} is a {getattr(loaded, 'kind', '?')} checkpoint; expected a physiflow "
            "one (physiflow train physiflow)"
        )
    model = loaded.model.eval()
    data = VLAData(dataset, model.cfg.chunk, "drop")
    language = MiniLM()
    rng = np.random.default_rng(seed)
    sums: dict[str, float] = {}
    n = 0
    size = min(64, len(data.frames))
    for it in range(max(1, frames // size)):
        b = data.batch(rng.choice(len(data.frames), size, replace=False), rng)
        b["lang"], b["lang_mask"] = language(b["texts"])
        keep = b["refuse"] < 0.5
        c = model.condition(b["image"], b["lang"], b["lang_mask"], b["state"], b["step"])
        mu_q, logvar_q = model.cvae.posterior_of(b["actions"], c)
        mu_p, logvar_p = model.cvae.prior(c)
        eps = torch.randn(mu_q.shape, generator=torch.Generator().manual_seed(seed + it))
        zs = {
            "posterior_draw": reparameterize(mu_q, logvar_q, eps),
            "posterior_mean": mu_q,
            "prior_mean": mu_p,
            "prior_draw": reparameterize(mu_p, logvar_p, eps),
            "zeros": torch.zeros_like(mu_p),
        }
        for name, z in zs.items():
            g = torch.Generator().manual_seed(seed + 1000 + it)
            per = model.system1.flow_loss(z, b["state"], b["actions"], g)[keep]
            sums[name] = sums.get(name, 0.0) + float(per.sum())
        n += int(keep.sum())
    return {"frames": n, **{f"flow_{k}": round(v / max(n, 1), 5) for k, v in sums.items()}}
