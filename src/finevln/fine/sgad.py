"""SGAD, the Semantic-Geometric Adaptive Decoder (training only): a lightweight pre-norm
Transformer decoder that maps one processed landmark token e~exp_{t,j} to per-patch
predictions s_hat_{j,p} (semantic teacher width Ds) and g_hat_{j,p} (geometry teacher
width Dg) of that landmark's future region.

Spatial conditioning: one query per patch position p of the f_enc grid, built from a
sinusoidal encoding of the patch's own box and of the landmark's future box
B_{t+, j} (``targets.future_box``) plus a learned inside/outside-the-box embedding; the
queries self-attend and cross-attend over the memory [token; box]. SGAD predicts all Np
positions; Eq. (lexp) then keeps only the patches of B_{t+, j}.
"""

from __future__ import annotations

import torch
from torch import nn

from finevln.fine.blocks import FeedForward
from finevln.fine.geometry import box_encoding_dim, patch_boxes, sinusoidal_box_encoding


class SGAD(nn.Module):
    def __init__(
        self,
        hidden: int,
        semantic_dim: int | None,
        geometric_dim: int | None,
        grid_hw: tuple[int, int],
        width: int,
        depth: int,
        heads: int,
        num_freqs: int,
    ):
        super().__init__()
        if semantic_dim is None and geometric_dim is None:
            raise ValueError("SGAD needs at least one target (semantic or geometric)")
        self.grid_hw = tuple(grid_hw)
        self.num_freqs = num_freqs
        enc = box_encoding_dim(num_freqs)
        self.register_buffer(
            "patch_code", sinusoidal_box_encoding(patch_boxes(self.grid_hw), num_freqs), persistent=False
        )  # (Np, 8F)
        self.token_in = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, width))
        self.box_embed = FeedForward(enc, width, width)
        self.pos_embed = FeedForward(enc, width, width)
        self.inside_embed = nn.Embedding(2, width)
        layer = nn.TransformerDecoderLayer(
            width, heads, dim_feedforward=4 * width, dropout=0.0, activation="gelu",
            batch_first=True, norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, depth, norm=nn.LayerNorm(width))
        self.semantic_head = nn.Linear(width, semantic_dim) if semantic_dim else None
        self.geometric_head = nn.Linear(width, geometric_dim) if geometric_dim else None

    @property
    def num_patches(self) -> int:
        return self.grid_hw[0] * self.grid_hw[1]

    def forward(
        self, tokens: torch.Tensor, future_box: torch.Tensor, future_patches: torch.Tensor
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """tokens (N, H) processed landmark tokens, future_box (N, 4) normalised xyxy, future_patches
        (N, Np) bool B_{t+, j} (the patch set of the targets, ``core.regions.box_patch_mask``)
        -> s_hat (N, Np, Ds) or None, g_hat (N, Np, Dg) or None."""
        dtype = tokens.dtype
        token = self.token_in(tokens)  # (N, w)
        box = self.box_embed(sinusoidal_box_encoding(future_box.to(dtype), self.num_freqs))  # (N, w)
        inside = future_patches.bool()  # (N, Np): the same set the masked MSE averages over
        queries = (
            self.pos_embed(self.patch_code.to(dtype)).unsqueeze(0)
            + box.unsqueeze(1)
            + token.unsqueeze(1)
            + self.inside_embed(inside.long())
        )  # (N, Np, w)
        memory = torch.stack([token, box], dim=1)  # (N, 2, w)
        out = self.decoder(queries, memory)
        s_hat = self.semantic_head(out) if self.semantic_head is not None else None
        g_hat = self.geometric_head(out) if self.geometric_head is not None else None
        return s_hat, g_hat
