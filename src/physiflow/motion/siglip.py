"""SigLIP: image-text pre-training with a pairwise sigmoid loss (Zhai et al. 2023,
https://arxiv.org/abs/2303.15343), for the image encoder of PhysiFlow's System 2.

Every (image i, text j) pair of a batch is its own binary question, "do these match?":

    L = -1/|B| sum_i sum_j log sigmoid(z_ij (t <x_i, y_j> + b)),   z_ij = 1 if i = j else -1

with x, y the L2-normalised image and text embeddings, t = exp(t') a learned temperature
(t' = log 10 at the start) and b a learned bias (-10 at the start, so that the many negative
pairs do not swamp the first steps). Unlike CLIP's softmax there is no normalisation over
the batch. No pretrained weights can be downloaded here: the towers are trained from scratch
on the recorded scenes and their instructions, the text tower on frozen MiniLM features.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from physiflow.vla.blocks import Block, masked_mean, sinusoidal


def siglip_loss(image_emb: Tensor, text_emb: Tensor, log_t: Tensor, bias: Tensor) -> Tensor:
    """The pairwise sigmoid loss of [B, E] embeddings (normalised here), summed over the
    B x B pairs and divided by B, as the paper writes it. Rows of a batch that share a text
    are positives of each other: pass ``text_emb`` rows for unique texts only, or see
    ``siglip_loss_labels``."""
    b = image_emb.shape[0]
    labels = 2.0 * torch.eye(b, device=image_emb.device) - 1.0
    return siglip_loss_labels(image_emb, text_emb, log_t, bias, labels)


def siglip_loss_labels(
    image_emb: Tensor, text_emb: Tensor, log_t: Tensor, bias: Tensor, labels: Tensor
) -> Tensor:
    """``siglip_loss`` with explicit z_ij in {-1, 1} [B_img, B_txt]: several images of a
    batch may show a scene that one instruction describes."""
    x = F.normalize(image_emb, dim=-1)
    y = F.normalize(text_emb, dim=-1)
    logits = log_t.exp() * x @ y.T + bias
    return -F.logsigmoid(labels * logits).sum() / image_emb.shape[0]


class ViT(nn.Module):
    """Patchify, project, add sinusoidal positions, ``depth`` transformer blocks; mean-pool
    the patch tokens into one vector. The same pieces as the VLA's image encoder."""

    def __init__(self, image_size: int, patch: int, width: int, heads: int, depth: int):
        super().__init__()
        if image_size % patch:
            raise ValueError(f"image size {image_size} must be a multiple of patch {patch}")
        self.patch_embed = nn.Conv2d(3, width, patch, stride=patch)
        self.blocks = nn.ModuleList(Block(width, heads) for _ in range(depth))
        self.width = width

    def tokens(self, image: Tensor, film: tuple[Tensor, Tensor] | None = None) -> Tensor:
        """image [B, 3, S, S] in [0, 1] -> patch tokens [B, N, W]; ``film`` (gamma, beta)
        [B, W] scales and shifts every patch embedding before the blocks, x (1 + gamma) + beta
        (FiLM, as the VLA conditions its ViT on the instruction)."""
        x = self.patch_embed(image * 2.0 - 1.0).flatten(2).transpose(1, 2)
        x = x + sinusoidal(torch.arange(x.shape[1], device=x.device), self.width)
        if film is not None:
            x = x * (1.0 + film[0][:, None]) + film[1][:, None]
        for blk in self.blocks:
            x, _ = blk(x)
        return x

    def forward(self, image: Tensor) -> Tensor:
        return self.tokens(image).mean(1)


class SigLIP(nn.Module):
    """The two towers: the ViT with a linear head, and a text head on frozen token features
    (mean over real tokens, then two linear layers); embeddings of width ``embed``."""

    def __init__(self, vit: ViT, text_dim: int, embed: int = 64):
        super().__init__()
        self.vit = vit
        self.image_head = nn.Linear(vit.width, embed)
        self.text_head = nn.Sequential(
            nn.Linear(text_dim, embed), nn.GELU(), nn.Linear(embed, embed)
        )
        self.log_t = nn.Parameter(torch.tensor(math.log(10.0)))
        self.bias = nn.Parameter(torch.tensor(-10.0))

    def embed_image(self, image: Tensor) -> Tensor:
        return self.image_head(self.vit(image))

    def embed_text(self, feats: Tensor, mask: Tensor) -> Tensor:
        return self.text_head(masked_mean(feats, mask))

    def loss(self, image: Tensor, feats: Tensor, mask: Tensor, labels: Tensor | None = None):
        x, y = self.embed_image(image), self.embed_text(feats, mask)
        if labels is None:
            return siglip_loss(x, y, self.log_t, self.bias)
        return siglip_loss_labels(x, y, self.log_t, self.bias, labels)
