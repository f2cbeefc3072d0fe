"""Running a trained VLA in closed loop: chunks predicted every ``replan`` steps, overlapping
chunks blended by temporal ensembling (older predictions weighted higher, as in ACT), so the
seams between chunks stay smooth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from physiflow.envs.g1.reach import TEMPLATES
from physiflow.errors import UserError
from physiflow.utils import checkpoint as ckpt
from physiflow.utils.loaders import DEFAULT_OPTIONS, ActOptions, check_actions, check_obs
from physiflow.vla.language import MINILM_DIM, MiniLM, WordEmbedding
from physiflow.vla.model import VLA, VLAConfig
from physiflow.vla.tokenizer import ActionTokenizer


def load_vla(c: ckpt.Checkpoint):
    """The VLA of checkpoint ``c`` and its language encoder."""
    model = load_vla_model(c)
    return model, load_language(c, model.cfg)


def load_vla_model(c: ckpt.Checkpoint) -> VLA:
    # Inference: subnormal floats flushed to zero. An activation that decays into the
    # subnormal range makes every elementwise op on it an order of magnitude slower (measured:
    # the feed-forward ReLU went from 26 to 378 us a call); at these sizes they carry nothing.
    torch.set_flush_denormal(True)
    # Older runs had no FiLM (or one reading the mean of the instruction), their step (if any)
    # entered the expert, and they read 16 tokens.
    cfg = VLAConfig(
        **{
            "film": False,
            "step_in": "expert",
            "max_tokens": 16,
            "film_pool": "mean",
            **c.meta["vla_config"],
        }
    )
    model = VLA(cfg)
    ckpt.load_into(model, {k[6:]: v for k, v in c.model.items() if k.startswith("model.")}, c.path)
    return model.eval()


def load_language(c: ckpt.Checkpoint, cfg: VLAConfig):
    """The instruction encoder the VLA was trained with: its learned word embedding, or the
    frozen MiniLM (loaded from its wheel, a few seconds)."""
    if c.meta["language"] == "learned":
        words = WordEmbedding(c.meta["vocabulary"][1:], max_len=cfg.max_tokens)
        ckpt.load_into(
            words, {k[6:]: v for k, v in c.model.items() if k.startswith("words.")}, c.path
        )
        return words
    if cfg.lang_dim != MINILM_DIM:
        raise UserError(
            f"{c.path}: trained on {cfg.lang_dim}-wide language features, this physiflow's "
            f"MiniLM gives {MINILM_DIM}; retrain it (physiflow train vla)"
        )
    return MiniLM(max_len=cfg.max_tokens)


class ChunkQueue:
    """Per env, the chunks still covering future steps; ``action`` blends them."""

    def __init__(self, num_envs: int, m: float = 0.1):
        self.m = m
        self.chunks: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(num_envs)]

    def clear(self, i: int) -> None:
        self.chunks[i] = []

    def add(self, i: int, t: int, chunk: np.ndarray) -> None:
        self.chunks[i] = [(s, c) for s, c in self.chunks[i] if t - s < len(c)] + [(t, chunk)]

    def action(self, i: int, t: int) -> np.ndarray:
        live = [(s, c) for s, c in self.chunks[i] if 0 <= t - s < len(c)]
        weights = np.exp(-self.m * np.arange(len(live)))  # oldest first, highest weight
        acts = np.stack([c[t - s] for s, c in live])
        return (weights[:, None] * acts).sum(0) / weights.sum()


def vla_actor(model: VLA, language, meta: dict, replan: int = 10):
    """A factory ``env -> act`` for ``evaluate`` (the VLA needs the env's camera and
    instructions, which are not part of the observation arrays)."""
    q01, q99 = np.asarray(meta["q01"]), np.asarray(meta["q99"])
    mean, std = np.asarray(meta["state_mean"]), np.asarray(meta["state_std"])
    tokens = ActionTokenizer(torch.full((1,), -1.0), torch.full((1,), 1.0))

    def factory(env):
        queue = ChunkQueue(env.num_envs)

        @torch.no_grad()
        def act(obs: dict[str, np.ndarray]) -> np.ndarray:
            t = env.elapsed
            for i in np.flatnonzero(t == 0):
                queue.clear(i)
            need = np.flatnonzero(t % replan == 0)
            if len(need):
                image = torch.from_numpy(env.camera_images(need)).permute(0, 3, 1, 2).float() / 255
                state = torch.from_numpy((obs["policy"][need] - mean) / std).float()
                lang, mask = language([env.instructions[i] for i in need])
                if model.cfg.head == "tokens":
                    chunk = tokens.decode(model.sample_tokens(image, lang, mask, state))
                else:
                    chunk = model.sample_flow(image, lang, mask, state)
                chunk = (chunk.numpy() + 1.0) / 2.0 * (q99 - q01) + q01
                for j, i in enumerate(need):
                    queue.add(i, int(t[i]), chunk[j])
            return np.stack([queue.action(i, int(t[i])) for i in range(env.num_envs)])

        return act

    return factory


def read_templates(path: Path) -> dict[str, tuple[str, ...]]:
    """The step templates of an instructions file (see ``read_instructions``)."""
    return read_instructions(path)[0]


def read_instructions(path: Path) -> tuple[dict[str, tuple[str, ...]], dict[int, tuple[str, ...]]]:
    """Instruction templates, one a line: a line with {color} and {hand} (or {hand} alone) is
    a step: one with "point" is a pointing instruction, one without {color} a raising one,
    every other a touching one. A line with {0} and {1} (and {2}) joins the
    steps of a multi-step instruction. Returns (step templates by kind, joiners by count)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise UserError(
            f"--instructions {path} is not UTF-8 text (byte {e.start}); expected one "
            "instruction template a line, UTF-8 encoded"
        ) from None
    except OSError as e:
        raise UserError(f"--instructions {path} cannot be read ({e.strerror})") from None
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise UserError(f"--instructions {path} has no templates")
    out: dict[str, list[str]] = {}
    joiners: dict[int, list[str]] = {}
    for ln in lines:
        if "{0}" in ln:
            n = 3 if "{2}" in ln else 2
            if "{1}" not in ln:
                raise UserError(f"--instructions {path}: joiner {ln!r} has {{0}} but no {{1}}")
            joiners.setdefault(n, []).append(ln)
            continue
        if "{hand}" not in ln:
            raise UserError(f"--instructions {path}: template {ln!r} has no {{hand}}")
        if "point" in ln:
            kind = "point"
        elif "{color}" not in ln:
            kind = "raise"
        else:
            kind = "touch"
        if kind == "point" and "{color}" not in ln:
            raise UserError(f"--instructions {path}: template {ln!r} has no {{color}}")
        out.setdefault(kind, []).append(ln)
    templates = {k: tuple(v) for k, v in out.items() if k in TEMPLATES}
    if not templates:
        raise UserError(f"--instructions {path} has joiners but no step templates")
    return templates, {k: tuple(v) for k, v in joiners.items()}


class VLALoaded:
    """A VLA checkpoint (kind ``vla``): it reads the env's head camera and instructions."""

    kind = "vla"
    eval_batch = 32  # episodes side by side: each renders a camera

    def __init__(self, c: ckpt.Checkpoint, device: str = "cpu"):
        self.checkpoint = c
        self.model = load_vla_model(c)
        self._language = None  # loaded on first use: checks and refusals need no MiniLM

    @property
    def language(self):
        if self._language is None:
            self._language = load_language(self.checkpoint, self.model.cfg)
        return self._language

    @property
    def env(self) -> str | None:
        return self.checkpoint.meta.get("env")

    def check_env(self, spec, env_name: str) -> None:
        if "image_shape" not in spec.extras:
            raise UserError(
                f"{self.checkpoint.path} is a VLA: it needs an env with a head camera and "
                f"language instructions (g1-reach), and {env_name} has neither"
            )
        size = self.model.cfg.image_size
        if tuple(spec.extras["image_shape"]) != (size, size, 3):
            raise UserError(
                f"VLA expects {size}x{size} head-camera images, {env_name} renders "
                f"{tuple(spec.extras['image_shape'])}"
            )
        check_obs(spec, env_name, "policy", (self.model.cfg.state_dim,), "VLA")
        check_actions(spec, env_name, self.model.cfg.action_dim, "VLA")

    def actor(self, env, options: ActOptions = DEFAULT_OPTIONS):
        return vla_actor(self.model, self.language, self.checkpoint.meta, options.replan)(env)
