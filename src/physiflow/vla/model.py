"""The VLA: ViT(image) + language(instruction) + MLP(state) -> one token sequence -> a
multimodal transformer -> actions, decoded by OpenVLA-style action tokens, a pi0.5-style
flow-matching action expert, or both (text §4.1, §4.2.1).

Attention layout. The prefix (image patches, instruction tokens, the state token) attends
bidirectionally to itself and never to actions, so its per-layer keys and values are computed
once per observation and cached. Action tokens (discrete, in the token head) attend to the
whole prefix and causally to each other, through the backbone's own layers. The flow expert
has its own layers of the same depth; at layer l its action tokens attend to the prefix's
layer-l keys/values and bidirectionally to each other. With ``insulate`` and the ``both``
head the expert's gradient does not flow into the prefix (knowledge insulation, pi0.5: the
token loss trains the backbone); with the flow head alone it must, and does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import torch
import tyro
from torch import Tensor, nn
from torch.nn import functional as F

from physiflow.errors import UserError
from physiflow.vla.blocks import Block, attention_pool, clause_weights, masked_mean, sinusoidal
from physiflow.vla.flow import euler, guided_euler, interpolate, sample_tau, velocity_target

IMAGE, LANGUAGE, STATE, ACTION = range(4)


@dataclass(frozen=True)
class VLAConfig:
    """The VLA's architecture. The four fields fixed by the data (state and action widths,
    image size, language feature width) are filled in by the trainer, not set by flags."""

    state_dim: Annotated[int, tyro.conf.Suppress] = 0
    action_dim: Annotated[int, tyro.conf.Suppress] = 0
    chunk: int = 50
    """H: actions per chunk."""
    image_size: Annotated[int, tyro.conf.Suppress] = 64
    patch: int = 8
    width: int = 96
    heads: int = 4
    depth: int = 3
    """Backbone layers; the flow expert has as many. Width 96 and 3 layers keep a 50-step
    chunk under 15 ms on a 2-core laptop CPU (10.8-13.0 ms measured over two sessions;
    13-18 ms at width 128)."""
    vit_depth: int = 2
    max_tokens: int = 48
    """Instruction tokens the model reads (MiniLM's [CLS] and [SEP] included); the rest are
    cut. A two-touch two-step instruction is 22 tokens, a three-step one up to 32. Runs
    before this field read 16, which cut the second clause off most two-step instructions."""
    lang_dim: Annotated[int, tyro.conf.Suppress] = 768
    """Width of the language features fed in (MiniLM: layer-0 and layer-6 token features,
    384 each)."""
    head: Literal["flow", "tokens", "both"] = "flow"
    """``flow`` (pi0.5 action expert), ``tokens`` (OpenVLA) or ``both``."""
    bins: int = 256
    flow_steps: int = 10
    alpha: float = 10.0
    """L = CE + alpha * L_flow."""
    insulate: bool = True
    """Stop the flow expert's gradient at the prefix (knowledge insulation; head ``both``
    only: with the flow head alone the expert is what trains the backbone)."""
    state_in: Literal["prefix", "expert"] = "prefix"
    """Where the proprioceptive state enters: a prefix token (one model run as one system), or
    a token of the flow expert's own (Psi_0's split: System 2 computes the prefix from image
    and instruction at its slow rate, System 1 runs the expert on it with the state of *now*).
    ``expert`` needs the flow head."""
    max_steps: int = 0
    """Multi-step instructions: > 0 adds the step being carried out as an input of the expert
    and three heads on the prefix: ``done`` (is that step complete, from image, state and
    instruction), ``refuse`` (can the instruction be carried out at all) and ``count`` (how
    many steps it has). 0: none of them."""
    step_in: Literal["prefix", "expert"] = "prefix"
    """Multi-step: where the step being carried out enters. ``prefix``: a token of System 2's
    prefix, so the backbone's fusion of image and words is computed for that step (the
    conditioning System 1 reads is the current step's); ``expert``: an embedding added to the
    expert's state token (measured: it moved a chunk by 0.1 rad where the flow noise moved it
    by 0.3-0.6, and the arm went back home from near the ball as it does after a step)."""
    aux_coef: float = 1.0
    """Weight of the done and refuse heads' cross-entropies in the loss."""
    film: bool = True
    """Condition the ViT's patch tokens on the instruction (FiLM, as RT-1 conditions its image
    encoder): the mean language feature scales and shifts every patch embedding, so "is this
    patch the named ball?" is a per-token question from the first layer on, instead of a
    binding the fusion layers must learn across tokens. Starts as the identity."""
    film_pool: Literal["mean", "step"] = "step"
    """What FiLM reads of the instruction. ``mean``: the mean of its token features. ``step``
    (multi-step models with the step in the prefix): an attention pooling of them whose query
    is the step being carried out, so that the image is read for the clause of that step.
    Measured on 20 two-step scenes of the model trained with ``mean``: the first step was done
    in 9 of them, and in all 20 when its clause alone was the instruction. The query starts at
    zero: uniform attention, the mean."""
    clause_tokens: int = 0
    """Multi-step models with ``film_pool="step"``: > 0 puts the instruction into the prefix
    as this many attention poolings of its token features, queried by the step being carried
    out, instead of all its tokens; the count head reads the whole instruction beside it. The
    prefix (what System 1 and the done and refuse heads read) then holds the step's clause
    and nothing of the others. Measured with all tokens in the prefix: a colour x hand pair
    never seen together was done in 19 of 20 single-step scenes and in 0.37 of two-step
    ones, where the other clause names the colour's usual hand; with four poolings, 0.46,
    and every other suite as good or better. Each pooling's query starts at FiLM's, and they
    part in training (they sit at different positions)."""

    split_clauses: bool = False
    """Multi-step models: System 2 splits the instruction into its steps' clauses with a
    learned token tagger (which step each token belongs to, or none; trained on the
    dataset's multi-step instructions, whose clauses are located by matching its single-step
    ones) and the model reads the active step's clause alone, embedded on its own by the
    language model, as a single-step instruction is; the number of clauses is the number of
    steps. The language model's token features are contextual: a clause's tokens embedded
    inside the whole instruction carry the other clause's words, which no pooling of them
    can remove (measured with the clause poolings' attention trained to 1.00 inside the
    clause: held-out compositions 0.31)."""

    done_pool: Literal["mean", "attend"] = "mean"
    """What the done head reads of the prefix: its ``mean``, or an attention pooling of it
    (``attend``) whose query is computed from the state and the step, so that the head can
    look where the named palm is in the image (the state holds both palms in the head
    camera's frame) rather than at the whole scene at once."""

    done_state_skip: tuple[int, int] = (0, 0)
    """State dimensions [start, end) the done head does not read (zeroed, the state's mean).
    ``--done-state-skip 14 28``: the arm velocities of g1-reach's state (14 joint offsets,
    their 14 velocities, both palms). Whether a step is done is a matter of where the palm
    is, not of how it moves; in the demonstrations an arm stops only at its goal, so a
    stopped arm is an answer that holds there and nowhere else."""

    def __post_init__(self) -> None:
        if self.head not in ("flow", "tokens", "both"):
            raise UserError(f"--head must be flow, tokens or both, got {self.head!r}")
        if self.image_size % self.patch:
            raise UserError(
                f"image size {self.image_size} must be a multiple of --patch {self.patch}"
            )
        for name in (
            "chunk",
            "patch",
            "width",
            "heads",
            "depth",
            "vit_depth",
            "bins",
            "max_tokens",
        ):
            if getattr(self, name) < 1:
                raise UserError(
                    f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}"
                )
        if self.width % self.heads:
            raise UserError(f"--width {self.width} must be a multiple of --heads {self.heads}")
        if self.state_in not in ("prefix", "expert"):
            raise UserError(f"--state-in must be prefix or expert, got {self.state_in!r}")
        if self.state_in == "expert" and self.head != "flow":
            raise UserError("--state-in expert needs --head flow (the expert reads the state)")
        if self.max_steps < 0:
            raise UserError(f"--max-steps must be >= 0, got {self.max_steps}")
        if self.clause_tokens < 0:
            raise UserError(f"--clause-tokens must be >= 0, got {self.clause_tokens}")
        if self.clause_tokens and not (self.film and self.film_pool == "step"):
            raise UserError("--clause-tokens needs FiLM queried by the step (--film-pool step)")
        start, end = self.done_state_skip
        if not (0 <= start <= end and (self.state_dim == 0 or end <= self.state_dim)):
            raise UserError(
                f"--done-state-skip must be two indices 0 <= start <= end <= the state's "
                f"{self.state_dim} dimensions, got {self.done_state_skip}"
            )
        if self.done_pool not in ("mean", "attend"):
            raise UserError(f"--done-pool must be mean or attend, got {self.done_pool!r}")
        if self.split_clauses and self.step_in != "prefix":
            raise UserError("--split-clauses needs the step in the prefix (--step-in prefix)")

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch) ** 2


class VLA(nn.Module):
    def __init__(self, cfg: VLAConfig):
        super().__init__()
        if cfg.state_dim < 1 or cfg.action_dim < 1:
            raise ValueError(f"VLAConfig needs state_dim and action_dim >= 1, got {cfg}")
        self.cfg = c = cfg
        w = c.width
        self.patch_embed = nn.Conv2d(3, w, c.patch, stride=c.patch)  # ViT patchify + project
        self.vit = nn.ModuleList(Block(w, c.heads) for _ in range(c.vit_depth))
        self.lang_proj = nn.Linear(c.lang_dim, w)
        if c.film:
            self.film = nn.Linear(c.lang_dim, 2 * w)
            nn.init.zeros_(self.film.weight)
            nn.init.zeros_(self.film.bias)
            if c.film_pool == "step" and self._step_in_prefix:
                self.film_key = nn.Linear(c.lang_dim, w, bias=False)
                self.film_query = nn.Embedding(c.max_steps, w)
                nn.init.zeros_(self.film_query.weight)
                if c.clause_tokens:
                    # Offsets from FiLM's query: each pooling starts as the clause FiLM reads.
                    self.clause_query = nn.Parameter(torch.zeros(c.max_steps, c.clause_tokens, w))
                    self.count_lang = nn.Sequential(
                        nn.Linear(c.lang_dim, w), nn.GELU(), nn.Linear(w, c.max_steps)
                    )
        self.state_mlp = nn.Sequential(nn.Linear(c.state_dim, w), nn.ReLU(), nn.Linear(w, w))
        self.modality = nn.Embedding(4, w)
        self.backbone = nn.ModuleList(Block(w, c.heads) for _ in range(c.depth))
        if c.head in ("tokens", "both"):
            self.token_embed = nn.Embedding(c.bins + 1, w)  # + BOS
            self.dim_embed = nn.Embedding(c.action_dim, w)
            self.token_out = nn.Linear(w, c.bins)
        if c.head in ("flow", "both"):
            self.expert = nn.ModuleList(Block(w, c.heads) for _ in range(c.depth))
            self.action_in = nn.Linear(c.action_dim, w)
            self.time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
            self.action_out = nn.Linear(w, c.action_dim)
        if c.max_steps:
            self.step_embed = nn.Embedding(c.max_steps, w)
            self.done_head = nn.Sequential(nn.Linear(3 * w, w), nn.GELU(), nn.Linear(w, 1))
            self.refuse_head = nn.Sequential(nn.Linear(w, w), nn.GELU(), nn.Linear(w, 1))
            self.count_head = nn.Linear(w, c.max_steps)
            if c.done_pool == "attend":
                self.done_query = nn.Sequential(nn.Linear(2 * w, w), nn.GELU(), nn.Linear(w, w))
                self.done_key = nn.Linear(w, w, bias=False)
                nn.init.zeros_(self.done_query[2].weight)  # starts as the mean
                nn.init.zeros_(self.done_query[2].bias)
            if c.split_clauses:
                # Which step each instruction token belongs to (max_steps: none of them).
                self.tag_in = nn.Linear(c.lang_dim, w)
                self.tag_block = Block(w, c.heads)
                self.tag_out = nn.Linear(w, c.max_steps + 1)

    # -- prefix ---------------------------------------------------------------------------
    def encode_prefix(self, image: Tensor, lang: Tensor, lang_mask: Tensor, state: Tensor):
        """image [B, 3, S, S] in [0, 1]; lang [B, L, lang_dim] with lang_mask [B, L] (True =
        real token); state [B, state_dim] (unused with ``state_in="expert"``). Returns the
        per-layer prefix (K, V) and the prefix key mask [B, P]."""
        kvs, keep, _ = self.encode(image, lang, lang_mask, state)
        return kvs, keep

    def encode(
        self,
        image: Tensor,
        lang: Tensor,
        lang_mask: Tensor,
        state: Tensor | None,
        step: Tensor | None = None,
    ):
        """``encode_prefix``, and the prefix's last hidden states [B, P, W] (what the done and
        refuse heads read). ``step`` [B]: the step being carried out (``step_in="prefix"``)."""
        b = image.shape[0]
        in_prefix = self.cfg.state_in == "prefix"
        step_token = self._step_in_prefix
        if step_token and step is None:
            raise ValueError("this VLA's prefix is computed for a step: pass step")
        x = self.patch_embed(image * 2.0 - 1.0).flatten(2).transpose(1, 2)  # [B, N, W]
        x = x + sinusoidal(torch.arange(x.shape[1], device=x.device), self.cfg.width)
        if self.cfg.film:
            pooled = self._film_input(lang, lang_mask, step)
            gamma, beta = self.film(pooled)[:, None].chunk(2, dim=-1)
            x = x * (1.0 + gamma) + beta
        for blk in self.vit:
            x, _ = blk(x)
        words, lang_keep = self._language_tokens(lang, lang_mask, step)
        parts = [x + self.modality.weight[IMAGE], words + self.modality.weight[LANGUAGE]]
        if in_prefix:
            parts.append(self.state_mlp(state)[:, None] + self.modality.weight[STATE])
        if step_token:
            parts.append(self.step_embed(step)[:, None] + self.modality.weight[LANGUAGE])
        tokens = torch.cat(parts, dim=1)
        pos = torch.arange(tokens.shape[1], device=tokens.device)
        h = tokens + sinusoidal(pos, self.cfg.width)
        keep = torch.cat(
            [
                torch.ones(b, x.shape[1], dtype=torch.bool, device=x.device),
                lang_keep,
                torch.ones(b, int(in_prefix) + int(step_token), dtype=torch.bool, device=x.device),
            ],
            dim=1,
        )
        # Every prefix token sees every real prefix token (no mask at all when none is padding).
        mask = None if bool(keep.all()) else keep[:, None, None, :]
        kvs = []
        for blk in self.backbone:
            h, kv = blk(h, mask)
            kvs.append(kv)
        return kvs, keep, h

    def _language_tokens(self, lang: Tensor, lang_mask: Tensor, step: Tensor | None):
        """The instruction's prefix tokens [B, T, W] and their mask [B, T]: every token, or
        the step's clause poolings (``clause_tokens``)."""
        if not hasattr(self, "clause_query"):
            return self.lang_proj(lang), lang_mask.bool()
        keys = self.film_key(lang)
        queries = self.film_query(step)[:, None] + self.clause_query[step]  # [B, n, W]
        pooled = torch.stack(
            [attention_pool(lang, lang_mask, keys, queries[:, j]) for j in range(queries.shape[1])],
            1,
        )
        keep = torch.ones(pooled.shape[:2], dtype=torch.bool, device=lang.device)
        return self.lang_proj(pooled), keep

    def clause_loss(self, lang: Tensor, lang_mask: Tensor, step: Tensor, clause: Tensor):
        """-log of the attention mass that FiLM's pooling and each clause pooling for ``step``
        [B] put on the step's clause (``clause`` [B, L], 1 on its tokens; rows of zeros, whose
        clause is not known, are left out), averaged over poolings and rows."""
        keys = self.film_key(lang)
        queries = [self.film_query(step)]
        if hasattr(self, "clause_query"):
            queries += [queries[0] + q for q in self.clause_query[step].unbind(1)]
        labelled = clause.sum(1) > 0
        if not bool(labelled.any()):
            return torch.zeros((), device=lang.device)
        inside = torch.stack(
            [(clause_weights(lang_mask, keys, q) * clause).sum(1) for q in queries], 1
        )
        return -torch.log(inside[labelled].clamp(min=1e-6)).mean()

    def _film_input(self, lang: Tensor, lang_mask: Tensor, step: Tensor | None) -> Tensor:
        """[B, lang_dim]: the instruction as FiLM reads it (``film_pool``)."""
        if not hasattr(self, "film_query"):
            return masked_mean(lang, lang_mask)
        return attention_pool(lang, lang_mask, self.film_key(lang), self.film_query(step))

    # -- System 2's heads (multi-step instructions) ----------------------------------------
    @staticmethod
    def _pool(h: Tensor, keep: Tensor) -> Tensor:
        return masked_mean(h, keep)

    def heads(
        self,
        h: Tensor,
        keep: Tensor,
        state: Tensor,
        step: Tensor,
        lang: Tensor | None = None,
        lang_mask: Tensor | None = None,
    ):
        """Logits [B] of "step ``step`` [B] is done" (from the prefix, the state and the step),
        of "the instruction cannot be carried out", and [B, max_steps] of how many steps the
        instruction has (from the prefix, and with ``clause_tokens`` from the whole
        instruction ``lang`` [B, L, lang_dim] too: the prefix holds one clause)."""
        pooled = self._pool(h, keep)
        start, end = self.cfg.done_state_skip
        if end > start:
            state = state.clone()
            state[:, start:end] = 0.0
        own = torch.cat([self.state_mlp(state), self.step_embed(step)], -1)
        seen = pooled
        if hasattr(self, "done_query"):
            seen = attention_pool(h, keep, self.done_key(h), self.done_query(own))
        done = self.done_head(torch.cat([seen, own], -1))
        count = self.count_head(pooled)
        if lang is not None and hasattr(self, "count_lang"):
            count = count + self.count_lang(masked_mean(lang, lang_mask))
        return done[:, 0], self.refuse_head(pooled)[:, 0], count

    def _refuse_over_clauses(self, batch: dict[str, Tensor], refuse: Tensor) -> Tensor:
        """The refuse logits [B] with each row that has other clauses (``others_row``) raised
        to the largest of its clauses' logits, each clause's prefix computed for its own step
        (``others_step``) from the row's image."""
        rows = batch["others_row"]
        _, keep, h = self.encode(
            batch["image"][rows],
            batch["others_lang"],
            batch["others_mask"],
            batch["state"][rows],
            batch["others_step"],
        )
        others = self.refuse_head(self._pool(h, keep))[:, 0]
        return refuse.scatter_reduce(0, rows, others, reduce="amax", include_self=True)

    def tag_logits(self, lang: Tensor, lang_mask: Tensor) -> Tensor:
        """[B, L, max_steps + 1]: for each token of the whole instruction, the step whose
        clause it belongs to, or none (the last class: [CLS], [SEP], joiners)."""
        x = self.tag_in(lang)
        x = x + sinusoidal(torch.arange(x.shape[1], device=x.device), self.cfg.width)
        keep = lang_mask.bool()
        x, _ = self.tag_block(x, None if bool(keep.all()) else keep[:, None, None, :])
        return self.tag_out(x)

    def clause_positions(self, lang: Tensor, lang_mask: Tensor) -> list[list[int]]:
        """One instruction's (``lang`` [1, L, lang_dim]) clauses, as the token positions the
        tagger gives each step, in order; steps after the first with no token are dropped
        (an instruction has as many steps as clauses)."""
        labels = self.tag_logits(lang, lang_mask)[0].argmax(-1)
        labels = labels.masked_fill(~lang_mask[0].bool(), self.cfg.max_steps).tolist()
        out = []
        for k in range(self.cfg.max_steps):
            pos = [i for i, lab in enumerate(labels) if lab == k]
            if not pos:
                break
            out.append(pos)
        return out

    @property
    def _step_in_prefix(self) -> bool:
        return bool(self.cfg.max_steps) and self.cfg.step_in == "prefix"

    def _suffix(self, state: Tensor | None, step: Tensor | None) -> Tensor | None:
        """The expert's conditioning token [B, 1, W] (the state of now, and the step being
        carried out), or None when the expert has none."""
        if self.cfg.state_in != "expert":
            return None
        tok = self.state_mlp(state) + self.modality.weight[STATE]
        if self.cfg.max_steps and not self._step_in_prefix:
            tok = tok + self.step_embed(step)
        return tok[:, None]

    @staticmethod
    def _mask(keep: Tensor, n: int, causal: bool) -> Tensor:
        """[B, 1, n, P + n]: queries see the real prefix, and their own tokens (causally or all)."""
        b = keep.shape[0]
        own = torch.ones(n, n, dtype=torch.bool, device=keep.device)
        if causal:
            own = torch.tril(own)
        return torch.cat([keep[:, None, :].expand(b, n, -1), own.expand(b, n, n)], -1)[:, None]

    # -- flow expert ----------------------------------------------------------------------
    def velocity(
        self,
        kvs,
        keep: Tensor | None,
        x_tau: Tensor,
        tau: Tensor,
        mask: Tensor | None = None,
        cache: dict | None = None,
        cond: Tensor | None = None,
    ) -> Tensor:
        """v(a^tau, tau | prefix): [B, H, D] -> [B, H, D]. ``mask`` may be passed in when it
        is the same for many calls (the 10 Euler steps); None builds it from ``keep``.
        ``cache`` (inference, from ``expert_cache``) holds what those calls share: the action
        positions' embedding and per layer a key/value buffer with the prefix filled in.
        ``cond`` [B, 1, W] (``_suffix``): the expert's own state / step token, ahead of the
        actions and attended to by them."""
        w = self.cfg.width
        if cache is not None:
            # time_mlp(cat[action_in(x), emb(tau)]): its first layer split in two, the action
            # half folded into action_in (one small matmul), the tau half a per-step bias.
            first = self.time_mlp[0]
            bias = F.linear(sinusoidal(tau * 1000.0, w), first.weight[:, w:], cache["in_bias"])
            h = F.linear(x_tau, cache["in_weight"]) + bias[:, None]
            h = self.time_mlp[2](self.time_mlp[1](h)) + cache["positions"]
        else:
            a = self.action_in(x_tau)
            t = sinusoidal(tau * 1000.0, w)[:, None].expand_as(a)
            h = self.time_mlp(torch.cat([a, t], -1))
        h = h + self.modality.weight[ACTION]
        if cache is None:
            h = h + sinusoidal(torch.arange(h.shape[1], device=h.device), w)
        if cond is not None:
            h = torch.cat([cond, h], 1)
        if mask is None and keep is not None:  # keep None: every prefix key is real
            mask = self._mask(keep, h.shape[1], causal=False)
        # Knowledge insulation needs the token loss to train the backbone: with the flow head
        # alone, the expert's gradient is the only thing that trains the prefix.
        insulate = self.cfg.insulate and self.cfg.head == "both"
        for layer, (blk, (k, v)) in enumerate(zip(self.expert, kvs, strict=True)):
            if insulate:
                k, v = k.detach(), v.detach()
            buffer = None if cache is None else cache["kv"][layer]
            h, _ = blk(h, mask, (k, v), buffer)
        if cond is not None:
            h = h[:, 1:]
        return self.action_out(h)

    def expert_cache(self, kvs, chunk: int) -> dict:
        """What every Euler step of one chunk shares (see ``velocity``): computed once."""
        w = self.cfg.width
        positions = sinusoidal(torch.arange(chunk, device=kvs[0][0].device), w)
        first = self.time_mlp[0]
        in_weight = first.weight[:, :w] @ self.action_in.weight  # [W, D]
        in_bias = first.weight[:, :w] @ self.action_in.bias + first.bias
        chunk += int(self.cfg.state_in == "expert")  # the expert's own conditioning token
        buffers = []
        for k, v in kvs:
            b, heads, p, dh = k.shape
            kb, vb = k.new_empty(b, heads, p + chunk, dh), v.new_empty(b, heads, p + chunk, dh)
            kb[:, :, :p], vb[:, :, :p] = k, v
            buffers.append((kb, vb))
        return {"positions": positions, "kv": buffers, "in_weight": in_weight, "in_bias": in_bias}

    def flow_loss(
        self, kvs, keep, actions: Tensor, generator=None, cond=None, weight=None
    ) -> Tensor:
        """The flow-matching loss; ``weight`` [B]: per sample (0 drops one)."""
        noise = torch.randn(actions.shape, generator=generator).to(actions)
        tau = sample_tau(actions.shape[0], generator=generator).to(actions)
        x_tau = interpolate(actions, noise, tau)
        v = (
            self.velocity(kvs, keep, x_tau, tau)
            if cond is None
            else self.velocity(kvs, keep, x_tau, tau, cond=cond)
        )
        if weight is None:
            return F.mse_loss(v, velocity_target(actions, noise))
        per = ((v - velocity_target(actions, noise)) ** 2).mean((1, 2))
        return (per * weight).sum() / weight.sum().clamp(min=1.0)

    @torch.no_grad()
    def sample_flow(self, image, lang, lang_mask, state, generator=None, step=None) -> Tensor:
        """An action chunk [B, H, D] (normalised units): the prefix once, then 10 Euler steps."""
        kvs, keep = self.encode_prefix(image, lang, lang_mask, state)
        return self.sample_expert(kvs, keep, state, generator, step)

    @torch.no_grad()
    def sample_expert(self, kvs, keep, state, generator=None, step=None, noise=None) -> Tensor:
        """The flow expert alone on a computed prefix (System 1 of Psi_0): 10 Euler steps."""
        noise, cond, mask = self._expert_inputs(keep, state, step, generator, noise)
        cache = self.expert_cache(kvs, self.cfg.chunk)
        return euler(
            # keep None with mask None: every prefix key is real, no mask at all (fast path)
            lambda x, t: self.velocity(
                kvs, None if mask is None else keep, x, t, mask, cache, cond
            ),
            noise,
            self.cfg.flow_steps,
        )

    def sample_guided(
        self,
        kvs,
        keep,
        state,
        target: Tensor,
        weights: Tensor,
        step=None,
        generator=None,
        beta: float = 5.0,
    ) -> Tensor:
        """Real-time chunking's inpainting of a chunk (``flow.guided_euler``) on a computed
        prefix: the rows ``weights`` > 0 pulled towards ``target``."""
        noise, cond, mask = self._expert_inputs(keep, state, step, generator)
        kvs = [(k.detach(), v.detach()) for k, v in kvs]
        cond = None if cond is None else cond.detach()
        return guided_euler(
            lambda x, t: self.velocity(kvs, None if mask is None else keep, x, t, mask, None, cond),
            noise,
            target,
            weights,
            self.cfg.flow_steps,
            beta,
        )

    def _expert_inputs(self, keep, state, step, generator, noise=None):
        """What every sampler of the expert starts from: the noise chunk, the expert's own
        state / step token, and the attention mask (None when every key is real: the fast
        path)."""
        if noise is None:
            noise = torch.randn(
                state.shape[0], self.cfg.chunk, self.cfg.action_dim, generator=generator
            ).to(state)
        cond = self._suffix(state, self._steps(step, state.shape[0]))
        n = self.cfg.chunk + (0 if cond is None else 1)
        mask = None if bool(keep.all()) else self._mask(keep, n, causal=False)
        return noise, cond, mask

    def _steps(self, step, b: int) -> Tensor | None:
        if not self.cfg.max_steps:
            return None
        if step is None:
            return torch.zeros(b, dtype=torch.long)
        return torch.as_tensor(step, dtype=torch.long).reshape(-1).expand(b)

    # -- action tokens --------------------------------------------------------------------
    def _token_inputs(self, tokens_in: Tensor, start: int = 0) -> Tensor:
        d = self.cfg.action_dim
        n = tokens_in.shape[1]
        idx = torch.arange(start, start + n, device=tokens_in.device)
        h = self.token_embed(tokens_in) + self.dim_embed(idx % d) + self.modality.weight[ACTION]
        return h + sinusoidal(idx, self.cfg.width)

    def token_logits(self, kvs, keep, tokens: Tensor) -> Tensor:
        """Teacher forcing: tokens [B, n] -> logits [B, n, bins] for each position."""
        bos = torch.full_like(tokens[:, :1], self.cfg.bins)
        h = self._token_inputs(torch.cat([bos, tokens[:, :-1]], 1))
        mask = self._mask(keep, h.shape[1], causal=True)
        for blk, kv in zip(self.backbone, kvs, strict=True):
            h, _ = blk(h, mask, kv)
        return self.token_out(h)

    @torch.no_grad()
    def sample_tokens(self, image, lang, lang_mask, state) -> Tensor:
        """Greedy autoregressive decoding of H * D tokens with a key/value cache."""
        kvs, keep = self.encode_prefix(image, lang, lang_mask, state)
        b, n = state.shape[0], self.cfg.chunk * self.cfg.action_dim
        cache = [(k, v) for k, v in kvs]
        key_keep = keep
        token = torch.full((b, 1), self.cfg.bins, dtype=torch.long, device=state.device)
        out = []
        for i in range(n):
            h = self._token_inputs(token, start=i)
            mask = torch.cat([key_keep, torch.ones(b, 1, dtype=torch.bool, device=h.device)], 1)
            for layer, blk in enumerate(self.backbone):
                h, (k, v) = blk(h, mask[:, None, None, :], cache[layer])
                cache[layer] = (
                    torch.cat([cache[layer][0], k], 2),
                    torch.cat([cache[layer][1], v], 2),
                )
            key_keep = mask
            token = self.token_out(h).argmax(-1)
            out.append(token)
        return torch.cat(out, 1).view(b, self.cfg.chunk, self.cfg.action_dim)

    # -- training -------------------------------------------------------------------------
    def loss(
        self,
        batch: dict[str, Tensor],
        tokens: Tensor | None = None,
        use_flow: bool = True,
        generator=None,
    ) -> dict[str, Tensor]:
        """L = CE(tokens) + alpha * L_flow. ``batch`` holds image, lang, lang_mask, state and
        actions [B, H, D] (normalised); ``tokens`` [B, H * D] are the discretised actions."""
        step = batch.get("step")
        # With the step in the prefix, the prefix is computed for the step the done head is
        # asked about; the actions belong to the expert's step, so a sample asking about the
        # previous step trains no flow.
        prefix_step = batch["query"] if self._step_in_prefix else None
        kvs, keep, h = self.encode(
            batch["image"], batch["lang"], batch["lang_mask"], batch["state"], prefix_step
        )
        out: dict[str, Tensor] = {}
        weight = None
        if self.cfg.max_steps:
            # System 1 never acts on an instruction System 2 refuses: no flow for those.
            weight = 1.0 - batch["refuse"]
            if prefix_step is not None:
                weight = weight * (prefix_step == step).to(weight.dtype)
        total = torch.zeros((), device=batch["state"].device)
        if self.cfg.head in ("tokens", "both"):
            logits = self.token_logits(kvs, keep, tokens)
            out["ce"] = F.cross_entropy(logits.reshape(-1, self.cfg.bins), tokens.reshape(-1))
            total = total + out["ce"]
        if self.cfg.head in ("flow", "both") and use_flow:
            cond = self._suffix(batch["state"], step)
            out["flow"] = self.flow_loss(kvs, keep, batch["actions"], generator, cond, weight)
            total = total + self.cfg.alpha * out["flow"]
        if self.cfg.max_steps:
            done, refuse, count = self.heads(
                h, keep, batch["state"], batch["query"], batch["lang"], batch["lang_mask"]
            )
            out["done"] = F.binary_cross_entropy_with_logits(done, batch["done"])
            if "others_row" in batch:
                refuse = self._refuse_over_clauses(batch, refuse)
            out["refuse"] = F.binary_cross_entropy_with_logits(refuse, batch["refuse"])
            total = total + self.cfg.aux_coef * (out["done"] + out["refuse"])
            if hasattr(self, "tag_out"):
                # The clauses are counted by the tagger; the prefix holds one clause.
                tags = batch["tags"]
                if bool((tags >= 0).any()):
                    logits = self.tag_logits(batch["tag_lang"], batch["tag_mask"])
                    out["tags"] = F.cross_entropy(
                        logits.flatten(0, 1), tags.flatten(), ignore_index=-100
                    )
                    total = total + self.cfg.aux_coef * out["tags"]
            else:
                out["count"] = F.cross_entropy(count, batch["count"])
                total = total + self.cfg.aux_coef * out["count"]
            if "clause" in batch and hasattr(self, "film_query"):
                out["clause"] = self.clause_loss(
                    batch["lang"], batch["lang_mask"], batch["query"], batch["clause"]
                )
                total = total + self.cfg.aux_coef * out["clause"]
        out["loss"] = total
        return out
