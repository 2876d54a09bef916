"""The explicit branch's token initialiser: ordered landmark slots (Eq. (slots)), the shared
location token l_t = MLP_loc(PE(B_t)) and the object-aware encoder (OAE, Eq. (explicit_init)).

The frozen text encoder that gives c_j is a plug-in outside this package (the embedded
default uses MiniLM, a VLM adapter its own frozen input embeddings); this module receives
the per-phrase embeddings already packed into S slots by ``pack_landmarks``.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from finevln.fine.blocks import CrossAttentionBlock, FeedForward
from finevln.fine.geometry import box_encoding_dim, sinusoidal_box_encoding


def pack_landmarks(
    phrase_embeddings: Sequence[torch.Tensor], num_slots: int, text_dim: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-instruction phrase embeddings (M_i, Dt), in mention order -> (B, S, Dt), (B, S).

    mu_j = 1[j <= min(M, S)]; when M > S the first S phrases in mention order are kept
    (Eq. (slots)). Empty slots hold zeros and mu_j = False.
    """
    if text_dim is None:
        dims = {int(e.shape[-1]) for e in phrase_embeddings if e.ndim == 2}
        if len(dims) != 1:
            raise ValueError(f"cannot infer the text width from phrase embeddings of widths {dims}; "
                             "pass text_dim")
        text_dim = dims.pop()
    text = torch.zeros(len(phrase_embeddings), num_slots, text_dim)
    valid = torch.zeros(len(phrase_embeddings), num_slots, dtype=torch.bool)
    for i, emb in enumerate(phrase_embeddings):
        if emb.ndim != 2 or (emb.shape[0] and emb.shape[1] != text_dim):
            raise ValueError(f"instruction {i}: phrase embeddings must be (M, {text_dim}), "
                             f"got {tuple(emb.shape)}")
        m = min(int(emb.shape[0]), num_slots)
        text[i, :m] = emb[:m].to(text.dtype)
        valid[i, :m] = True
    return text, valid


class LandmarkSlots(nn.Module):
    """Eq. (slots): q_j = mu_j c_j + r_j + (1 - mu_j) p, j = 1..S.

    ``init="random"`` is the paper's "random explicit initialisation" ablation: S learned,
    randomly initialised queries that see neither the landmark text, nor a rank, nor the
    empty-slot token (DETR-style object queries).
    """

    def __init__(self, num_slots: int, text_dim: int, hidden: int, init: str = "text_rank"):
        super().__init__()
        self.init = init
        if init == "text_rank":
            self.text_proj = nn.Linear(text_dim, hidden)  # c_j: frozen embedding -> width H
            self.rank = nn.Parameter(torch.randn(num_slots, hidden) * 0.02)  # r_j
            self.empty = nn.Parameter(torch.randn(hidden) * 0.02)  # p
        elif init == "random":
            self.queries = nn.Parameter(torch.randn(num_slots, hidden) * 0.02)
        else:
            raise ValueError(f"unknown slot init {init!r}; known: ['text_rank', 'random']")

    def forward(self, landmark_text: torch.Tensor, landmark_valid: torch.Tensor) -> torch.Tensor:
        batch = landmark_text.shape[0]
        if self.init == "random":
            return self.queries.unsqueeze(0).expand(batch, -1, -1)
        c = self.text_proj(landmark_text)  # (B, S, H)
        mu = landmark_valid.unsqueeze(-1)  # (B, S, 1)
        # torch.where, not mu * c: an empty slot's text row may hold anything (even NaN).
        return torch.where(mu, c, torch.zeros_like(c)) + self.rank + torch.where(
            mu, torch.zeros_like(c), self.empty.expand_as(c)
        )


class LocationToken(nn.Module):
    """l_t = MLP_loc(PE(B_t)): one token shared by all slots, from every landmark box
    detected in o_t (the mean of their sinusoidal encodings, so it does not depend on the
    order of detections); a frame with no detection gets the learned "no box" token."""

    def __init__(self, hidden: int, num_freqs: int):
        super().__init__()
        self.num_freqs = num_freqs
        enc = box_encoding_dim(num_freqs)
        self.mlp = FeedForward(enc, hidden, hidden)
        self.no_box = nn.Parameter(torch.randn(hidden) * 0.02)

    def forward(
        self,
        boxes: torch.Tensor,  # (B, S, 4) normalised xyxy
        boxes_valid: torch.Tensor,  # (B, S) bool
        use_boxes: bool = True,
    ) -> torch.Tensor:  # (B, 1, H)
        batch = boxes.shape[0]
        no_box = self.no_box.to(boxes.dtype).expand(batch, 1, -1)
        if not use_boxes:
            return no_box
        pe = sinusoidal_box_encoding(boxes, self.num_freqs)  # (B, S, 8F)
        w = boxes_valid.to(pe.dtype).unsqueeze(-1)
        count = w.sum(dim=1)  # (B, 1)
        pooled = (pe * w).sum(dim=1) / count.clamp(min=1)  # (B, 8F)
        token = self.mlp(pooled).unsqueeze(1)  # (B, 1, H)
        has_box = count > 0  # (B, 1)
        return torch.where(has_box.unsqueeze(-1), token, no_box)


class ObjectAwareEncoder(nn.Module):
    """OAE, Eq. (explicit_init): the slot queries Q cross-attend over [V_t; l_t], then a
    feed-forward block; returns E^exp_t (B, S, H). ``width`` (0 = H): the bottleneck width of
    the attention and feed-forward block (``blocks``); Q, l_t and E stay at H."""

    def __init__(self, num_slots: int, text_dim: int, hidden: int, heads: int,
                 mlp_ratio: float, num_freqs: int, slot_init: str = "text_rank", width: int = 0):
        super().__init__()
        self.slots = LandmarkSlots(num_slots, text_dim, hidden, slot_init)
        self.location = LocationToken(hidden, num_freqs)
        self.block = CrossAttentionBlock(hidden, hidden, heads, mlp_ratio, width)

    def forward(
        self,
        landmark_text: torch.Tensor,  # (B, S, Dt)
        landmark_valid: torch.Tensor,  # (B, S) bool
        visual_tokens: torch.Tensor,  # (B, Nv, H)
        current_boxes: torch.Tensor,  # (B, S, 4)
        current_boxes_valid: torch.Tensor,  # (B, S) bool
        use_boxes: bool = True,
        visual_mask: torch.Tensor | None = None,  # (B, Nv) bool, True = real token
    ) -> torch.Tensor:
        queries = self.slots(landmark_text, landmark_valid).to(visual_tokens.dtype)
        loc = self.location(current_boxes.to(visual_tokens.dtype), current_boxes_valid,
                            use_boxes)
        keys = torch.cat([visual_tokens, loc], dim=1)  # [V_t; l_t]
        key_mask = None
        if visual_mask is not None:
            key_mask = torch.cat([visual_mask.bool(), visual_mask.new_ones(
                visual_mask.shape[0], 1, dtype=torch.bool)], dim=1)
        return self.block(queries, keys, key_mask)
