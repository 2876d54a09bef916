"""SGAD, the Semantic-Geometric Adaptive Decoder (training only): a lightweight pre-norm
Transformer decoder that maps one processed landmark token e~exp_{t,j} to per-patch
predictions s_hat_{j,p} (semantic teacher width Ds) and g_hat_{j,p} (geometry teacher
width Dg) of that landmark's future region.

Spatial conditioning: one query per patch position p of the f_enc grid, built from a
sinusoidal encoding of the patch's own box and of the landmark's future box
B_{t+, j} (``targets.future_box``) plus a learned inside/outside-the-box embedding; the
queries self-attend and cross-attend over the memory [token; box].

"Within the future landmark box, SGAD predicts s_hat_{j,p} and g_hat_{j,p}" (Fig. 1 of the
paper): the queries are the patches p in B_{t+, j} only (packed, padded to the largest box of
the call, padding masked out of the self-attention), which is also what Eq. (lexp) averages
over. On the embedded default a future box covers 2.75 of the 64 patches on average (max 10),
so decoding only those is several times cheaper than decoding the whole grid and masking the
loss afterwards (what an earlier version of finevln did; benchmarks/train_throughput.py).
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
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """tokens (N, H) processed landmark tokens, future_box (N, 4) normalised xyxy, future_patches
        (N, Np) bool B_{t+, j} (the patch set of the targets, ``core.regions.box_patch_mask``)
        -> (s_hat (N, K, Ds) or None, g_hat (N, K, Dg) or None, index (N, K) int64, valid (N, K) bool):
        the predictions at the K = max_j |B_{t+, j}| patch positions ``index`` of each box, in
        patch order, ``valid`` False on the padding of smaller boxes (a row with an empty box
        keeps one query so that its attention stays finite; it is all invalid)."""
        dtype = tokens.dtype
        inside = future_patches.bool()  # (N, Np): the same set the masked MSE averages over
        k = max(1, int(inside.sum(-1).max())) if inside.numel() else 1
        # the inside positions first, each row in patch order (a stable sort of "outside")
        index = torch.sort((~inside).to(torch.int8), dim=1, stable=True).indices[:, :k]  # (N, K)
        valid = torch.gather(inside, 1, index)  # (N, K)
        attend = valid.clone()
        attend[:, 0] = True  # never an all-masked row
        token = self.token_in(tokens)  # (N, w)
        box = self.box_embed(sinusoidal_box_encoding(future_box.to(dtype), self.num_freqs))  # (N, w)
        queries = (
            self.pos_embed(self.patch_code.to(dtype))[index]  # each patch position embedded once
            + box.unsqueeze(1)
            + token.unsqueeze(1)
            + self.inside_embed(valid.long())
        )  # (N, K, w)
        memory = torch.stack([token, box], dim=1)  # (N, 2, w)
        out = self.decoder(queries, memory, tgt_key_padding_mask=~attend)
        s_hat = self.semantic_head(out) if self.semantic_head is not None else None
        g_hat = self.geometric_head(out) if self.geometric_head is not None else None
        return s_hat, g_hat, index, valid
