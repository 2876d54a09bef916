"""Token isolation (Sec. Training and Inference): the attention mask over the packed sequence
[x_t (context, Lc tokens); E^exp_t (S tokens); e^imp_t (1 token)].

Rules, as the paper states them and as FINE needs them:
- context rows keep the context's own mask (causal or bidirectional, with padding) and
  never attend to FINE tokens, so the backbone's reading of its context is unchanged;
- every FINE token attends to all real (non-padding) context tokens and to itself;
- the explicit tokens may attend to each other;
- with isolation on, explicit and implicit tokens never attend to each other in either
  direction; with isolation off (the ablation) all FINE tokens attend to each other.

The result is an additive float mask (B, 1, L, L), 0 = attend, a large negative = blocked,
which ``torch.nn.functional.scaled_dot_product_attention`` takes as ``attn_mask`` and
Hugging Face transformers models take as a custom 4-D ``attention_mask`` (returned as-is by
their mask preparation, then added to the attention scores by the sdpa and eager kernels).
"""

from __future__ import annotations

import torch

# An additive context mask entry at or below this counts as "blocked" (covers -inf,
# finfo.min as Hugging Face writes it, -1e9 and BERT's -10000).
BLOCKED_AT_OR_BELOW = -1e4


def _context_allowed(
    context_mask: torch.Tensor, causal: bool
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(B, Lc, Lc) bool allowed pairs of the context, plus its float values when given 4-D."""
    if context_mask.ndim == 2:  # (B, Lc) padding mask, True / 1 = real token
        real = context_mask.bool()
        lc = real.shape[1]
        allowed = real.unsqueeze(1).expand(-1, lc, -1)
        if causal:
            tril = torch.ones(lc, lc, dtype=torch.bool, device=real.device).tril()
            allowed = allowed & tril
        return allowed, None
    if context_mask.ndim == 4:
        if context_mask.shape[1] != 1 or context_mask.shape[2] != context_mask.shape[3]:
            raise ValueError(f"a 4-D context mask must be (B, 1, Lc, Lc), got {tuple(context_mask.shape)}")
        if causal:
            raise ValueError("causal=True only applies to a (B, Lc) padding mask; a 4-D mask "
                             "already carries its causal structure")
        if context_mask.dtype == torch.bool:  # transformers' boolean convention: True = attend
            return context_mask[:, 0], None
        values = context_mask[:, 0]
        return values > BLOCKED_AT_OR_BELOW, values
    raise ValueError(f"context mask must be (B, Lc) padding or (B, 1, Lc, Lc), got {tuple(context_mask.shape)}")


def isolation_mask(
    context_mask: torch.Tensor,
    num_explicit: int,
    num_implicit: int,
    isolate: bool = True,
    causal: bool = False,
    dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """The (B, 1, Lc + n, Lc + n) additive mask for [context; explicit; implicit].

    context_mask: a (B, Lc) padding mask (True = real token; with ``causal`` for a decoder)
    or a (B, 1, Lc, Lc) mask, additive float (copied unchanged into the context block) or
    boolean (True = attend). dtype: of the result (default: the float mask's own, else
    float32); blocked entries hold ``torch.finfo(dtype).min``.
    """
    if num_explicit < 0 or num_implicit < 0:
        raise ValueError(f"token counts must be >= 0, got {num_explicit}, {num_implicit}")
    allowed_ctx, ctx_values = _context_allowed(context_mask, causal)
    if dtype is None:
        dtype = ctx_values.dtype if ctx_values is not None else torch.float32
    if not dtype.is_floating_point:
        raise ValueError(f"the additive mask needs a floating dtype, got {dtype}")
    batch, lc = allowed_ctx.shape[0], allowed_ctx.shape[1]
    n = num_explicit + num_implicit
    length = lc + n
    device = allowed_ctx.device
    allowed = torch.zeros(batch, length, length, dtype=torch.bool, device=device)
    allowed[:, :lc, :lc] = allowed_ctx  # context rows: unchanged, never see FINE tokens
    # A context column is real when any context row may read it (pads are blocked for all).
    real_columns = allowed_ctx.any(dim=1)  # (B, Lc)
    allowed[:, lc:, :lc] = real_columns.unsqueeze(1)
    fine = torch.eye(n, dtype=torch.bool, device=device)
    if isolate:
        fine[:num_explicit, :num_explicit] = True  # explicit <-> explicit; never exp <-> imp
        fine[num_explicit:, num_explicit:] = True  # (one implicit token: itself)
    else:
        fine[:] = True
    allowed[:, lc:, lc:] = fine
    blocked = torch.finfo(dtype).min
    out = torch.where(allowed, torch.zeros((), dtype=dtype, device=device),
                      torch.full((), blocked, dtype=dtype, device=device))
    if ctx_values is not None:
        out[:, :lc, :lc] = ctx_values.to(dtype)
    return out.unsqueeze(1)


def for_multihead_attention(mask: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(B, 1, L, L) -> (B * num_heads, L, L), the 3-D layout ``nn.MultiheadAttention`` and
    ``nn.TransformerEncoderLayer`` take as ``attn_mask`` / ``mask``."""
    if mask.ndim != 4 or mask.shape[1] != 1:
        raise ValueError(f"expected a (B, 1, L, L) mask, got {tuple(mask.shape)}")
    b, _, q, k = mask.shape
    return mask.expand(b, num_heads, q, k).reshape(b * num_heads, q, k)
