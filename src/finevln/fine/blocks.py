"""The one building block OAE and QPool share: learned queries cross-attend over a set of
key/value tokens, then a feed-forward block, both residual and pre-norm on the keys:

    G = Q + MHA(Q, LN(K), LN(K))          # learned queries are not pre-normalised
    E = G + MLP(LN(G))

(Eq. (explicit_init) for the OAE with K = [V_t; l_t], Eq. (implicit_init) for QPool with
K = X_t = f_enc(o_t).)

With a bottleneck ``width`` w < H (``fine.oae_width`` / ``fine.qpool_width``; the paper gives
no width for either module) the attention and the feed-forward block run at w, and the residual
stream stays at H:

    q = W_down Q                          # H -> w
    G = q + MHA_w(q, LN(K), LN(K))        # keys projected from their own width into w
    E = Q + W_up (G + MLP_w(LN(G)))       # w -> H

so the cost of a block falls from ~(4 + 2 mlp_ratio) H^2 to ~4 H w + (2 + 2 mlp_ratio) w^2 at
H = 3584. ``width`` 0 (or H) is the block above, unchanged.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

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
    """Queries (B, Q, H) attend over keys (B, N, Dk); returns (B, Q, H). ``width`` (0 = H): the
    bottleneck width the attention and feed-forward block run at (module docstring)."""

    def __init__(self, dim: int, kv_dim: int, heads: int, mlp_ratio: float, width: int = 0):
        super().__init__()
        if width < 0 or width > dim:
            raise ValueError(f"bottleneck width {width} must be in [0, {dim}] (0 = the full width {dim})")
        inner = width or dim
        if inner % heads:
            raise ValueError(f"width {inner} is not divisible by {heads} heads; pick fine.oae_heads / "
                             "fine.qpool_heads dividing the hidden size (or fine.oae_width / fine.qpool_width)")
        # the full-width block keeps exactly its parameters (and old checkpoints' names)
        self.down = nn.Linear(dim, inner) if inner != dim else None
        self.up = nn.Linear(inner, dim) if inner != dim else None
        self.kv_norm = nn.LayerNorm(kv_dim)
        self.attn = nn.MultiheadAttention(inner, heads, kdim=kv_dim, vdim=kv_dim, batch_first=True)
        self.ffn_norm = nn.LayerNorm(inner)
        self.ffn = FeedForward(inner, max(1, int(round(inner * mlp_ratio))))

    def forward(
        self, queries: torch.Tensor, keys: torch.Tensor, key_padding: torch.Tensor | None = None
    ) -> torch.Tensor:
        kv = self.kv_norm(keys)
        # key_padding: (B, N) bool, True = a real token (inverted for torch's convention).
        pad = None if key_padding is None else ~key_padding
        q = queries if self.down is None else self.down(queries)
        attended, _ = self.attn(q, kv, kv, key_padding_mask=pad, need_weights=False)
        g = q + attended
        e = g + self.ffn(self.ffn_norm(g))
        return e if self.up is None else queries + self.up(e)


def attention_weights(block: CrossAttentionBlock, queries: torch.Tensor, keys: torch.Tensor,
                      key_padding: torch.Tensor | None = None) -> torch.Tensor:
    """The attention weights (B, heads, Q, N) of ``block``'s cross-attention for these inputs,
    recomputed by a second call of its MHA with ``need_weights=True``: the block's own forward
    (``need_weights=False``, the fused path) is not touched, so its output stays bit-identical."""
    kv = block.kv_norm(keys)
    pad = None if key_padding is None else ~key_padding
    q = queries if block.down is None else block.down(queries)
    _, weights = block.attn(q, kv, kv, key_padding_mask=pad, need_weights=True, average_attn_weights=False)
    return weights


@contextmanager
def capture_attention(module: nn.Module) -> Iterator[dict[str, torch.Tensor]]:
    """Within the block, every ``CrossAttentionBlock`` inside ``module`` (the OAE's slot queries
    over [V_t; l_t], QPool's query over X_t) records its attention weights (B, heads, Q, N),
    detached, under its module name (``oae.block``, ``qpool.block``; the last call wins). A
    forward hook reads the block's inputs and recomputes the weights aside
    (``attention_weights``): the computation of the module is the same with and without it."""
    captured: dict[str, torch.Tensor] = {}
    handles = []

    def hook_for(name: str):
        def hook(block: CrossAttentionBlock, args: tuple, kwargs: dict, output: torch.Tensor) -> None:
            names = ("queries", "keys", "key_padding")
            given = {**dict(zip(names, args)), **kwargs}
            with torch.no_grad():
                captured[name] = attention_weights(block, given["queries"], given["keys"],
                                                   given.get("key_padding")).detach()
        return hook

    for name, sub in module.named_modules():
        if isinstance(sub, CrossAttentionBlock):
            handles.append(sub.register_forward_hook(hook_for(name), with_kwargs=True))
    try:
        yield captured
    finally:
        for h in handles:
            h.remove()
