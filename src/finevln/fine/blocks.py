"""The one building block OAE and QPool share: learned queries cross-attend over a set of
key/value tokens, then a feed-forward block, both residual and pre-norm on the keys:

    G = Q + MHA(Q, LN(K), LN(K))          # learned queries are not pre-normalised
    E = G + MLP(LN(G))

(Eq. (explicit_init) for the OAE with K = [V_t; l_t], Eq. (implicit_init) for QPool with
K = X_t = f_enc(o_t).)
"""

from __future__ import annotations

import torch
from torch import nn


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, out_dim: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out_dim or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class CrossAttentionBlock(nn.Module):
    """Queries (B, Q, H) attend over keys (B, N, Dk); returns (B, Q, H)."""

    def __init__(self, dim: int, kv_dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads; "
                             "pick fine.oae_heads / fine.qpool_heads dividing the hidden size")
        self.kv_norm = nn.LayerNorm(kv_dim)
        self.attn = nn.MultiheadAttention(dim, heads, kdim=kv_dim, vdim=kv_dim, batch_first=True)
        self.ffn_norm = nn.LayerNorm(dim)
        self.ffn = FeedForward(dim, max(1, int(round(dim * mlp_ratio))))

    def forward(
        self, queries: torch.Tensor, keys: torch.Tensor, key_padding: torch.Tensor | None = None
    ) -> torch.Tensor:
        kv = self.kv_norm(keys)
        # key_padding: (B, N) bool, True = a real token (inverted for torch's convention).
        pad = None if key_padding is None else ~key_padding
        attended, _ = self.attn(queries, kv, kv, key_padding_mask=pad, need_weights=False)
        g = queries + attended
        return g + self.ffn(self.ffn_norm(g))
