"""``physiflow train vla``: fit a VLA to a g1-reach dataset; checkpoints, resume, metrics."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from physiflow.errors import UserError
from physiflow.il.dataset import Dataset
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.config import to_plain
from physiflow.utils.fit import (
    Fit,
    FitConfig,
    admitted_steps,
    check_steps_schedule,
    fit,
    resumed,
)
from physiflow.utils.run import Run, saved_config
from physiflow.utils.seeding import seed_everything
from physiflow.vla.language import MINILM_DIM, ClauseFinder, MiniLM, WordEmbedding, words
from physiflow.vla.model import VLA, VLAConfig
from physiflow.vla.tokenizer import ActionTokenizer

IMAGE_KEY = "observation.images.head"
STEP_KEY, GOAL_KEY = "observation.step", "observation.at_goal"
TRAVEL_SCALE = 0.5
"""Travel of the goal readout (``VLAData.goal_travel``) in units of 0.5 m (or rad)."""
POSSIBLE_KEY, COUNT_KEY = "observation.possible", "observation.num_steps"
DONE_WINDOW = 15
"""Frames after a step was completed in which "is the previous step done?" is asked (yes)."""


@dataclass(frozen=True)
class VLATrainConfig(FitConfig):
    """Train a VLA: ``flow`` (pi0.5 action expert), ``tokens`` (OpenVLA) or ``both``; one
    process or several under ``torchrun`` (DDP)."""

    language: Literal["minilm", "learned"] = "minilm"
    token_pretrain_steps: int = 0
    """The text's hybrid schedule (head ``both``): token loss alone for these steps first."""
    init: Path | None = None
    """Start from this VLA's weights (a run or checkpoint directory) instead of at random:
    the same architecture flags, tensors this model has and it lacks (a newer option's) keep
    their initial values. Its data normalisation is recomputed from --dataset."""
    init_reshaped: bool = False
    """With ``--init``: a tensor whose shape differs from the checkpoint's (each is named)
    keeps the checkpoint's values where the shapes overlap and its initial values elsewhere,
    instead of being an error: the action layers of a VLA of arm targets continued on
    ``g1-reach-wholebody`` demonstrations, whose actions also carry the walk, keep their arm
    columns."""
    model: VLAConfig = field(default_factory=VLAConfig)
    """The architecture (flags without a prefix: ``--width``, ``--head``, ...)."""
    clause_labels: bool = False
    """Train the poolings that read the step's clause (FiLM's, and ``--clause-tokens``') to
    put their attention inside it: a loss on their attention, each clause located by matching
    the dataset's single-step instructions (the parts its multi-step ones were composed
    from). Training labels only; nothing reads them at run time. Needs MiniLM. Measured on
    ``checkpoints/psi0-vla-clause`` trained on with it for 36 min: the attention inside the
    clause went from 0.49 to 1.00, held-out compositions from 0.46 to 0.31 and phrasings
    never seen from 0.88 to 0.57; off by default."""
    refuse_over_clauses: bool = False
    """With ``--split-clauses``: train the refuse head on the largest of its answers for the
    instruction's clauses (each clause read with its step, as System 2 reads them when it
    decides), not on each clause alone. "Cannot be carried out" is recorded per
    instruction, so read clause by clause the feasible clause of an instruction with an
    impossible one is labelled impossible; the largest answer is what System 2 refuses on
    (a multiple-instance loss: one clause impossible is enough, which one is not told)."""
    steps_schedule: tuple[int, ...] = (0,)
    """Multi-step data: the training step at which episodes of 1, 2, 3 instruction steps
    enter the mix (``0 2000 4000``: single steps alone first); episodes of more steps than
    the schedule names enter with the last. The default: all from the start."""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_steps_schedule(self.steps_schedule)
        if self.clause_labels and self.language != "minilm":
            raise UserError("--clause-labels needs --language minilm (its tokens are labelled)")
        if self.model.split_clauses and self.language != "minilm":
            raise UserError("--split-clauses needs --language minilm (its tokens are tagged)")
        if self.refuse_over_clauses and not self.model.split_clauses:
            raise UserError(
                "--refuse-over-clauses needs --split-clauses (without it the model reads the "
                "whole instruction, every clause at once)"
            )
        if self.model.split_clauses and self.clause_labels:
            raise UserError(
                "--split-clauses and --clause-labels do not combine: with the instruction split, "
                "the model reads one clause and there is no other to attend to"
            )

    @staticmethod
    def from_dict(d: dict) -> VLATrainConfig:
        """A saved ``config.json`` (also of runs whose architecture fields were flat)."""
        arch = {f.name for f in dataclasses.fields(VLAConfig)}
        own = {f.name for f in dataclasses.fields(VLATrainConfig)} - {"model"}
        model = dict(d.get("model") or {})
        model.update({k: v for k, v in d.items() if k in arch and k not in own})
        model.setdefault("film", False)  # runs from before FiLM conditioning
        model.setdefault("step_in", "expert")  # runs from before the step entered the prefix
        model.setdefault("film_pool", "mean")  # runs from before FiLM read the step's clause
        if "insulate" in d and "model" not in d:
            model["insulate"] = d["insulate"]
        kw = {k: v for k, v in d.items() if k in own}
        kw.setdefault("failed_demos", "keep")  # runs from before failures were dropped
        for key in ("dataset", "out", "resume", "init"):
            kw[key] = None if kw.get(key) is None else Path(kw[key])
        return VLATrainConfig(**kw, model=VLAConfig(**model))


class _Objective(nn.Module):
    """The VLA's loss as a module (with the learned word embedding, when there is one), so DDP
    synchronises the gradients of everything it trains."""

    def __init__(self, model: VLA, words: nn.Module | None):
        super().__init__()
        self.model, self.words = model, words

    def forward(self, batch: dict, tokens, use_flow: bool, generator: torch.Generator) -> dict:
        if self.words is not None:
            batch["lang"], batch["lang_mask"] = self.words(batch["texts"])
        return self.model.loss(batch, tokens, use_flow=use_flow, generator=generator)


class VLAData:
    """Images decoded once, states normalised, actions mapped to [-1, 1] by q01/q99.

    Samples are numbered 0 .. ``len(frames)`` - 1 over the frames used (``frames``: dataset
    rows); with ``failed_demos="drop"``, the frames of multi-step episodes whose instruction
    was not carried out are left out (the statistics stay the dataset's)."""

    def __init__(self, path: Path, chunk: int, failed_demos: str = "keep"):
        self.ds = ds = Dataset(path)
        self.path = path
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
        # Multi-step data (recorded under the hierarchy): the step being carried out, whether
        # its goal holds, whether the instruction can be carried out at all.
        self.multistep = all(k in ds.arrays for k in (STEP_KEY, GOAL_KEY, POSSIBLE_KEY, COUNT_KEY))
        if self.multistep:
            self.step = ds.arrays[STEP_KEY][:, 0].astype(np.int64)
            self.at_goal = ds.arrays[GOAL_KEY][:, 0]
            self.possible = ds.arrays[POSSIBLE_KEY][:, 0]
            self.count = ds.arrays[COUNT_KEY][:, 0].astype(np.int64)
            # Frames since the active step last changed (within the episode).
            self.since = np.zeros(len(ds), dtype=np.int64)
            for i in range(1, len(ds)):
                same = ds.episode_index[i] == ds.episode_index[i - 1]
                self.since[i] = (
                    self.since[i - 1] + 1 if same and self.step[i] == self.step[i - 1] else 0
                )
            # A chunk ends with its step: the motion of the next step is System 2's to start
            # (it decides when a step is done), so a chunk label never runs into it. Chunks that
            # crossed the boundary taught the expert to leave a goal before reaching it.
            self.until = np.zeros(len(ds), dtype=np.int64)
            end = len(ds)
            for i in range(len(ds) - 1, -1, -1):
                if i + 1 < len(ds) and self.since[i + 1] == 0:
                    end = i + 1
                self.until[i] = end
        self.frames = np.arange(len(ds))
        self.travel: slice | None = None  # see goal_travel
        self.failed_episodes = 0
        if self.multistep and failed_demos == "drop":
            ok = self.episode_succeeded()
            self.failed_episodes = int((~ok[np.unique(ds.episode_index)]).sum())
            self.frames = np.flatnonzero(ok[ds.episode_index])
            if not len(self.frames):
                raise UserError(
                    f"none of the {ds.num_episodes} demonstrations in {path} carried out its "
                    "instruction; --failed-demos keep trains on them anyway"
                )

    def episode_succeeded(self) -> np.ndarray:
        """[episodes] bool: the instruction was carried out -- the last frame is on the last
        step with its goal holding -- or it was impossible (the expert refuses them all)."""
        ds = self.ds
        last = np.r_[np.flatnonzero(np.diff(ds.episode_index)), len(ds) - 1]
        done = (self.step[last] == self.count[last] - 1) & (self.at_goal[last] > 0.5)
        ok = np.zeros(int(ds.episode_index.max()) + 1, dtype=bool)
        ok[ds.episode_index[last]] = done | (self.possible[last] < 0.5)
        return ok

    def check_schedule(self, schedule: tuple[int, ...]) -> None:
        """A one-line error if a task curriculum's first stage would admit no frame."""
        first = admitted_steps(schedule, 0)
        if first is not None and self.multistep:
            counts = self.count[self.frames]
            if not (counts <= first).any():
                raise UserError(
                    f"the task curriculum starts with {first}-step episodes and {self.path} has "
                    f"none (its episodes have {sorted(set(counts.tolist()))} steps); set "
                    "--steps-schedule"
                )

    def admit(self, idx: np.ndarray, most: int | None, rng: np.random.Generator) -> np.ndarray:
        """The task curriculum: samples ``idx`` whose episode has more than ``most``
        instruction steps replaced by samples drawn from those that have at most that many
        (``most`` None: all admitted)."""
        if most is None or not self.multistep:
            return idx
        allowed = self.count[self.frames] <= most
        late = ~allowed[idx]
        if late.any():
            idx = idx.copy()
            idx[late] = rng.choice(np.flatnonzero(allowed), size=int(late.sum()))
        return idx

    def batch(self, idx: np.ndarray, rng: np.random.Generator | None = None) -> dict:
        """The samples ``idx`` (positions in ``frames``)."""
        idx = self.frames[np.asarray(idx)]
        until = self.until if self.multistep else None
        w = self.ds.windows(idx, horizon=self.chunk, until=until)
        out = {
            "image": torch.from_numpy(self.images[idx]).permute(0, 3, 1, 2).float() / 255.0,
            "state": torch.from_numpy(
                (w["observation.state"][:, -1] - self.state_mean) / self.state_std
            ).float(),
            "actions": torch.from_numpy(self.to_unit(w["action"])).float(),
            "texts": [self.tasks[i] for i in idx],
        }
        if self.multistep:
            out.update(self._step_labels(idx, rng or np.random.default_rng(0)))
            # The step's goal: the target the expert held at the end of the step's segment.
            goal = self.to_unit(self.ds.arrays["action"][self.until[idx] - 1])
            if self.travel is not None:  # the walk: how far the base still goes in the step
                left = self.walked[self.until[idx]] - self.walked[idx]
                goal[:, self.travel] = left / TRAVEL_SCALE
            out["goal"] = torch.from_numpy(goal).float()
        return out

    def goal_travel(self, cols: slice) -> None:
        """Make the goal's columns ``cols`` (base velocity, read from the actions) the travel
        left to the end of the step, the velocities summed over its frames times the frame
        time (m, m, rad; / ``TRAVEL_SCALE``), instead of the velocity held at its end, which
        is standing still in every walking demonstration and so says nothing of where to
        stop."""
        walk = self.ds.arrays["action"][:, cols] / self.ds.fps
        # walked[i]: the travel before frame i; a difference within one step is that step's.
        self.travel, self.walked = cols, np.concatenate([np.zeros_like(walk[:1]), walk.cumsum(0)])

    def _step_labels(self, idx: np.ndarray, rng: np.random.Generator) -> dict:
        """The expert's step, and the done head's question and answer for each sample: "is
        the active step done?" (yes where its goal holds) or, just after a step was completed,
        half the time "is the previous step done?" (yes)."""
        step = self.step[idx]
        back = (step > 0) & (self.since[idx] < DONE_WINDOW) & (rng.random(len(idx)) < 0.5)
        query = np.where(back, step - 1, step)
        done = np.where(back, 1.0, self.at_goal[idx])
        return {
            "step": torch.from_numpy(step),
            "query": torch.from_numpy(query),
            "done": torch.from_numpy(done.astype(np.float32)),
            "refuse": torch.from_numpy((1.0 - self.possible[idx]).astype(np.float32)),
            "count": torch.from_numpy(self.count[idx] - 1),
        }

    def to_unit(self, a: np.ndarray) -> np.ndarray:
        return np.clip((a - self.q01) / (self.q99 - self.q01) * 2.0 - 1.0, -1.5, 1.5)


def other_clauses(finder: ClauseFinder, texts: list[str], b: dict, length: int, language):
    """For the refuse head's loss over an instruction's clauses
    (``VLATrainConfig.refuse_over_clauses``): every clause of each impossible multi-step
    instruction other than the one its row reads, as ``others_row`` (the row it belongs to),
    ``others_step`` (its step) and its MiniLM features ``others_lang`` / ``others_mask``;
    empty where the batch has none."""
    rows, steps, clauses = [], [], []
    answers = zip(
        texts, b["refuse"].tolist(), b["query"].tolist(), (b["count"] + 1).tolist(), strict=True
    )
    for i, (text, refuse, query, count) in enumerate(answers):
        if refuse < 0.5 or count < 2:
            continue
        found = finder.clauses(text, count, length, language.tokenizer.decode)
        if found is None:
            continue
        for k, clause in enumerate(found):
            if k != query:
                rows.append(i), steps.append(k), clauses.append(clause)
    if not rows:
        return {}
    lang, mask = language(clauses)
    return {
        "others_row": torch.tensor(rows),
        "others_step": torch.tensor(steps),
        "others_lang": lang,
        "others_mask": mask,
    }


def build(
    cfg: VLATrainConfig,
    state_dim: int,
    action_dim: int,
    image_size: int,
    vocabulary: list[str],
    max_steps: int = 0,
):
    """The model for data of these shapes; multi-step data (``max_steps`` > 0) gets the step
    input and the done / refuse heads."""
    vcfg = dataclasses.replace(
        cfg.model,
        max_steps=max(cfg.model.max_steps, max_steps),
        state_dim=state_dim,
        action_dim=action_dim,
        image_size=image_size,
        lang_dim=MINILM_DIM,
    )
    model = VLA(vcfg)
    words_module = (
        WordEmbedding(vocabulary, max_len=vcfg.max_tokens) if cfg.language == "learned" else None
    )
    return model, words_module


def warm_start(
    modules: dict[str, nn.Module], source: Path, kind: str = "vla", reshaped: bool = False
) -> None:
    """Each of ``modules``' tensors from the ``kind`` checkpoint at ``source``
    (``VLATrainConfig.init``, ``PhysiFlowTrainConfig.init``) where it has them; a one-line
    error for another kind of checkpoint or a tensor of another shape (another architecture,
    or another vocabulary of learned words). With ``reshaped``, a tensor of another shape
    takes the checkpoint's values where the two shapes overlap and keeps its initial values
    elsewhere, and each is named (``VLATrainConfig.init_reshaped``)."""
    from physiflow.utils.loaders import resolve_checkpoint

    c = ckpt.load_checkpoint(resolve_checkpoint(source))
    if c.meta.get("kind") != kind:
        label = "VLA" if kind == "vla" else kind
        raise UserError(
            f"--init {source}: expected a {label} checkpoint, got {c.meta.get('kind')!r}"
        )
    fresh = 0
    for name, module in modules.items():
        n = len(name) + 1
        state = {k[n:]: v for k, v in c.model.items() if k.startswith(name + ".")}
        own = module.state_dict()
        if reshaped:
            other = sorted(k for k, v in state.items() if k in own and v.shape != own[k].shape)
            for k in other:
                # The block the two shapes share is kept (an action layer keeps its arm
                # columns), the rest keeps its initial value.
                old, value = state[k], own[k].clone()
                if old.ndim == value.ndim:
                    shared = zip(old.shape, value.shape, strict=True)
                    block = tuple(slice(0, min(p, q)) for p, q in shared)
                    value[block] = old[block]
                state[k] = value
                print(
                    f"--init-reshaped: {name}.{k} {tuple(old.shape)} -> {tuple(value.shape)}: "
                    "the shared block kept, the rest at its initial value",
                    flush=True,
                )
        new = {k: v for k, v in own.items() if k not in state}
        ckpt.load_into(module, {**state, **new}, c.path)  # the new tensors as built
        fresh += len(new)
    print(f"started from {c.path} ({fresh} new tensors at their initial values)", flush=True)


def train_vla(cfg: VLATrainConfig) -> dict:
    resume = cfg.resume is not None
    if resume:
        cfg = resumed(cfg, VLATrainConfig.from_dict(saved_config(cfg.resume)))
    if cfg.dataset is None:
        raise UserError("train vla needs --dataset and --out (or --resume RUN)")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    seed_everything(cfg.seed)
    # Before the run directory: bad data, no run.
    data = VLAData(cfg.dataset, cfg.model.chunk, cfg.failed_demos)
    if data.failed_episodes:
        print(
            f"training on {len(data.frames)} of {len(data.ds)} frames: {data.failed_episodes} "
            f"of {data.ds.num_episodes} demonstrations did not carry out their instruction "
            "(--failed-demos keep to use them)",
            flush=True,
        )
    run = Run(
        cfg.out,
        to_plain(dataclasses.replace(cfg, resume=None)),
        resume=resume,
        device=cfg.device,
        tensorboard=False,
        keep=2,
    )
    try:
        return _fit(cfg, run, data)
    finally:
        run.close()


def _fit(cfg: VLATrainConfig, run: Run, data: VLAData) -> dict:
    ds = data.ds
    vocab = sorted({w for t in ds.tasks.values() for w in words(t)})
    model, word_emb = build(
        cfg,
        ds.features["observation.state"]["shape"][0],
        ds.features["action"]["shape"][0],
        data.images.shape[1],
        vocab,
        int(data.count.max()) if data.multistep else 0,
    )
    modules = {"model": model} | ({"words": word_emb} if word_emb is not None else {})
    if cfg.init is not None and ckpt.latest_checkpoint(run.out / "checkpoints") is None:
        warm_start(modules, cfg.init, reshaped=cfg.init_reshaped)  # (a resumed run: its own)
    # The flow expert reads only the keys and values of the backbone's last layer, so that
    # layer's output half gets no gradient; with head "both" the expert also sits out the
    # token pre-training steps.
    unused = cfg.model.head != "tokens"
    objective = _Objective(model, word_emb)
    language = word_emb if word_emb is not None else MiniLM(max_len=model.cfg.max_tokens)
    tokenizer = ActionTokenizer(torch.full((1,), -1.0), torch.full((1,), 1.0))  # unit range

    data.check_schedule(cfg.steps_schedule)
    finder = None
    split = cfg.model.split_clauses
    for flag, on in (("--clause-labels", cfg.clause_labels), ("--split-clauses", split)):
        if on and not data.multistep:
            raise UserError(
                f"{flag} needs multi-step demonstrations (physiflow hierarchy record); "
                f"{cfg.dataset} has no instruction steps"
            )
    if cfg.clause_labels or split:
        single = {data.tasks[i] for i in data.frames[data.count[data.frames] == 1]}
        finder = ClauseFinder(
            lambda t: language.tokenizer([t])["input_ids"][0], single, model.cfg.max_steps
        )

    def inputs(step: int, idx: np.ndarray, generator: torch.Generator) -> tuple:
        rng = np.random.default_rng([cfg.seed, run.rank, step])
        idx = data.admit(idx, admitted_steps(cfg.steps_schedule, step), rng)
        b = data.batch(idx, rng)
        if split:
            # The tagger learns the whole instruction's clauses; the model reads one of them.
            full = b["texts"]
            b["texts"], tags = finder.split(
                full, b["query"], b["count"] + 1, model.cfg.max_tokens, language.tokenizer.decode
            )
            b["tag_lang"], b["tag_mask"] = language(full)
            b["tags"] = tags[:, : b["tag_lang"].shape[1]]
            if cfg.refuse_over_clauses:
                b.update(other_clauses(finder, full, b, model.cfg.max_tokens, language))
        if word_emb is None:
            b["lang"], b["lang_mask"] = language(b["texts"])
        if cfg.clause_labels:
            b["clause"] = finder.masks(b["texts"], b["query"], b["count"] + 1, b["lang"].shape[1])
        b = {k: v.to(run.device) if torch.is_tensor(v) else v for k, v in b.items()}
        tokens = (
            tokenizer.encode(b["actions"].cpu()).reshape(len(idx), -1).to(run.device)
            if cfg.model.head != "flow"
            else None
        )
        return b, tokens, step >= cfg.token_pretrain_steps, generator

    def meta() -> dict:
        return {
            "kind": "vla",
            "env": "g1-reach-standing" if data.multistep else "g1-reach",
            "vla_config": dataclasses.asdict(model.cfg),
            "language": cfg.language,
            "vocabulary": word_emb.vocabulary if word_emb else None,
            "state_mean": data.state_mean.tolist(),
            "state_std": data.state_std.tolist(),
            "q01": data.q01.tolist(),
            "q99": data.q99.tolist(),
            "env_options": list(ds.env_options),
        }

    spec = Fit(modules, objective, inputs, meta, len(data.frames), f"vla {cfg.model.head}", unused)
    return fit(cfg, run, spec)
