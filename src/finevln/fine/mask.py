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


def _context_blocks(
    context_mask: torch.Tensor, causal: bool, dtype: torch.dtype | None
) -> tuple[torch.Tensor, torch.Tensor, torch.dtype]:
    """(the context block of the result (B, Lc, Lc) as an additive ``dtype`` mask, the real
    columns (B, Lc) bool, dtype). A context column is real when any context row may read it
    (pads are blocked for all)."""
    if context_mask.ndim == 2:  # (B, Lc) padding mask, True / 1 = real token
        real = context_mask.bool()
        dtype = torch.float32 if dtype is None else dtype
        _check_float(dtype)
        allowed = real.unsqueeze(1)
        if causal:
            lc = real.shape[1]
            allowed = allowed & torch.ones(lc, lc, dtype=torch.bool, device=real.device).tril()
        # a real column c is read at least by row c itself (causal) or by every row
        return _additive(allowed.expand(-1, real.shape[1], -1), dtype), real, dtype
    if context_mask.ndim == 4:
        if context_mask.shape[1] != 1 or context_mask.shape[2] != context_mask.shape[3]:
            raise ValueError(f"a 4-D context mask must be (B, 1, Lc, Lc), got {tuple(context_mask.shape)}")
        if causal:
            raise ValueError("causal=True only applies to a (B, Lc) padding mask; a 4-D mask "
                             "already carries its causal structure")
        if context_mask.dtype == torch.bool:  # transformers' boolean convention: True = attend
            allowed = context_mask[:, 0]
            dtype = torch.float32 if dtype is None else dtype
            _check_float(dtype)
            return _additive(allowed, dtype), allowed.sum(dim=1) > 0, dtype
        values = context_mask[:, 0]  # additive float: copied unchanged
        dtype = values.dtype if dtype is None else dtype
        _check_float(dtype)
        # a column is read by some row <=> its largest entry over the rows is not blocked
        return values.to(dtype), values.amax(dim=1) > BLOCKED_AT_OR_BELOW, dtype
    raise ValueError(f"context mask must be (B, Lc) padding or (B, 1, Lc, Lc), got {tuple(context_mask.shape)}")


def _check_float(dtype: torch.dtype) -> None:
    if not dtype.is_floating_point:
        raise ValueError(f"the additive mask needs a floating dtype, got {dtype}")


def _additive(allowed: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """bool allowed -> 0 / ``torch.finfo(dtype).min``."""
    return torch.where(allowed, torch.zeros((), dtype=dtype, device=allowed.device),
                       torch.full((), torch.finfo(dtype).min, dtype=dtype, device=allowed.device))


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
    context, real_columns, dtype = _context_blocks(context_mask, causal, dtype)
    batch, lc = context.shape[0], context.shape[1]
    n = num_explicit + num_implicit
    device = context.device
    out = torch.empty(batch, lc + n, lc + n, dtype=dtype, device=device)
    out[:, :lc, :lc] = context  # context rows: unchanged ...
    out[:, :lc, lc:] = torch.finfo(dtype).min  # ... and they never see FINE tokens
    out[:, lc:, :lc] = _additive(real_columns, dtype).unsqueeze(1)  # FINE rows: every real context token
    fine = torch.eye(n, dtype=torch.bool, device=device)
    if isolate:
        fine[:num_explicit, :num_explicit] = True  # explicit <-> explicit; never exp <-> imp
        fine[num_explicit:, num_explicit:] = True  # (one implicit token: itself)
    else:
        fine[:] = True
    out[:, lc:, lc:] = _additive(fine, dtype)
    return out.unsqueeze(1)


def for_multihead_attention(mask: torch.Tensor, num_heads: int) -> torch.Tensor:
    """(B, 1, L, L) -> (B * num_heads, L, L), the 3-D layout ``nn.MultiheadAttention`` and
    ``nn.TransformerEncoderLayer`` take as ``attn_mask`` / ``mask``."""
    if mask.ndim != 4 or mask.shape[1] != 1:
        raise ValueError(f"expected a (B, 1, L, L) mask, got {tuple(mask.shape)}")
    b, _, q, k = mask.shape
    return mask.expand(b, num_heads, q, k).reshape(b * num_heads, q, k)
