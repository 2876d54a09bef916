"""Reference versions of FINE's fast paths, kept in the tests only: what the faster code in src
must reproduce."""

import torch


def reference_isolation_mask(context_mask, num_explicit, num_implicit, isolate=True, causal=False, dtype=None):
    """The mask as first written (a dense bool (B, L, L) of allowed pairs, then one where): the
    reference the faster construction must reproduce entry for entry."""
    if context_mask.ndim == 2:
        real = context_mask.bool()
        lc = real.shape[1]
        allowed_ctx = real.unsqueeze(1).expand(-1, lc, -1)
        if causal:
            allowed_ctx = allowed_ctx & torch.ones(lc, lc, dtype=torch.bool).tril()
        values = None
    elif context_mask.dtype == torch.bool:
        allowed_ctx, values = context_mask[:, 0], None
    else:
        values = context_mask[:, 0]
        allowed_ctx = values > -1e4
    dtype = dtype or (values.dtype if values is not None else torch.float32)
    batch, lc = allowed_ctx.shape[:2]
    n = num_explicit + num_implicit
    allowed = torch.zeros(batch, lc + n, lc + n, dtype=torch.bool)
    allowed[:, :lc, :lc] = allowed_ctx
    allowed[:, lc:, :lc] = allowed_ctx.any(dim=1).unsqueeze(1)
    fine = torch.eye(n, dtype=torch.bool)
    if isolate:
        fine[:num_explicit, :num_explicit] = True
        fine[num_explicit:, num_explicit:] = True
    else:
        fine[:] = True
    allowed[:, lc:, lc:] = fine
    out = torch.where(allowed, torch.zeros((), dtype=dtype), torch.full((), torch.finfo(dtype).min, dtype=dtype))
    if values is not None:
        out[:, :lc, :lc] = values.to(dtype)
    return out.unsqueeze(1)
