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

``cross_attention`` computes MHA(q, K, K) of an ``nn.MultiheadAttention`` (its parameters, its
result) with W_k folded into the queries and W_v applied after the weighted sum:

    softmax((q W_q^h)(K W_k^h)^T / sqrt(d)) (K W_v^h) = softmax(((q W_q^h) W_k^h) K^T / sqrt(d)) K W_v^h

so the N keys are never projected. With few queries over many keys (the OAE's S slots over
[V_t; l_t], QPool's one query over the Np patches) that is most of the block's cost; the result
is the same up to float rounding (tests/fine/test_blocks.py). The key bias b_k adds q.b_k to every
score of a query alike, which the softmax removes: its gradient is exactly 0 here (rounding noise
in the module's own path).
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch
import torch.nn.functional as F
from torch import nn


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int, out_dim: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out_dim or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


def _projections(attn: nn.MultiheadAttention) -> tuple[torch.Tensor, ...]:
    """(W_q, W_k, W_v, b_q, b_k, b_v) of ``attn``; biases are None where it has none."""
    e = attn.embed_dim
    if attn._qkv_same_embed_dim:
        wq, wk, wv = attn.in_proj_weight[:e], attn.in_proj_weight[e:2 * e], attn.in_proj_weight[2 * e:]
    else:
        wq, wk, wv = attn.q_proj_weight, attn.k_proj_weight, attn.v_proj_weight
    b = attn.in_proj_bias
    bq, bk, bv = (None, None, None) if b is None else (b[:e], b[e:2 * e], b[2 * e:])
    return wq, wk, wv, bq, bk, bv


def cross_attention(attn: nn.MultiheadAttention, queries: torch.Tensor, keys: torch.Tensor,
                    key_padding_mask: torch.Tensor | None = None) -> torch.Tensor:
    """``attn(queries, keys, keys, key_padding_mask=..., need_weights=False)[0]`` of a
    ``batch_first`` ``nn.MultiheadAttention`` (keys = values) with W_k folded into the queries
    (module docstring): queries (B, Q, E), keys (B, N, Dk), key_padding_mask (B, N) bool, True =
    ignore (torch's convention) -> (B, Q, E). Queries expanded over the batch (stride 0, a learned
    query) are projected once. Attention dropout or extra key/value biases: the module's own path."""
    if not attn.batch_first or attn.bias_k is not None or attn.add_zero_attn or (attn.dropout and attn.training):
        return attn(queries, keys, keys, key_padding_mask=key_padding_mask, need_weights=False)[0]
    wq, wk, wv, bq, _bk, bv = _projections(attn)  # q.b_k is the same for every key: softmax drops it
    h, d = attn.num_heads, attn.head_dim
    batch, nq = queries.shape[:2]
    dk = keys.shape[-1]
    shared = batch > 1 and queries.stride(0) == 0  # one set of queries for the whole batch
    q = F.linear(queries[:1] if shared else queries, wq, bq)  # (B or 1, Q, E)
    qh = q.view(q.shape[0], nq, h, d).transpose(1, 2) * d ** -0.5  # (B or 1, h, Q, d)
    folded = torch.matmul(qh, wk.view(h, d, dk))  # (B or 1, h, Q, Dk): q W_q^h W_k^h
    scores = torch.matmul(folded.reshape(q.shape[0], h * nq, dk), keys.transpose(1, 2))  # (B, hQ, N)
    if key_padding_mask is not None:
        scores = scores.masked_fill(key_padding_mask.bool()[:, None, :], float("-inf"))
    weights = torch.softmax(scores, dim=-1)
    mixed = torch.matmul(weights, keys).view(batch, h, nq, dk)  # sum_n p_n K_n, (B, h, Q, Dk)
    out = torch.matmul(mixed, wv.view(h, d, dk).transpose(1, 2))  # (B, h, Q, d): (sum_n p_n K_n) W_v^h
    if bv is not None:  # the weights sum to 1: sum_n p_n (K_n W_v + b_v) = (sum_n p_n K_n) W_v + b_v
        out = out + bv.view(1, h, 1, d)
    return attn.out_proj(out.transpose(1, 2).reshape(batch, nq, h * d))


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
        q = queries
        if self.down is not None:  # a learned query expanded over the batch is projected once
            shared = queries.shape[0] > 1 and queries.stride(0) == 0
            q = self.down(queries[:1]).expand(queries.shape[0], -1, -1) if shared else self.down(queries)
        attended = cross_attention(self.attn, q, kv, pad)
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
