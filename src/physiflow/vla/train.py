"""``physiflow train vla``: fit a VLA to a g1-reach dataset; checkpoints, resume, metrics."""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from physiflow import __version__
from physiflow.errors import UserError
from physiflow.il.dataset import Dataset
from physiflow.rl.optim import Adam, clip_grad_norm
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.logging import MetricsLogger, truncate_metrics
from physiflow.utils.seeding import seed_everything
from physiflow.vla.language import MINILM_DIM, MiniLM, WordEmbedding, words
from physiflow.vla.model import VLA, VLAConfig
from physiflow.vla.tokenizer import ActionTokenizer

IMAGE_KEY = "observation.images.head"


@dataclass(frozen=True)
class VLATrainConfig:
    """Train a VLA: ``flow`` (pi0.5 action expert), ``tokens`` (OpenVLA) or ``both``."""

    dataset: Path | None = None
    out: Path | None = None
    resume: Path | None = None
    head: Literal["flow", "tokens", "both"] = "flow"
    seed: int = 0
    steps: int = 4000
    minutes: float | None = None
    """Also stop once this much training time has passed (summed over resumed sessions)."""
    batch_size: int = 32
    lr: float = 3e-4
    lr_schedule: Literal["constant", "cosine"] = "cosine"
    """Cosine decay to 10 % of ``lr`` over the run (its steps, or its --minutes when that
    ends it first), after a 200-step linear warm-up."""
    chunk: int = VLAConfig.chunk
    width: int = VLAConfig.width
    depth: int = VLAConfig.depth
    heads: int = VLAConfig.heads
    vit_depth: int = VLAConfig.vit_depth
    patch: int = VLAConfig.patch
    language: Literal["minilm", "learned"] = "minilm"
    token_pretrain_steps: int = 0
    """The text's hybrid schedule (head ``both``): token loss alone for these steps first."""
    insulate: bool = True
    """Stop the flow expert's gradient at the prefix (knowledge insulation; head ``both``
    only: with the flow head alone the expert is what trains the backbone)."""
    film: bool = VLAConfig.film
    """FiLM-condition the ViT's patches on the instruction (see ``VLAConfig.film``)."""
    save_every: int = 500
    log_every: int = 50
    progress: bool = True


class VLAData:
    """Images decoded once, states normalised, actions mapped to [-1, 1] by q01/q99."""

    def __init__(self, path: Path, chunk: int):
        self.ds = ds = Dataset(path)
        if IMAGE_KEY not in ds.features:
            raise UserError(f"dataset {path} has no {IMAGE_KEY!r}; record g1-reach with images")
        self.chunk = chunk
        self.images = np.stack([ds.image(IMAGE_KEY, i) for i in range(len(ds))])
        self.state_mean, self.state_std = ds.normalization("observation.state")
        self.state_std = np.maximum(self.state_std, 1e-6)
        s = ds.stats["action"]
        self.q01 = np.asarray(s["q01"], dtype=np.float32)
        self.q99 = np.asarray(s["q99"], dtype=np.float32)
        self.q99 = np.maximum(self.q99, self.q01 + 1e-3)
        self.tasks = [ds.task(i) for i in range(len(ds))]

    def batch(self, idx: np.ndarray) -> dict:
        w = self.ds.windows(idx, horizon=self.chunk)
        return {
            "image": torch.from_numpy(self.images[idx]).permute(0, 3, 1, 2).float() / 255.0,
            "state": torch.from_numpy(
                (w["observation.state"][:, -1] - self.state_mean) / self.state_std
            ).float(),
            "actions": torch.from_numpy(self.to_unit(w["action"])).float(),
            "texts": [self.tasks[i] for i in idx],
        }

    def to_unit(self, a: np.ndarray) -> np.ndarray:
        return np.clip((a - self.q01) / (self.q99 - self.q01) * 2.0 - 1.0, -1.5, 1.5)


def build(
    cfg: VLATrainConfig, state_dim: int, action_dim: int, image_size: int, vocabulary: list[str]
):
    vcfg = VLAConfig(
        state_dim=state_dim,
        action_dim=action_dim,
        chunk=cfg.chunk,
        image_size=image_size,
        patch=cfg.patch,
        width=cfg.width,
        heads=cfg.heads,
        depth=cfg.depth,
        vit_depth=cfg.vit_depth,
        head=cfg.head,
        insulate=cfg.insulate,
        film=cfg.film,
        lang_dim=MINILM_DIM,
    )
    model = VLA(vcfg)
    words_module = WordEmbedding(vocabulary) if cfg.language == "learned" else None
    return model, words_module


def learning_rate(cfg: VLATrainConfig, step: int, time_fraction: float) -> float:
    """The step size at ``step``; ``time_fraction`` is the share of the time budget used."""
    warm = min(1.0, (step + 1) / 200)
    if cfg.lr_schedule == "constant":
        return cfg.lr * warm
    progress = min(1.0, max(step / max(cfg.steps, 1), time_fraction))
    return cfg.lr * warm * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * progress)))


def train_vla(cfg: VLATrainConfig) -> dict:
    resume = cfg.resume is not None
    if resume:
        saved = json.loads((cfg.resume / "config.json").read_text())
        saved.setdefault("film", False)  # runs from before FiLM conditioning
        saved.update(
            steps=cfg.steps, minutes=cfg.minutes, resume=str(cfg.resume), out=str(cfg.resume)
        )
        cfg = VLATrainConfig(
            **{
                k: (Path(v) if k in ("dataset", "out", "resume") and v else v)
                for k, v in saved.items()
            }
        )
    if cfg.dataset is None or cfg.out is None:
        raise UserError("train vla needs --dataset and --out (or --resume RUN)")
    if not resume and (cfg.out / "config.json").exists():
        raise UserError(f"{cfg.out} already holds a run; pass --resume {cfg.out} to continue it")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    gen = seed_everything(cfg.seed)
    data = VLAData(cfg.dataset, cfg.chunk)
    ds = data.ds
    vocab = sorted({w for t in ds.tasks.values() for w in words(t)})
    model, word_emb = build(
        cfg,
        ds.features["observation.state"]["shape"][0],
        ds.features["action"]["shape"][0],
        data.images.shape[1],
        vocab,
    )
    params = list(model.parameters()) + (list(word_emb.parameters()) if word_emb else [])
    opt = Adam(params, lr=cfg.lr)
    language = word_emb if word_emb is not None else MiniLM()
    tokenizer = ActionTokenizer(torch.full((1,), -1.0), torch.full((1,), 1.0))  # unit range
    step, wall_before = 0, 0.0
    if resume:
        path = ckpt.latest_checkpoint(cfg.out / "checkpoints")
        if path is not None:
            c = ckpt.load_checkpoint(path)
            ckpt.load_into(
                model, {k[6:]: v for k, v in c.model.items() if k.startswith("model.")}, path
            )
            if word_emb is not None:
                ckpt.load_into(
                    word_emb, {k[6:]: v for k, v in c.model.items() if k.startswith("words.")}, path
                )
            opt.load_state_tensors(c.trainer)
            gen.set_state(c.trainer["shuffle_rng"])
            torch.set_rng_state(c.trainer["torch_rng"])
            step = int(c.trainer["step"])
            if "wall_s" in c.trainer:
                wall_before = float(c.trainer["wall_s"])
        truncate_metrics(cfg.out / "metrics.jsonl", step)
    cfg.out.mkdir(parents=True, exist_ok=True)
    config = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    (cfg.out / "config.json").write_text(json.dumps(config, indent=2))
    logger = MetricsLogger(cfg.out, tensorboard=False)
    from tqdm import tqdm

    saved = {"step": step}

    def save() -> None:
        saved["step"] = step
        state = {f"model.{k}": v for k, v in model.state_dict().items()}
        if word_emb is not None:
            state.update({f"words.{k}": v for k, v in word_emb.state_dict().items()})
        meta = {
            "kind": "vla",
            "step": step,
            "env": "g1-reach",
            "vla_config": dataclasses.asdict(model.cfg),
            "language": cfg.language,
            "vocabulary": word_emb.vocabulary if word_emb else None,
            "state_mean": data.state_mean.tolist(),
            "state_std": data.state_std.tolist(),
            "q01": data.q01.tolist(),
            "q99": data.q99.tolist(),
            "physiflow_version": __version__,
        }
        trainer = {
            **opt.state_tensors(),
            "step": torch.tensor(step),
            "wall_s": torch.tensor(wall(), dtype=torch.float64),
            "shuffle_rng": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        ckpt.save_checkpoint(
            cfg.out / "checkpoints",
            str(step),
            config=config,
            model=state,
            trainer=trainer,
            trainer_extra={},
            meta=meta,
            keep=2,
        )

    start = time.perf_counter()

    def wall() -> float:  # training seconds, over every session of this run
        return wall_before + time.perf_counter() - start

    limit = float("inf") if cfg.minutes is None else cfg.minutes * 60.0
    sums: dict[str, float] = {}
    # With a time budget the bar counts training seconds (the step limit may be far away).
    timed = cfg.minutes is not None
    bar = tqdm(
        total=round(limit) if timed else cfg.steps,
        initial=round(wall()) if timed else step,
        unit="s" if timed else "it",
        desc=f"vla {cfg.head}",
        disable=not cfg.progress,
    )
    while step < cfg.steps and wall() < limit:
        idx = torch.randint(0, len(ds), (cfg.batch_size,), generator=gen).numpy()
        b = data.batch(idx)
        b["lang"], b["lang_mask"] = language(b["texts"])
        tokens = (
            tokenizer.encode(b["actions"]).reshape(len(idx), -1) if cfg.head != "flow" else None
        )
        use_flow = step >= cfg.token_pretrain_steps
        out = model.loss(b, tokens, use_flow=use_flow, generator=gen)
        opt.zero_grad()
        out["loss"].backward()
        clip_grad_norm(opt.params, 1.0)
        opt.lr = learning_rate(cfg, step, wall() / limit)
        opt.step()
        step += 1
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach())
        if step % cfg.log_every == 0 or step == cfg.steps:
            n = cfg.log_every if step % cfg.log_every == 0 else step % cfg.log_every
            logger.log(
                {
                    "step": step,
                    "wall_s": round(wall(), 3),
                    "lr": opt.lr,
                    **{f"loss/{k}": v / n for k, v in sums.items()},
                }
            )
            bar.set_postfix(step=step, loss=f"{sums['loss'] / n:.3f}")
            sums = {}
        if step % cfg.save_every == 0 or step == cfg.steps:
            save()
        bar.update(min(round(wall()), bar.total) - bar.n if timed else 1)
    if saved["step"] != step:
        save()  # stopped by the time limit between saves
    bar.close()
    logger.close()
    summary = {"final_step": step, "wall_s": round(wall(), 1)}
    (cfg.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
