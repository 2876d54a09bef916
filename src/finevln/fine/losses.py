"""FINE's two auxiliary objectives as pure functions, plus the small helpers that fix which
future frames and features they may see.

- ``explicit_loss``: Eq. (lexp) over the valid slots V_t of Eq. (valid_slots).
- ``implicit_infonce``: Eq. (infonce) with the per-anchor negative sets of
  Eq. (negative_sets): cross-episode futures (never the anchor's own episode) plus, in
  phase 2, that anchor's own world-model counterfactuals.
- Pool(f | B) and the counterfactual frame rule are ``finevln.core.regions`` (shared with preparation).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _masked_sq_error(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """||pred - target||^2 per patch, (B, S, Np, D) -> (B, S, Np), exactly 0 (value and
    gradient) outside ``mask``; masking the difference first keeps NaN/inf in unused target
    patches out of both the value and the gradient."""
    if pred.shape != target.shape:
        raise ValueError(f"prediction {tuple(pred.shape)} and target {tuple(target.shape)} differ in shape")
    diff = torch.where(mask.unsqueeze(-1), pred - target.to(pred.dtype), torch.zeros((), dtype=pred.dtype,
                                                                                     device=pred.device))
    return diff.pow(2).sum(-1)


def explicit_loss(
    s_hat: torch.Tensor | None,  # (B, S, Np, Ds) SGAD semantic predictions
    g_hat: torch.Tensor | None,  # (B, S, Np, Dg) SGAD geometric predictions
    s: torch.Tensor | None,  # (B, S, Np, Ds) s_{j,p} = f_enc(o_{t+_j})_p
    g: torch.Tensor | None,  # (B, S, Np, Dg) g_{j,p} = f_geo(o_{t+_j})_p
    patch_mask: torch.Tensor,  # (B, S, Np) bool, B_{t+, j}
    slot_valid: torch.Tensor,  # (B, S) bool, mu_j
    beta: float = 1.0,
    use_semantic: bool = True,
    use_geometric: bool = True,
    reduction: str = "sum",
) -> torch.Tensor:
    """Eq. (lexp): for each sample, the mean over valid slots j in V_t = {mu_j = 1,
    B_{t+, j} non-empty} of the per-slot mean over its patches of
    ||s_hat - s||^2 + beta ||g_hat - g||^2; the batch value is the mean over samples with a
    non-empty V_t. Slots outside V_t contribute no value and no gradient; an empty V_t for
    the whole batch gives 0 with a graph, so ``backward()`` still works.

    ``use_semantic`` / ``use_geometric`` are the "geometric only" / "semantic only" ablations.
    ``reduction="mean"`` divides each squared norm by its width (||.||^2 / D, per-channel MSE),
    ``"sum"`` keeps the literal ||.||^2.
    """
    patch_mask = patch_mask.bool()
    valid = slot_valid.bool() & patch_mask.any(dim=-1)  # V_t, (B, S)
    b_idx, j_idx = valid.nonzero(as_tuple=True)
    if b_idx.numel() == 0:  # nothing to supervise: 0 with a graph through the predictions
        return sum((x.sum() * 0.0 for x in (s_hat, g_hat) if x is not None), patch_mask.new_zeros((), dtype=torch.float32))
    pick = lambda x: None if x is None else x[b_idx, j_idx]  # noqa: E731
    return explicit_loss_valid_slots(pick(s_hat), pick(g_hat), pick(s), pick(g), patch_mask[b_idx, j_idx], b_idx,
                                     patch_mask.shape[0], beta=beta, use_semantic=use_semantic,
                                     use_geometric=use_geometric, reduction=reduction)


def explicit_loss_valid_slots(
    s_hat: torch.Tensor | None,  # (N, Np, Ds) SGAD semantic predictions of the N valid slots
    g_hat: torch.Tensor | None,  # (N, Np, Dg)
    s: torch.Tensor | None,  # (N, Np, Ds) their targets
    g: torch.Tensor | None,  # (N, Np, Dg)
    patch_mask: torch.Tensor,  # (N, Np) bool, B_{t+, j}, non-empty for every row
    sample_index: torch.Tensor,  # (N,) int64, the batch sample each slot belongs to
    batch_size: int,
    beta: float = 1.0,
    use_semantic: bool = True,
    use_geometric: bool = True,
    reduction: str = "sum",
) -> torch.Tensor:
    """Eq. (lexp) computed on the slots in V_t only (what training runs: with 1-2 landmarks per
    instruction most of the S slots are empty, and neither SGAD nor the loss needs to touch
    them). The same value as ``explicit_loss`` on the dense (B, S, ...) layout: per-slot mean
    over its patches, per-sample mean over its valid slots, mean over samples with a slot."""
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction={reduction!r}: known are 'sum' and 'mean'")
    if not (use_semantic or use_geometric):
        raise ValueError("explicit_loss needs use_semantic or use_geometric")
    mask = patch_mask.bool()
    err = None
    if use_semantic:
        if s_hat is None or s is None:
            raise ValueError("use_semantic=True needs s_hat and s")
        err = _masked_sq_error(s_hat, s, mask)
        if reduction == "mean":
            err = err / s.shape[-1]
    if use_geometric:
        if g_hat is None or g is None:
            raise ValueError("use_geometric=True needs g_hat and g")
        geo = beta * _masked_sq_error(g_hat, g, mask)
        if reduction == "mean":
            geo = geo / g.shape[-1]
        err = geo if err is None else err + geo
    assert err is not None
    per_slot = err.sum(dim=-1) / mask.sum(dim=-1).clamp(min=1).to(err.dtype)  # (N,)
    totals = per_slot.new_zeros(batch_size).index_add(0, sample_index, per_slot)
    counts = per_slot.new_zeros(batch_size).index_add(0, sample_index, torch.ones_like(per_slot))
    has_slots = (counts > 0).to(err.dtype)
    return (totals / counts.clamp(min=1) * has_slots).sum() / has_slots.sum().clamp(min=1)


def infonce_negative_mask(episode_index: torch.Tensor, positive_valid: torch.Tensor) -> torch.Tensor:
    """H_cross of Eq. (negative_sets) as a (B, B) bool: entry (i, i') is True when anchor i'
    has a positive and comes from another episode, m(i') != m(i). The anchor itself and every
    other step of its own episode are therefore never among its negatives."""
    if episode_index.ndim != 1 or positive_valid.shape != episode_index.shape:
        raise ValueError(f"episode_index and positive_valid must both be (B,), got "
                         f"{tuple(episode_index.shape)} and {tuple(positive_valid.shape)}")
    other_episode = episode_index.unsqueeze(1) != episode_index.unsqueeze(0)
    return other_episode & positive_valid.bool().unsqueeze(0)


def implicit_infonce(
    z: torch.Tensor,  # (B, d) z_t = P_imp(e~imp_t)
    positive: torch.Tensor,  # (B, d) y_{t+}, already in the space of z
    positive_valid: torch.Tensor,  # (B,) bool
    episode_index: torch.Tensor,  # (B,) int64, m(i)
    counterfactual: torch.Tensor | None,  # (B, K, d) the anchor's own rollout features
    counterfactual_valid: torch.Tensor | None,  # (B, K) bool
    temperature: float,
    use_counterfactual: bool,
) -> torch.Tensor:
    """Eq. (infonce): -mean_i log exp(s(z_i, y_i)/lambda) / Z_i with s the cosine similarity,
    Z_i over {y_i} and H^i: other episodes' positives in the batch, plus (``use_counterfactual``,
    phase 2) the anchor's counterfactuals marked valid, a variable number per anchor. The
    mean runs over anchors with a positive; none -> 0 with a graph.
    """
    if z.ndim != 2 or positive.shape != z.shape:
        raise ValueError(f"z and positive must both be (B, d), got {tuple(z.shape)} and {tuple(positive.shape)}")
    if not temperature > 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    valid = positive_valid.bool()
    zn = F.normalize(z, dim=-1)
    yn = F.normalize(torch.where(valid.unsqueeze(-1), positive.to(z.dtype), torch.zeros((), dtype=z.dtype,
                                                                                         device=z.device)), dim=-1)
    sim = zn @ yn.T / temperature  # (B, B): s(z_i, y_i') / lambda
    neg_inf = torch.full((), float("-inf"), dtype=z.dtype, device=z.device)
    pos_logit = sim.diagonal().unsqueeze(1)  # (B, 1)
    cross = torch.where(infonce_negative_mask(episode_index, valid), sim, neg_inf)
    parts = [pos_logit, cross]
    if use_counterfactual and counterfactual is not None and counterfactual.shape[1] > 0:
        if counterfactual_valid is None or counterfactual_valid.shape != counterfactual.shape[:2]:
            raise ValueError("counterfactual_valid must be (B, K) alongside counterfactual (B, K, d)")
        if counterfactual.shape[0] != z.shape[0] or counterfactual.shape[2] != z.shape[1]:
            raise ValueError(f"counterfactual must be (B, K, {z.shape[1]}), got {tuple(counterfactual.shape)}")
        cf_ok = counterfactual_valid.bool()
        cf = torch.where(cf_ok.unsqueeze(-1), counterfactual.to(z.dtype), torch.zeros((), dtype=z.dtype,
                                                                                        device=z.device))
        cf_sim = torch.einsum("bd,bkd->bk", zn, F.normalize(cf, dim=-1)) / temperature
        parts.append(torch.where(cf_ok, cf_sim, neg_inf))
    logits = torch.cat(parts, dim=1)
    per_anchor = torch.logsumexp(logits, dim=1) - pos_logit.squeeze(1)  # -log softmax_pos
    per_anchor = torch.where(valid, per_anchor, torch.zeros((), dtype=z.dtype, device=z.device))
    return per_anchor.sum() / valid.sum().clamp(min=1).to(z.dtype)
